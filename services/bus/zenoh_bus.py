"""The Zenoh bus: the only module that imports `zenoh`.

zenoh-python is synchronous and runs callbacks on its own threads. Each callback decodes and
validates the sample there, then hands it to the service's event loop with
`loop.call_soon_threadsafe` into a bounded asyncio queue. Messages the lock-step protocol cannot
lose go out with reliable delivery and BLOCK congestion control (DROP lost up to a third of a
burst in our measurements). Every session is closed on every exit path: an unclosed session
keeps the process alive.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import threading
from collections.abc import Awaitable, Sequence
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any

import zenoh

from crossllm.contracts.messages import Message
from crossllm.contracts.registry import (
    InvalidMessage,
    decode,
    decode_reply,
    decode_request,
    encode,
    topic_for,
)
from crossllm.services.bus import (
    BusError,
    BusStats,
    Presence,
    PresenceWatch,
    QueryHandler,
    Sample,
    Subscription,
    count_invalid,
)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def session_config(mode: str, connect: Sequence[str] = (), listen: Sequence[str] = ()) -> zenoh.Config:
    """Explicit endpoints, multicast scouting off: nothing is discovered behind our back."""
    conf: dict[str, Any] = {"mode": mode, "scouting": {"multicast": {"enabled": False}}}
    if connect:
        conf["connect"] = {"endpoints": list(connect)}
    if listen:
        conf["listen"] = {"endpoints": list(listen)}
    return zenoh.Config.from_json5(json.dumps(conf))


def open_session(mode: str, connect: Sequence[str] = (), listen: Sequence[str] = ()) -> zenoh.Session:
    try:
        return zenoh.open(session_config(mode, connect, listen))
    except zenoh.ZError as exc:
        where = ", ".join(connect or listen) or "(no endpoint)"
        raise BusError(f"cannot open a Zenoh {mode} session at {where}: {exc}") from exc


@dataclass
class _Declared:
    entity: Any

    def close(self) -> None:
        entity, self.entity = self.entity, None
        if entity is not None:
            with contextlib.suppress(zenoh.ZError):  # the session may already be closed
                entity.undeclare()


async def _as_coroutine(awaitable: Awaitable[Message | None]) -> Message | None:
    return await awaitable


class ZenohBus:
    """A Bus over one Zenoh session (client of a router by default)."""

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.loop = loop
        self.stats = BusStats()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[_Declared] = []
        self._closed = False

    @classmethod
    async def connect(
        cls,
        endpoints: Sequence[str] = (DEFAULT_ENDPOINT,),
        mode: str | None = None,
        wait_s: float = 30.0,
    ) -> ZenohBus:
        """Open a session, retrying while the router is not up yet (compose starts in parallel).

        Mode `client` (default) routes everything through the router; `peer` (ZENOH_MODE=peer,
        listening on ZENOH_PEER_LISTEN, loopback by default) lets services talk directly, one
        network hop instead of two, which the lock-step tick protocol feels.
        """
        mode = mode or os.environ.get("ZENOH_MODE", "client")
        if mode not in ("client", "peer"):
            raise BusError(f"ZENOH_MODE must be 'client' or 'peer', got {mode!r}")
        listen = [os.environ.get("ZENOH_PEER_LISTEN", "tcp/127.0.0.1:0")] if mode == "peer" else []
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait_s
        while True:
            try:
                session = await asyncio.to_thread(open_session, mode, endpoints, listen)
                return cls(session, loop)
            except BusError:
                if loop.time() > deadline:
                    raise
                await asyncio.sleep(0.25)

    # -- pub/sub ----------------------------------------------------------------------------
    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            topic = topic_for(key)
            reliable = topic.reliable if topic else True
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK
                if reliable
                else zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
            )
            self._publishers[key] = pub
        return pub

    async def publish(self, key: str, message: Message) -> None:
        self._publisher(key).put(encode(message))

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Put arbitrary bytes on a key (tests of the validation edge)."""
        self._publisher(key).put(payload)

    def _offer(self, sub: Subscription, sample: Sample) -> None:
        if not sub.offer(sample):
            self.stats.overflow += 1

    def subscribe(self, *patterns: str) -> Subscription:
        declared = [_Declared(None) for _ in patterns]

        def close() -> None:
            for handle in declared:
                handle.close()

        sub = Subscription(patterns, close, rejections=self.stats.rejections)

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                message = decode(key, sample.payload.to_bytes())
            except InvalidMessage as exc:
                self.loop.call_soon_threadsafe(count_invalid, self.stats, key, exc)
                return
            if not self.loop.is_closed():
                self.loop.call_soon_threadsafe(self._offer, sub, Sample(key, message))

        for pattern, handle in zip(patterns, declared, strict=True):
            handle.entity = self.session.declare_subscriber(pattern, on_sample)
            self._declared.append(handle)
        return sub

    # -- queries ----------------------------------------------------------------------------
    def serve(self, pattern: str, handler: QueryHandler) -> _Declared:
        """A queryable whose handler runs on the service's loop (single-threaded state)."""

        def on_query(query: zenoh.Query) -> None:
            key = str(query.key_expr)
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b"{}"
                request = decode_request(key, payload)
                future = asyncio.run_coroutine_threadsafe(_as_coroutine(handler(key, request)), self.loop)
                reply = future.result(timeout=10.0)
                if reply is not None:
                    query.reply(key, encode(reply))
            except InvalidMessage as exc:
                self.loop.call_soon_threadsafe(count_invalid, self.stats, key, exc)
                query.reply_err(str(exc).encode())
            except (FutureTimeout, RuntimeError) as exc:
                query.reply_err(f"{key}: handler failed: {exc!r}".encode())
            finally:
                query.drop()

        declared = _Declared(self.session.declare_queryable(pattern, on_query))
        self._declared.append(declared)
        return declared

    async def query(self, key: str, request: Message, timeout: float = 5.0) -> list[Message]:
        topic = topic_for(key)
        if topic is None or topic.reply is None:
            raise BusError(f"{key}: no query is registered for this key")

        def run() -> list[Message]:
            out: list[Message] = []
            for reply in self.session.get(key, payload=encode(request), timeout=timeout):
                if reply.ok is None:
                    continue
                try:
                    out.append(decode_reply(key, reply.ok.payload.to_bytes()))
                except InvalidMessage as exc:
                    self.loop.call_soon_threadsafe(count_invalid, self.stats, key, exc)
            return out

        return await asyncio.to_thread(run)

    async def query_raw(self, key: str, payload: bytes, timeout: float = 5.0) -> list[bytes]:
        """A query with arbitrary request bytes (tests of the validation edge): the ok replies."""

        def run() -> list[bytes]:
            return [
                reply.ok.payload.to_bytes()
                for reply in self.session.get(key, payload=payload, timeout=timeout)
                if reply.ok is not None
            ]

        return await asyncio.to_thread(run)

    # -- presence ---------------------------------------------------------------------------
    def token(self, key: str) -> _Declared:
        declared = _Declared(self.session.liveliness().declare_token(key))
        self._declared.append(declared)
        return declared

    def watch_presence(self, pattern: str) -> PresenceWatch:
        declared = _Declared(None)
        watch = PresenceWatch(declared.close)

        def on_change(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            if not self.loop.is_closed():
                self.loop.call_soon_threadsafe(watch.queue.put_nowait, Presence(str(sample.key_expr), alive))

        declared.entity = self.session.liveliness().declare_subscriber(pattern, on_change, history=True)
        self._declared.append(declared)
        return watch

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for declared in self._declared:
            declared.close()
        for pub in self._publishers.values():
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        await asyncio.to_thread(self.session.close)


def router_reachable(endpoint: str) -> bool:
    """True when a router already listens there (a client session opens at once, or fails)."""
    try:
        session = open_session("client", [endpoint])
    except BusError:
        return False
    session.close()
    return True


def run_router(listen: Sequence[str] = (DEFAULT_ENDPOINT,), stop: threading.Event | None = None) -> None:
    """A Zenoh router (no zenohd exists here: a Python session in router mode is a real one)."""
    session = open_session("router", listen=listen)
    try:
        (stop or threading.Event()).wait()
    finally:
        session.close()
