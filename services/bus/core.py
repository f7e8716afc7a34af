"""The bus itself: the `Bus` interface, `Subscription`, `Dispatch`, typed queries and the
validation counters (`Rejections`, `BusStats`) both implementations share; see services/bus/ for
what goes through it."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar, cast

from contracts.messages import Message
from contracts.registry import short_pattern

log = logging.getLogger("crossllm.bus")

M = TypeVar("M", bound=Message)
R = TypeVar("R")
QueryHandler = Callable[[str, Message], Awaitable[Message | None]]
QUERY_RETRY_FIRST_S, QUERY_RETRY_MAX_S = 0.01, 0.2  # query_until's pauses between tries
REJECT_LOG_EVERY_S = 10.0  # at most one summary line of rejections per this many seconds
QUEUE_SIZE = 100_000  # per subscription; the lock-step protocol keeps far fewer in flight
QUEUE_BYTES = 512 * 1024 * 1024  # per subscription: a flood of large messages cannot exhaust memory


class BusError(RuntimeError):
    """The bus could not do what was asked (no router reachable, query without an answer)."""


@dataclass
class Sample:
    key: str
    message: Message
    size: int = 0  # payload bytes (a subscription's queue is bounded in bytes too)
    sender: str = ""  # the signature's sender name (a keyed bus; "" when nothing was verified)


@dataclass
class Presence:
    """A liveliness change: `alive` False means the token's owner went away (or was killed)."""

    key: str
    alive: bool


class Rejections:
    """Messages not acted on, counted per (key pattern, reason): invalid at the edge (`too_large`,
    `not_json`, `too_deep`, `schema_version`, `invalid`, `unregistered_key`; and with a run key
    `unsigned`, `forged`, `replayed`, services/bus/signing.py) or out of protocol in a
    service (`stale`, `future`, `duplicate`, `conflict`, `unknown_robot`, `wrong_sender`, ...).

    Memory is bounded (patterns come from the topic map) and so is the log: the first rejection
    is logged at once, later ones as one summary line at most every `every_s` (`flush` writes the
    rest, e.g. at exit)."""

    def __init__(self, where: str = "bus", every_s: float = REJECT_LOG_EVERY_S) -> None:
        self.where = where
        self.every_s = every_s
        self.counts: dict[tuple[str, str], int] = {}
        self.total = 0
        self.version = 0  # bumped by every rejection (reporters publish when it changed)
        self.reported = 0  # the version the last report that went out carried (services/runtime.py)
        self._window: dict[tuple[str, str], int] = {}
        self._example = ""
        self._logged_at = -math.inf

    def note(self, key: str, reason: str, detail: str = "") -> None:
        ident = (short_pattern(key), reason)
        self.counts[ident] = self.counts.get(ident, 0) + 1
        self._window[ident] = self._window.get(ident, 0) + 1
        self.total += 1
        self.version += 1
        if detail:
            self._example = detail if len(detail) <= 300 else f"{detail[:300]}..."
        now = time.monotonic()
        if now - self._logged_at >= self.every_s:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        """Log what was rejected since the last summary line (nothing when nothing was)."""
        if not self._window:
            return
        self._logged_at = time.monotonic() if now is None else now
        window, self._window = self._window, {}
        parts = ", ".join(f"{pattern} {reason} x{n}" for (pattern, reason), n in sorted(window.items()))
        log.warning("%s: rejected %d message(s) since the last summary (%s); latest: %s; %d in all",
                    self.where, sum(window.values()), parts, self._example or "-", self.total)  # fmt: skip

    def snapshot(self) -> list[tuple[str, str, int]]:
        return [(pattern, reason, n) for (pattern, reason), n in sorted(self.counts.items())]


@dataclass
class BusStats:
    overflow: int = 0  # samples dropped because a subscriber queue was full
    rejections: Rejections = field(default_factory=Rejections)

    @property
    def invalid(self) -> int:
        """Samples dropped at the edge because they failed validation."""
        return sum(n for (_, reason), n in self.rejections.counts.items() if reason in EDGE_REASONS)


