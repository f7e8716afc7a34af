"""Raw access to the Zenoh bus, beside the Bus seam: what the recorder and replay need, and the
wire-version check every service makes when it joins a run.

The recorder must keep what travelled, not what a service made of it: the key, the payload bytes
as they came, the signing attachment (sender, counter, the sender's clock), the router's Zenoh
timestamp and the time it arrived here; a replay must put bytes back on the bus with an
attachment of its own. `Tap` is that: a client session with an undecoded, unverified subscriber
and a raw publisher. It reuses zenoh_bus's session helpers (explicit endpoints, no scouting, the
secure profile's identity) and leaves ZenohBus's hot path alone.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from contracts import keys
from services.bus.core import BusError
from services.bus.zenoh_bus import open_session

WIRE_CHECK_S = 2.0
"""How long a joining service waits for the router's answer to its wire-version query (a router
answers at once; this only bounds a router that does not answer)."""


@dataclass(frozen=True)
class RawSample:
    """One sample as it travelled."""

    key: str
    payload: bytes
    attachment: bytes | None
    received_ns: int  # this process's wall clock when the sample arrived (Unix ns)
    zenoh_ns: int | None  # the router's HLC timestamp, when it stamped the sample (Unix ns)


def _timestamp_ns(sample: zenoh.Sample) -> int | None:
    stamp = sample.timestamp
    if stamp is None:
        return None
    with contextlib.suppress(Exception):  # a timestamp we cannot read is no timestamp
        return int(stamp.get_time().timestamp() * 1e9)
    return None


def _raw(sample: zenoh.Sample) -> RawSample:
    attachment = sample.attachment
    return RawSample(
        str(sample.key_expr),
        bytes(sample.payload.to_bytes()),
        None if attachment is None else bytes(attachment.to_bytes()),
        time.time_ns(),
        _timestamp_ns(sample),
    )


class Tap:
    """A client session for raw samples: `capture` them, `put` bytes back; `close` it always."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._declared: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}

    @classmethod
    def open(cls, endpoints: Sequence[str], wait_s: float = 30.0) -> Tap:
        """Connect as a client (the environment's secure identity, if any), retrying until a router
        answers or `wait_s` passed (BusError then)."""
        deadline = time.monotonic() + wait_s
        while True:
            try:
                return cls(open_session("client", endpoints))
            except BusError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.25)

    def capture(self, pattern: str, on_sample: Callable[[RawSample], None]) -> None:
        """Every sample on `pattern`, undecoded and unverified, to `on_sample` on Zenoh's thread."""
        self._declared.append(self.session.declare_subscriber(pattern, lambda s: on_sample(_raw(s))))

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish bytes as they are: reliable, congestion control BLOCK (a replay drops nothing)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
            self._publishers[key] = pub
        pub.put(payload, attachment=attachment)

    def answer(self, key: str, reply: Callable[[], tuple[bytes, bytes | None]]) -> None:
        """A queryable on `key` answering every query with `reply()`: (payload, attachment)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                payload, attachment = reply()
                query.reply(key, payload, attachment=attachment)
            finally:
                query.drop()

        self._declared.append(self.session.declare_queryable(key, on_query))

    def token(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def close(self) -> None:
        for entity in [*self._declared, *self._publishers.values()]:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._declared, self._publishers = [], {}
        self.session.close()


# -- the wire version ------------------------------------------------------------------------
class WireVersionError(BusError):
    """The run speaks another wire version: joining it would be talking past each other."""


def wire_versions(session: zenoh.Session, run_id: str, timeout_s: float = WIRE_CHECK_S) -> dict[int, str]:
    """The wire versions the run's services declared (`keys.wire_token`), and a pre-version run's
    (0, from its `crossllm/<run>/alive/**` tokens): {version: one token key}."""
    found: dict[int, str] = {}
    for pattern in (keys.wire_tokens(run_id), keys.legacy_tokens(run_id)):
        for reply in session.liveliness().get(pattern, timeout=timeout_s):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            with contextlib.suppress(ValueError):
                found.setdefault(keys.wire_version_of(key), key)
    return found


def refusal(run_id: str, versions: dict[int, str]) -> str | None:
    """The message a service of this wire version gives when the run speaks another; None if not."""
    others = sorted(v for v in versions if v != keys.WIRE_VERSION)
    if not others:
        return None
    theirs, ours = others[-1], keys.WIRE_VERSION
    advice = "upgrade this crossllm" if theirs > ours else "downgrade this crossllm (or upgrade the run's)"
    return (
        f"run {run_id} speaks wire version v{theirs}; this crossllm speaks v{ours}: {advice} "
        f"(seen: {versions[theirs]})"
    )


def check_wire_version(session: zenoh.Session, run_id: str) -> None:
    """WireVersionError when the run already speaks another wire version (a race of two services
    starting in the same instant is not caught: each then hears nothing of the other)."""
    message = refusal(run_id, wire_versions(session, run_id))
    if message is not None:
        raise WireVersionError(message)
