"""The router service: a Zenoh router for hosts without zenohd (a Python session in router mode is a
real router). `python -m services.router` (what `crossllm serve router` executes) runs it
until SIGTERM or SIGINT and closes the session on the way out.

With `--secure DIR` (CROSSLLM_SECURE_DIR; a profile of `crossllm secure init`, or its router/
directory) it is the secure profile's router: mTLS listener, usrpwd dictionary, access control
(DIR/router/router.json5); `--listen` must then be tls/. RUST_LOG turns on Zenoh's own log, e.g.
`RUST_LOG=zenoh::net::routing::interceptor::access_control=trace` logs every ACL decision.

A router needs zenoh and nothing of the bus (no contract models, no signing): this module imports
zenoh itself, besides services/bus/zenoh_bus.py the only one that does, so that a router process
starts in a few hundredths of a second of imports instead of the whole package's ~0.4 s (every run
waits for its router before anything else starts).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click
import zenoh

from services import health
from services.ready import READY_FILE_ENV, write_ready_file

log = logging.getLogger("crossllm.serve")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # services/bus/zenoh_bus.py's (tests/unit/test_router.py)
SECURE_DIR_ENV = "CROSSLLM_SECURE_DIR"  # services/bus/zenoh_bus.py's
EXIT_DONE, EXIT_FAILED = 0, 1  # services/runtime.py's
NO_SCOUTING_DELAY = {"multicast": {"enabled": False}, "delay": 0}
"""Scouting of the router: none by multicast, and no wait in `zenoh.open` for peers to connect
(Zenoh's default `scouting/delay` is 500 ms; a router that connects to nothing waited it out on
every start, the largest part of a run's start-up)."""


class RouterError(Exception):
    """The router cannot start: its configuration is wrong or its endpoint cannot be bound."""


def _require_tls(endpoints: Sequence[str]) -> None:
    plain = [e for e in endpoints if not e.startswith("tls/")]
    if plain:
        raise RouterError(
            "the router: the secure profile talks TLS only; use tls/HOST:PORT endpoints, "
            f"not {', '.join(plain)}"
        )


def router_config(listen: Sequence[str]) -> zenoh.Config:
    """A router on explicit endpoints, multicast scouting off (nothing discovered behind our back)
    and no scouting delay (`NO_SCOUTING_DELAY`)."""
    conf: dict[str, Any] = {"mode": "router", "scouting": NO_SCOUTING_DELAY}
    if listen:
        conf["listen"] = {"endpoints": list(listen)}
    return zenoh.Config.from_json5(json.dumps(conf))


def secure_router_config(directory: str | Path, listen: Sequence[str] = ()) -> zenoh.Config:
    """The router's configuration of a secure profile (DIR/router/router.json5, or router.json5 in
    the router's own mounted directory), its files re-pointed to where the profile is now and its
    listen endpoints (tls/ only) replaced by `listen` when given."""
    base = Path(directory)
    if (base / "router" / "router.json5").is_file():
        base = base / "router"
    path = base / "router.json5"
    if not path.is_file():
        raise RouterError(f"{SECURE_DIR_ENV}={directory}: no router.json5 (crossllm secure init DIR)")
    if listen:
        _require_tls(listen)
    try:
        conf = zenoh.Config.from_file(str(path))
        files = {"root_ca_certificate": "ca.pem", "listen_certificate": "cert.pem",
                 "listen_private_key": "key.pem"}  # fmt: skip
        for option, name in files.items():
            conf.insert_json5(f"transport/link/tls/{option}", json.dumps(str(base / name)))
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(base / "users.txt")))
        conf.insert_json5("scouting/delay", "0")  # it connects to nothing (NO_SCOUTING_DELAY)
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    except zenoh.ZError as exc:
        raise RouterError(f"{path}: not a valid router configuration: {exc}") from exc
    return conf