EDGE_REASONS = frozenset(
    {"too_large", "not_json", "too_deep", "schema_version", "invalid", "unregistered_key",
     "unsigned", "forged", "replayed"}
)  # fmt: skip


class Unexpected:
    """Counts messages of a type nobody handles (reason `unexpected_type`) in `rejections`."""

    def __init__(self, where: str, rejections: Rejections | None = None) -> None:
        self.where = where
        self.rejections = rejections if rejections is not None else Rejections(where)

    @property
    def count(self) -> int:
        return sum(n for (_, reason), n in self.rejections.counts.items() if reason == "unexpected_type")

    def note(self, key: str, message: Message) -> None:
        self.rejections.note(key, "unexpected_type", f"{self.where}: {type(message).__name__} on {key}")


Pending = Sample | Callable[[], Sample | None]
"""What a worker thread takes from a `Hot` inbox: a sample, or the bus's call that verifies and
decodes one on that thread (None: it was rejected at the edge, and counted)."""


class Inbox(Protocol):
    """Where a subscription taken over by a worker (services/bus/hot.py) puts its samples, as
    (tag, Pending), on whatever thread they arrive (a queue.SimpleQueue, or `Inline`)."""

    def put(self, item: tuple[str, Pending]) -> None: ...


def taken(item: Pending) -> Sample | None:
    """The sample of a `Pending` (verified and decoded now if it was not yet)."""
    return item if isinstance(item, Sample) else item()


class Subscription:
    """An async stream of validated samples for one key expression pattern.

    `fail(exc)` ends the stream with an error, in stream order: the samples that arrived before
    it are still delivered, then a pending `get()` and every later one raise `exc`; a sample
    arriving after it is dropped.

    For a hot path a worker thread can take the stream over (services/bus/hot.py): from then on the samples
    (the ones already queued first) go to the worker's inbox, in order, until it hands them back.
    `switch_lock` and `flush` are the bus's: the lock under which its network threads route a
    sample, and the call that runs the hand-overs it queued for the loop but not yet ran.
    """

    def __init__(
        self,
        patterns: tuple[str, ...],
        close: Callable[[], None],
        maxsize: int = QUEUE_SIZE,
        rejections: Rejections | None = None,
        switch_lock: Any = None,
        flush: Callable[[], None] = lambda: None,
    ) -> None:
        self.patterns = patterns
        self.queue: asyncio.Queue[Sample | None] = asyncio.Queue(maxsize)  # None: the failure
        self.queued_bytes = 0
        self.max_bytes = QUEUE_BYTES
        self._close = close
        self._failure: BaseException | None = None
        self.unexpected = Unexpected(f"subscription {', '.join(patterns)}", rejections)
        self.switch_lock = switch_lock if switch_lock is not None else contextlib.nullcontext()
        self._flush = flush
        self.worker: tuple[Inbox, str] | None = None  # (inbox, tag)

    def offer(self, sample: Sample) -> bool:
        """Queue a sample from the bus; False when the queue is full (the sample is lost)."""
        if self.worker is not None:
            inbox, tag = self.worker
            inbox.put((tag, sample))
            return True
        if self._failure is not None:
            return True  # the stream has ended: nobody will read it
        if self.queued_bytes + sample.size > self.max_bytes:
            return False
        try:
            self.queue.put_nowait(sample)
        except asyncio.QueueFull:
            return False
        self.queued_bytes += sample.size
        return True

    async def get(self, timeout: float | None = None) -> Sample:
        if self._failure is not None and self.queue.empty():
            raise self._failure.with_traceback(None)
        if not self.queue.empty():  # already here: no timer, no task (the lock-step hot path)
            sample = self.queue.get_nowait()
        elif timeout is None:
            sample = await self.queue.get()
        else:  # asyncio.timeout, not wait_for: no task per wait (a reply per robot per tick waits here)
            async with asyncio.timeout(timeout):
                sample = await self.queue.get()
        if sample is None:
            assert self._failure is not None, "only fail() queues None"
            self._mark_end()  # for the next get, or another getter waiting too
            raise self._failure.with_traceback(None)
        self.queued_bytes -= sample.size
        return sample

    async def receive(self, model: type[M], timeout: float | None = None) -> M:
        """The next message of type `model` (each wait up to `timeout`); a message of another
        type is counted in `unexpected`, logged at a bounded rate and skipped."""
        while True:
            sample = await self.get(timeout)
            if isinstance(sample.message, model):
                return sample.message
            self.unexpected.note(sample.key, sample.message)

    def fail(self, exc: BaseException) -> None:
        """End the stream with `exc` after the samples already queued (the first failure wins)."""
        if self._failure is None:
            self._failure = exc
            self._mark_end()

    def _mark_end(self) -> None:
        # a full queue has no getter waiting; `get` raises once it is drained
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(None)

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> Sample:
        return await self.get()

    def close(self) -> None:
        self._close()

    def _to_worker(self, inbox: Inbox, tag: str) -> None:
        """From now on the samples go to `inbox` as (tag, sample), after the ones queued here."""
        if self._failure is not None:
            raise self._failure.with_traceback(None)
        with self.switch_lock:
            while not self.queue.empty():
                sample = self.queue.get_nowait()
                assert sample is not None, "only fail() queues None"
                self.queued_bytes -= sample.size
                inbox.put((tag, sample))
            self.worker = (inbox, tag)
            self._flush()  # what the bus had received but not yet handed to the loop comes next

    def _to_loop(self, items: list[Pending]) -> None:
        """Back to the loop (already switched: `worker` is None), with what the worker did not
        take queued first, in order: this runs on the loop, so no hand-over of the bus runs first."""
        for item in items:
            sample = taken(item)
            if sample is not None and not self.offer(sample):
                self.unexpected.rejections.note(sample.key, "overflow", "queue full handing back")


