"""The lock-step's hot path: a subscription's samples taken off the event loop and back.

`Hot` hands some subscriptions over to a worker: their samples go from the bus's network thread
straight to the worker's inbox, with no wake-up of the loop, and what the worker left goes back
to the loop in order. `Inline` is an inbox that goes one step further: it handles each sample
right where it arrives (Zenoh's network thread), with no thread woken at all, while the handler
takes it, and queues for its owner the samples it does not (services/world/ticks.py: the world's
tick; services/robot/ticks.py: the robot's). On a two-core machine a thread woken per message
cost ~100 us of a ~1 ms tick (issue #22).
"""

from __future__ import annotations

import queue
import threading
from collections import Counter
from collections.abc import Callable

from services.bus.core import Inbox, Pending, Sample, Subscription, taken

Handle = Callable[[str, Sample], bool]


class Hot:
    """A worker thread's inbox over some subscriptions: `with Hot(subs) as hot:` the samples of
    `subs[tag]` arrive in `hot.inbox` as (tag, Pending) instead of on the loop; on exit every
    sample the worker left (`hot.leave(tag, item)`, or never took) goes back to its
    subscription, in order. Entered and exited on the loop. `inbox` is a queue.SimpleQueue by
    default, or an `Inline`."""

    def __init__(self, subs: dict[str, Subscription], inbox: Inline | None = None) -> None:
        self.subs = subs
        self.inbox: queue.SimpleQueue[tuple[str, Pending]] | Inline = inbox or queue.SimpleQueue()
        self._left: dict[str, list[Pending]] = {tag: [] for tag in subs}
        self._entered: list[str] = []

    def leave(self, tag: str, item: Pending) -> None:
        """A sample the worker does not act on: back to its subscription on exit, in order."""
        self._left[tag].append(item)

    def __enter__(self) -> Hot:
        inbox: Inbox = self.inbox
        for tag, sub in self.subs.items():
            sub._to_worker(inbox, tag)
            self._entered.append(tag)
        return self

    def __exit__(self, *exc: object) -> None:
        for tag in self._entered:  # no new sample enters the inbox once every one is switched back
            with self.subs[tag].switch_lock:
                self.subs[tag].worker = None
        while True:
            try:
                tag, item = self.inbox.get_nowait()
            except queue.Empty:
                break
            if tag in self._left:
                self._left[tag].append(item)
        for tag in self._entered:
            self.subs[tag]._to_loop(self._left[tag])


class Inline:
    """An inbox that runs `handle(tag, sample)` on the thread the sample arrived on, under
    `lock`, while `handle` takes the samples (returns True). The samples it does not take are
    queued for the owner (`get`), and so is a sample that finds `lock` held (the owner is at
    work: the network thread never waits for it) or its tag's earlier samples still queued:
    per tag, nothing is handled out of order. The owner handles what it gets under `lock` and
    then calls `done(tag)`. An exception of `handle` is kept in `error` (the owner raises it)
    and stops the inline handling. `handle` may be set later (`start`): until then every sample
    is queued."""

    def __init__(self, handle: Handle | None = None) -> None:
        self.lock = threading.Lock()
        self.error: BaseException | None = None
        self.handled = 0  # samples `handle` took where they arrived
        self.passed = 0  # samples queued for the owner
        self.queued = threading.Event()  # set whenever something is queued for the owner
        self._handle = handle
        self._queue: queue.SimpleQueue[tuple[str, Pending]] = queue.SimpleQueue()
        self._backlog: Counter[str] = Counter()
        self._counts = threading.Lock()

    def start(self, handle: Handle) -> None:
        with self.lock:
            self._handle = handle

    def put(self, item: tuple[str, Pending]) -> None:
        tag, pending = item
        if self._backlog[tag] == 0 and self.error is None and self.lock.acquire(blocking=False):
            try:
                if self._handle is not None:
                    sample = taken(pending)
                    if sample is None:
                        return  # rejected at the edge (counted there)
                    pending = sample
                    if self._handle(tag, sample):
                        self.handled += 1
                        return
            except BaseException as exc:  # the owner raises it
                self.error = exc
            finally:
                self.lock.release()
        with self._counts:
            self._backlog[tag] += 1
            self.passed += 1
        self._queue.put((tag, pending))
        self.queued.set()

    def wake(self) -> None:
        """Wake the owner's `get` with ("", None) (a stop, a deadline)."""
        self._queue.put(("", nothing))
        self.queued.set()

    def get(self, timeout: float | None = None) -> tuple[str, Pending]:
        """The next queued sample; queue.Empty after `timeout`."""
        return self._queue.get(timeout=timeout)

    def get_nowait(self) -> tuple[str, Pending]:
        return self._queue.get_nowait()

    def empty(self) -> bool:
        return self._queue.empty()

    def done(self, tag: str) -> None:
        """The owner handled one of `tag`'s queued samples."""
        with self._counts:
            if self._backlog[tag] > 0:
                self._backlog[tag] -= 1


def nothing() -> None:
    """The item that carries no sample (what `Inline.wake` queues; a timeout's stand-in)."""
    return None
