"""Which Zenoh mode a session runs in and where a peer listens (services/bus/peering.py), with
hand-written expectations: services are peers, readers and the secure profile clients,
ZENOH_MODE overrides, and a peer listens where the others can reach it."""

from __future__ import annotations

import pytest

from services.bus.peering import is_loopback, peer_listen, session_mode


@pytest.mark.parametrize(
    ("explicit", "env", "service", "secure", "want"),
    [
        (None, {}, True, False, "peer"),  # a service of a plain run
        (None, {}, False, False, "client"),  # watch, the view, progress, bench, the nemesis' intruder
        (None, {}, True, True, "client"),  # the secure profile: through the router's access control
        (None, {"ZENOH_MODE": "client"}, True, False, "client"),  # the environment overrides
        (None, {"ZENOH_MODE": "peer"}, False, False, "peer"),
        (None, {"ZENOH_MODE": " "}, True, False, "peer"),  # blank: unset
        ("client", {"ZENOH_MODE": "peer"}, True, False, "client"),  # an explicit argument wins
    ],
)
def test_the_session_mode(
    explicit: str | None, env: dict[str, str], service: bool, secure: bool, want: str
) -> None:
    assert session_mode(explicit, env, service=service, secure=secure) == want


def test_an_unknown_mode_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"ZENOH_MODE must be 'client' or 'peer', got 'router'"):
        session_mode(None, {"ZENOH_MODE": "router"}, service=True, secure=False)


@pytest.mark.parametrize(
    ("endpoint", "want"),
    [
        ("tcp/127.0.0.1:7447", True), ("tcp/127.8.0.1:7447", True), ("tcp/localhost:7447", True),
        ("tcp/[::1]:7447", True), ("tcp/zenoh:7447", False), ("tcp/10.0.0.5:7447", False),
        ("tls/router:7447", False), ("tcp/127.0.0.1:7447#iface=lo", True),
    ],
)  # fmt: skip
def test_loopback_endpoints(endpoint: str, want: bool) -> None:
    assert is_loopback(endpoint) is want


def test_a_peer_listens_on_loopback_beside_a_loopback_router_and_on_every_interface_otherwise() -> None:
    assert peer_listen(["tcp/127.0.0.1:41234"], {}) == ["tcp/127.0.0.1:0"]
    assert peer_listen(["tcp/zenoh:7447"], {}) == ["tcp/0.0.0.0:0"]  # compose, Kubernetes
    assert peer_listen(["tcp/127.0.0.1:7447", "tcp/10.0.0.5:7447"], {}) == ["tcp/0.0.0.0:0"]


def test_zenoh_peer_listen_says_where_and_is_checked() -> None:
    env = {"ZENOH_PEER_LISTEN": "tcp/0.0.0.0:7448, tcp/[::]:0"}
    assert peer_listen(["tcp/127.0.0.1:7447"], env) == ["tcp/0.0.0.0:7448", "tcp/[::]:0"]
    with pytest.raises(ValueError, match=r"ZENOH_PEER_LISTEN 'tcp/0.0.0.0:99999': port 99999 is outside"):
        peer_listen([], {"ZENOH_PEER_LISTEN": "tcp/0.0.0.0:99999"})