Handler = Callable[[str, M], Awaitable[R | None]]
_AnyHandler = Callable[[str, Message], Awaitable[R | None]]


class Dispatch(Generic[R]):
    """A handler table `{message type: async handler(key, message)}` for one stream.

    `await dispatch(sample)` runs the handler of the sample's type (the most derived registered
    class) and returns what it returns; a sample of a type without a handler is counted in
    `unexpected` and logged at a bounded rate instead of failing. `run(sub)` handles a
    subscription's samples one at a time, in arrival order, until a handler returns non-None.
    """

    def __init__(self, where: str, rejections: Rejections | None = None) -> None:
        self.where = where
        self._handlers: dict[type, _AnyHandler[R]] = {}
        self.unexpected = Unexpected(where, rejections)

    def on(self, model: type[M], handler: Handler[M, R]) -> Dispatch[R]:
        """Register `handler` for messages of type `model` (returns self, to chain)."""
        if model in self._handlers:
            raise ValueError(f"{self.where}: two handlers for {model.__name__}")
        # routed by type in `_handler_of`, so the handler only ever sees an `M`
        self._handlers[model] = cast(_AnyHandler[R], handler)
        return self

    def _handler_of(self, kind: type) -> _AnyHandler[R] | None:
        handler = self._handlers.get(kind)
        if handler is None:
            handler = next((self._handlers[b] for b in kind.__mro__[1:] if b in self._handlers), None)
        return handler

    async def __call__(self, sample: Sample) -> R | None:
        handler = self._handler_of(type(sample.message))
        if handler is None:
            self.unexpected.note(sample.key, sample.message)
            return None
        return await handler(sample.key, sample.message)

    async def run(self, sub: Subscription) -> R:
        """Handle every sample of `sub` in order until a handler returns a result (returned)."""
        while True:
            result = await self(await sub.get())
            if result is not None:
                return result


