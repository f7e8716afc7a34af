"""Which Zenoh mode a session runs in, and where a peer listens (pure: no zenoh import).

The lock-step tick (a Step out, an ActionMsg back, per robot per tick) is the hot path of a
distributed run. Through a router every message crosses two links and the router's routing; as
Zenoh peers the world and the robots talk over one direct link, the router kept for discovery
(a peer connects to it, learns the other peers' locators by gossip and connects to them) and for
the clients that need it (`crossllm watch`, the live view, the launcher's progress, the secure
profile), as rmw_zenoh does. So a service (a session with a sender name) is a peer by default;
everything else stays a client:

- ZENOH_MODE (`client` or `peer`) overrides the default, for every session of the process;
- the secure profile (mTLS through the router's access control) runs every service as a client;
- readers (watch, the view, progress) are clients: they only follow the run.

A peer must be reachable by the others at the address it advertises. ZENOH_PEER_LISTEN (one
endpoint or a comma-separated list) says where; by default a peer listens on a free port on
loopback when its router is on loopback (one host: tests, `crossllm run`), and on every interface
otherwise (compose, Kubernetes: the other containers reach it at its own address).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from services.bus.endpoint import check_endpoint

MODE_ENV = "ZENOH_MODE"
LISTEN_ENV = "ZENOH_PEER_LISTEN"
MODES = ("client", "peer")
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"
ANY_LISTEN = "tcp/0.0.0.0:0"
_LOOPBACK_HOSTS = ("localhost", "[::1]")


def session_mode(explicit: str | None, env: Mapping[str, str], *, service: bool, secure: bool) -> str:
    """`explicit` if given, else ZENOH_MODE, else `peer` for a service outside the secure profile
    and `client` for everything else. ValueError for a mode that is not one of MODES."""
    mode = explicit or env.get(MODE_ENV, "").strip() or ("peer" if service and not secure else "client")
    if mode not in MODES:
        raise ValueError(f"{MODE_ENV} must be 'client' or 'peer', got {mode!r}")
    return mode


def is_loopback(endpoint: str) -> bool:
    """`tcp/127.0.0.1:7447`, `tcp/localhost:7447`, `tcp/[::1]:7447`: an endpoint on this host only."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    host = address.rpartition(":")[0]
    return host.startswith("127.") or host in _LOOPBACK_HOSTS


def peer_listen(connect: Sequence[str], env: Mapping[str, str]) -> list[str]:
    """Where a peer listens: ZENOH_PEER_LISTEN's endpoints (each checked: port 0 is a free one),
    else a free port on loopback when every router endpoint is on loopback, else on every
    interface. ValueError naming ZENOH_PEER_LISTEN for a malformed endpoint."""
    text = env.get(LISTEN_ENV, "").strip()
    if text:
        items = [item.strip() for item in text.split(",") if item.strip()]
        return [check_endpoint(item, LISTEN_ENV, any_port=True) for item in items]
    if connect and all(is_loopback(e) for e in connect):
        return [LOOPBACK_LISTEN]
    return [ANY_LISTEN]