def any_port(endpoint: str) -> bool:
    """`tcp/127.0.0.1:0` (the kernel picks the port) rather than a fixed one."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    return address.rpartition(":")[2] == "0"


def bound_endpoints(session: zenoh.Session, timeout_s: float = 5.0) -> list[str]:
    """Where a router session listens, ports resolved (its admin space's `locators`)."""
    for reply in session.get(f"@/{session.zid()}/router", timeout=timeout_s):
        if reply.ok is not None:
            locators = json.loads(reply.ok.payload.to_bytes()).get("locators")
            if isinstance(locators, list) and locators:
                return [str(locator) for locator in locators]
    raise RouterError("the router did not report its listen endpoints (admin space @/<zid>/router)")


def run_router(
    listen: Sequence[str] = (DEFAULT_ENDPOINT,),
    stop: threading.Event | None = None,
    secure_dir: str | Path | None = None,
    on_ready: Callable[[list[str]], None] | None = None,
) -> None:
    """A Zenoh router until `stop` is set. With `secure_dir` (default: CROSSLLM_SECURE_DIR) the
    secure profile's router: mTLS, usrpwd, access control. `on_ready` gets the endpoints it
    listens on once it does, ports resolved: an endpoint with port 0 (the kernel picks one) is read
    back from the router's admin space, which is switched on (read-only) only for such an endpoint."""
    zenoh.try_init_log_from_env()  # type: ignore[no-untyped-call]
    secure_dir = secure_dir or os.environ.get(SECURE_DIR_ENV) or None
    port_zero = any(any_port(e) for e in listen)
    conf = router_config(listen) if secure_dir is None else secure_router_config(secure_dir, listen)
    if port_zero:
        conf.insert_json5(
            "adminspace", json.dumps({"enabled": True, "permissions": {"read": True, "write": False}})
        )
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(listen) or "(its configured endpoints)"
        kind = "secure Zenoh router" if secure_dir else "Zenoh router"
        raise RouterError(f"cannot open the {kind} at {where}: {exc}") from exc
    try:
        if on_ready is not None:
            on_ready(bound_endpoints(session) if port_zero else list(listen))
        (stop or threading.Event()).wait()
    finally:
        session.close()  # type: ignore[no-untyped-call]


def serve(listen: Sequence[str], secure_dir: Path | None = None, ready_file: Path | None = None) -> int:
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    def listening(bound: list[str]) -> None:
        write_ready_file(ready_file, endpoints=bound)
        health.mark_up()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    health.beat_in_thread(os.environ.get(health.HEARTBEAT_ENV), stop)
    try:
        run_router(listen, stop, secure_dir, listening)
    except RouterError as exc:
        log.error("%s", exc)
        return EXIT_FAILED
    return EXIT_DONE


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--listen", envvar="ZENOH_LISTEN", default=DEFAULT_ENDPOINT, show_default=True,
              help="Endpoint(s) to listen on, comma-separated [ZENOH_LISTEN].")  # fmt: skip
@click.option("--secure", "secure_dir", envvar=SECURE_DIR_ENV, default=None,
              type=click.Path(path_type=Path, file_okay=False, exists=True),
              help=f"The secure profile's router: TLS, passwords, ACL [{SECURE_DIR_ENV}].")  # fmt: skip
@click.option("--ready-file", envvar=READY_FILE_ENV, default=None,
              type=click.Path(path_type=Path, dir_okay=False),
              help="Once listening, write the endpoints (ports resolved: port 0 = any free one) "
              f"to this JSON file [{READY_FILE_ENV}].")  # fmt: skip
@click.option("--log-level", envvar="CROSSLLM_LOG_LEVEL", default="INFO", show_default=True)
def main(listen: str, secure_dir: Path | None, ready_file: Path | None, log_level: str) -> None:
    """A Zenoh router (a Python session in router mode)."""
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    health.watch_log_writes()  # services/runtime.py's setup_logging, without its imports
    sys.exit(serve([e.strip() for e in listen.split(",") if e.strip()], secure_dir, ready_file))


if __name__ == "__main__":
    main()