class TypedQuery(Generic[M]):
    """A queryable handler that only sees requests of type `model`: any other request is counted
    in `unexpected`, logged at a bounded rate and answered with None (no reply)."""

    def __init__(self, model: type[M], handler: Callable[[str, M], Awaitable[Message | None]]) -> None:
        self.model = model
        self.handler = handler
        self.unexpected = Unexpected(f"queryable of {model.__name__}")

    async def __call__(self, key: str, request: Message) -> Message | None:
        if not isinstance(request, self.model):
            self.unexpected.note(key, request)
            return None
        return await self.handler(key, request)


def query_handler(model: type[M], handler: Callable[[str, M], Awaitable[Message | None]]) -> QueryHandler:
    """`bus.serve(key, query_handler(m.SlotClaim, self._on_claim))`: a typed query handler."""
    return TypedQuery(model, handler)


_unexpected_replies = Unexpected("query replies")


async def query_typed(bus: Bus, key: str, request: Message, reply: type[M], timeout: float = 5.0) -> list[M]:
    """`bus.query`, keeping the replies of type `reply` (any other is counted and logged)."""
    out: list[M] = []
    for message in await bus.query(key, request, timeout):
        if isinstance(message, reply):
            out.append(message)
        else:
            _unexpected_replies.note(key, message)
    return out


async def query_until(
    bus: Bus,
    key: str,
    request: Message,
    reply: type[M],
    timeout_s: float,
    what: str,
    accept: Callable[[M], bool] = lambda _: True,
) -> M:
    """Query `key` until a reply of type `reply` that `accept`s comes back (2 s per try; the
    pause between tries starts at 10 ms and doubles up to 0.2 s: at start-up the answer is often
    a few ms away); after `timeout_s` a BusError says "`what` within N s"."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    pause = QUERY_RETRY_FIRST_S
    while True:
        for message in await query_typed(bus, key, request, reply, timeout=2.0):
            if accept(message):
                return message
        if asyncio.get_running_loop().time() > deadline:
            raise BusError(f"{what} within {timeout_s:.0f} s")
        await asyncio.sleep(pause)
        pause = min(2 * pause, QUERY_RETRY_MAX_S)


class PresenceWatch:
    """An async stream of liveliness changes (current tokens are reported first as alive)."""

    def __init__(self, close: Callable[[], None]) -> None:
        self.queue: asyncio.Queue[Presence] = asyncio.Queue()
        self._close = close

    async def get(self, timeout: float | None = None) -> Presence:
        if timeout is None:
            return await self.queue.get()
        async with asyncio.timeout(timeout):
            return await self.queue.get()

    def close(self) -> None:
        self._close()


class Closeable(Protocol):
    def close(self) -> None: ...


class Bus(Protocol):
    """What a service needs from the network."""

    stats: BusStats
    network_threads: bool
    """True when samples arrive on the bus's own threads (ZenohBus): a handler may then run right
    where they arrive (services/bus/hot.py `Inline`); False when they arrive on the publisher's
    loop (MemoryBus: handled there, a chain of handlers would never let the loop run)."""

    async def publish(self, key: str, message: Message) -> None: ...
    def publish_now(self, key: str, message: Message) -> None:
        """`publish` from any thread (a hot path's worker), without waiting."""
        ...

    def subscribe(self, *patterns: str) -> Subscription:
        """One ordered stream of every sample matching any of the patterns."""
        ...

    def serve(self, pattern: str, handler: QueryHandler) -> Closeable: ...
    async def query(self, key: str, request: Message, timeout: float = 5.0) -> list[Message]: ...
    def token(self, key: str) -> Closeable: ...
    def watch_presence(self, pattern: str) -> PresenceWatch: ...
    async def alive_now(self, pattern: str, timeout_s: float) -> set[str]:
        """The liveliness tokens matching `pattern` up now: a complete answer (within `timeout_s`)."""
        ...

    async def close(self) -> None: ...


def count_invalid(stats: BusStats, key: str, error: Exception) -> None:
    """A sample that failed validation at the edge: counted under its reason (never one log line each)."""
    stats.rejections.note(key, getattr(error, "reason", "invalid"), str(error))
