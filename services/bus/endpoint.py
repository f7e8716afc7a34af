"""Checking a Zenoh endpoint before anything is started with it (no zenoh import: pure text).

Zenoh itself takes `garbage` or `tcp/127.0.0.1:99999` only when a session or a router opens it,
in a process already started: the router crash-looped through its restarts and the services
retried for their whole wait. The tool checks every endpoint it is given (`crossllm run
--endpoint`, `--connect` of view, watch and stop, a campaign's `--endpoint`) up front instead, so
that a typo is one line and exit 2.
"""

from __future__ import annotations

import ipaddress
import re

SCHEMES = ("tcp", "tls", "udp", "quic")
"""The transports the tool's endpoints use (Zenoh's `proto/address`)."""
_HOSTNAME = re.compile(
    r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*"
)


def check_endpoint(text: str, what: str, *, any_port: bool = False) -> str:
    """`text` if it is `SCHEME/HOST:PORT` (a Zenoh endpoint, optionally with Zenoh's `?metadata`
    or `#config` tail): SCHEME one of SCHEMES, HOST a hostname, an IPv4 address or a bracketed
    IPv6 one, PORT 1-65535, or 0 with `any_port` (a router of one's own on a free port). Else
    ValueError naming `what` (the option) and what is wrong."""
    scheme, slash, address = text.partition("/")
    example = "e.g. tcp/127.0.0.1:7447"
    if not slash or scheme not in SCHEMES:
        raise ValueError(
            f"{what} {text!r}: expected SCHEME/HOST:PORT with SCHEME one of {', '.join(SCHEMES)} ({example})"
        )
    address = re.split(r"[?#]", address, maxsplit=1)[0]
    host, colon, port_text = address.rpartition(":")
    if not colon or not host:
        raise ValueError(f"{what} {text!r}: expected HOST:PORT after {scheme}/ ({example})")
    if not port_text.isascii() or not port_text.isdigit() or len(port_text) > 5:
        raise ValueError(f"{what} {text!r}: port {port_text!r} is not a number")
    port = int(port_text)
    low = 0 if any_port else 1
    if not low <= port <= 65535:
        zero = " (0: a free port, for a router started here)" if any_port else ""
        raise ValueError(f"{what} {text!r}: port {port} is outside {low}-65535{zero}")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(f"{what} {text!r}: {host} is not an IPv6 address") from None
    elif not _HOSTNAME.fullmatch(host):
        raise ValueError(f"{what} {text!r}: {host!r} is not a host name or address")
    return text


def check_endpoints(text: str, what: str) -> list[str]:
    """A comma-separated list of endpoints (`--connect a,b`), each checked; at least one."""
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise ValueError(f"{what} {text!r}: no endpoint given (e.g. tcp/127.0.0.1:7447)")
    return [check_endpoint(item, what) for item in items]
