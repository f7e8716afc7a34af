"""The transport seam: one small `Bus` interface, an in-memory and a Zenoh implementation.

Services talk only through a Bus. Bytes become validated contract models once, in the adapter
(`contracts.registry.decode`); a sample that fails validation is counted, logged and dropped.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Protocol

from crossllm.contracts.messages import Message

log = logging.getLogger("crossllm.bus")

QueryHandler = Callable[[str, Message], Awaitable[Message | None]]
QUEUE_SIZE = 100_000  # per subscription; the lock-step protocol keeps far fewer in flight


class BusError(RuntimeError):
    """The bus could not do what was asked (no router reachable, query without an answer)."""


@dataclass
class Sample:
    key: str
    message: Message


@dataclass
class Presence:
    """A liveliness change: `alive` False means the token's owner went away (or was killed)."""

    key: str
    alive: bool


@dataclass
class BusStats:
    invalid: int = 0  # samples dropped because they failed validation
    overflow: int = 0  # samples dropped because a subscriber queue was full
    last_error: str = ""
    by_key: dict[str, int] = field(default_factory=dict)


class Subscription:
    """An async stream of validated samples for one key expression pattern."""

    def __init__(
        self, patterns: tuple[str, ...], close: Callable[[], None], maxsize: int = QUEUE_SIZE
    ) -> None:
        self.patterns = patterns
        self.queue: asyncio.Queue[Sample] = asyncio.Queue(maxsize)
        self._close = close

    async def get(self, timeout: float | None = None) -> Sample:
        if timeout is None:
            return await self.queue.get()
        return await asyncio.wait_for(self.queue.get(), timeout)

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> Sample:
        return await self.queue.get()

    def close(self) -> None:
        self._close()


class PresenceWatch:
    """An async stream of liveliness changes (current tokens are reported first as alive)."""

    def __init__(self, close: Callable[[], None]) -> None:
        self.queue: asyncio.Queue[Presence] = asyncio.Queue()
        self._close = close

    async def get(self, timeout: float | None = None) -> Presence:
        if timeout is None:
            return await self.queue.get()
        return await asyncio.wait_for(self.queue.get(), timeout)

    def close(self) -> None:
        self._close()


class Closeable(Protocol):
    def close(self) -> None: ...


class Bus(Protocol):
    """What a service needs from the network."""

    stats: BusStats

    async def publish(self, key: str, message: Message) -> None: ...
    def subscribe(self, *patterns: str) -> Subscription:
        """One ordered stream of every sample matching any of the patterns."""
        ...

    def serve(self, pattern: str, handler: QueryHandler) -> Closeable: ...
    async def query(self, key: str, request: Message, timeout: float = 5.0) -> list[Message]: ...
    def token(self, key: str) -> Closeable: ...
    def watch_presence(self, pattern: str) -> PresenceWatch: ...
    async def close(self) -> None: ...


def count_invalid(stats: BusStats, key: str, error: Exception) -> None:
    stats.invalid += 1
    stats.by_key[key] = stats.by_key.get(key, 0) + 1
    stats.last_error = str(error)
    log.warning("dropped invalid message: %s", error)
