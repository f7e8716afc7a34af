"""The in-memory bus: every service of one process on one event loop, same wire format.

Messages are encoded and decoded exactly as on Zenoh, so validation, the registry and the
services' message handling are exercised for real; only the network is missing.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from dataclasses import dataclass, field

from contracts.keys import matches
from contracts.messages import Message
from contracts.registry import (
    InvalidMessage,
    decode,
    decode_reply,
    decode_request,
    encode,
    topic_for,
)
from services.bus.core import (
    BusError,
    BusStats,
    Presence,
    PresenceWatch,
    QueryHandler,
    Sample,
    Subscription,
    count_invalid,
)


@dataclass
class _Handle:
    release: object

    def close(self) -> None:
        release = self.release
        self.release = None
        if callable(release):
            release()


@dataclass
class MemoryHub:
    """The shared 'network' of in-memory buses."""

    subscribers: list[tuple[str, Subscription, BusStats]] = field(default_factory=list)
    queryables: list[tuple[str, QueryHandler, BusStats]] = field(default_factory=list)
    tokens: dict[str, int] = field(default_factory=dict)
    watchers: list[tuple[str, PresenceWatch]] = field(default_factory=list)

    def deliver(self, key: str, payload: bytes) -> None:
        delivered: set[int] = set()
        for pattern, sub, stats in list(self.subscribers):
            if id(sub) in delivered or not matches(pattern, key):
                continue
            delivered.add(id(sub))
            try:
                message = decode(key, payload)
            except InvalidMessage as exc:
                count_invalid(stats, key, exc)
                continue
            if not sub.offer(Sample(key, message, len(payload))):
                stats.overflow += 1

    def set_token(self, key: str, delta: int) -> None:
        before = self.tokens.get(key, 0)
        self.tokens[key] = before + delta
        if (before == 0) != (self.tokens[key] == 0):
            alive = self.tokens[key] > 0
            for pattern, watch in list(self.watchers):
                if matches(pattern, key):
                    watch.queue.put_nowait(Presence(key, alive))


class MemoryBus:
    """A Bus over a MemoryHub (one per service, all sharing the hub)."""

    network_threads = False  # a sample arrives on the loop that published it

    def __init__(self, hub: MemoryHub) -> None:
        self.hub = hub
        self.stats = BusStats()
        self._handles: list[_Handle] = []
        self._loop: asyncio.AbstractEventLoop | None = None  # the loop it was first used on
        self._loop_thread = 0
        self._note_loop()

    def _note_loop(self) -> None:
        if self._loop is None:
            with contextlib.suppress(RuntimeError):
                self._loop = asyncio.get_running_loop()
                self._loop_thread = threading.get_ident()

    async def publish(self, key: str, message: Message) -> None:
        self.hub.deliver(key, encode(message))

    def publish_now(self, key: str, message: Message) -> None:
        """From the hub's loop or from any other thread (a hot path's worker): delivered on the
        loop, where every subscription of the hub lives."""
        if self._loop is None or self._loop_thread == threading.get_ident():
            self.hub.deliver(key, encode(message))
        else:
            self._loop.call_soon_threadsafe(self.hub.deliver, key, encode(message))

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Put arbitrary bytes on a key (tests of the validation edge)."""
        self.hub.deliver(key, payload)

    def subscribe(self, *patterns: str) -> Subscription:
        self._note_loop()
        entries: list[tuple[str, Subscription, BusStats]] = []

        def release() -> None:
            for entry in entries:
                if entry in self.hub.subscribers:
                    self.hub.subscribers.remove(entry)

        sub = Subscription(patterns, release, rejections=self.stats.rejections)
        entries.extend((pattern, sub, self.stats) for pattern in patterns)
        self.hub.subscribers.extend(entries)
        return sub

    def serve(self, pattern: str, handler: QueryHandler) -> _Handle:
        entry = (pattern, handler, self.stats)
        self.hub.queryables.append(entry)
        handle = _Handle(lambda: self.hub.queryables.remove(entry))
        self._handles.append(handle)
        return handle

    async def query(self, key: str, request: Message, timeout: float = 5.0) -> list[Message]:
        topic = topic_for(key)
        if topic is None or topic.reply is None:
            raise BusError(f"{key}: no query is registered for this key")
        return [decode_reply(key, reply) for reply in await self.query_raw(key, encode(request), timeout)]

    async def query_raw(self, key: str, payload: bytes, timeout: float = 5.0) -> list[bytes]:
        """A query with arbitrary request bytes; the queryable's bus counts what it rejects."""
        replies: list[bytes] = []
        for pattern, handler, stats in list(self.hub.queryables):
            if matches(pattern, key):
                try:
                    incoming = decode_request(key, payload)
                except InvalidMessage as exc:
                    count_invalid(stats, key, exc)
                    continue
                reply = await asyncio.wait_for(handler(key, incoming), timeout)
                if reply is not None:
                    replies.append(encode(reply))
        return replies

    def token(self, key: str) -> _Handle:
        self.hub.set_token(key, +1)
        handle = _Handle(lambda: self.hub.set_token(key, -1))
        self._handles.append(handle)
        return handle

    def watch_presence(self, pattern: str) -> PresenceWatch:
        entry: tuple[str, PresenceWatch]

        def release() -> None:
            if entry in self.hub.watchers:
                self.hub.watchers.remove(entry)

        watch = PresenceWatch(release)
        entry = (pattern, watch)
        for key, count in self.hub.tokens.items():
            if count > 0 and matches(pattern, key):
                watch.queue.put_nowait(Presence(key, True))
        self.hub.watchers.append(entry)
        return watch

    async def alive_now(self, pattern: str, timeout_s: float) -> set[str]:
        return {key for key, count in self.hub.tokens.items() if count > 0 and matches(pattern, key)}

    async def close(self) -> None:
        for handle in self._handles:
            handle.close()
        self._handles.clear()
        for pattern, sub, stats in list(self.hub.subscribers):
            if stats is self.stats:
                self.hub.subscribers.remove((pattern, sub, stats))
