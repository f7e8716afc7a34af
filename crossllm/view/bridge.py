"""The bridge from Zenoh to the view's state: subscriptions, presence and a few queries.

One Zenoh client session (the project's `ZenohBus`: every sample is decoded and validated by
`contracts.registry.decode` on the way in; what fails is counted, never handled) subscribes to the
run's keys below, routes each message by type (`Dispatch`) into `ViewState` and wakes the browsers'
streams (`Signal`). Queries fill in what a subscription cannot know: the world's configuration
(roster, world, K, T_max, its restore point: new runs and restarted worlds), the boards of rounds
that ended before the view started (`board/history`, else metrics' `metrics/summaries`) and the
last committed round (`metrics/state`).

Nothing it reads is trusted to be small: the subscriptions' queues are bounded in bytes as well as
in messages (what does not fit is dropped and counted as overflow), and the state bounds itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import TypeVar

from contracts import keys
from contracts import messages as m
from crossllm.view.state import ViewState
from services.bus import (
    Bus,
    BusError,
    Dispatch,
    PresenceWatch,
    Rejections,
    Subscription,
    query_typed,
)
from services.bus.credentials import SecureConfigError
from services.bus.zenoh_bus import ZenohBus

log = logging.getLogger("crossllm.view")

M = TypeVar("M", bound=m.Message)
SMALL_QUEUE_BYTES = 16 * 1024 * 1024  # status, progress, policies, boards, records...
LARGE_QUEUE_BYTES = 64 * 1024 * 1024  # tick batches (<= 32 MiB each) and LLM call rows (<= 8 MiB)
CONFIG_EVERY_S = 10.0  # re-ask the world while a run goes on (a restarted world has a new epoch)
CONFIG_RETRY_S = 2.0  # while the configuration is wanted (none yet, or a new run may have begun)
METRICS_EVERY_S = 5.0
QUERY_TIMEOUT_S = 2.0


class Signal:
    """Wakes every waiting stream when the state changed."""

    def __init__(self) -> None:
        self._event = asyncio.Event()

    def notify(self) -> None:
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def wait(self, timeout: float) -> bool:
        """True when notified within `timeout` seconds."""
        event = self._event
        try:
            await asyncio.wait_for(event.wait(), timeout)
        except TimeoutError:
            return False
        return True


def small_patterns(run_id: str) -> tuple[str, ...]:
    """The run's keys the view follows through one ordered stream (each message is small)."""
    builders = (keys.world_status, keys.world_boundary, keys.world_round_end, keys.robot_policy_all,
                keys.board_round, keys.telemetry_progress, keys.telemetry_record_all, keys.metrics_committed,
                keys.metrics_done, keys.telemetry_rejections_any)  # fmt: skip
    return tuple(build(run_id) for build in builders)


def large_patterns(run_id: str) -> tuple[str, ...]:
    """The run's keys whose messages can be large: a round's ticks, an LLM call with its transcript."""
    return keys.telemetry_ticks_all(run_id), keys.telemetry_llm_all(run_id)


def dispatch_for(
    state: ViewState, clock: Callable[[], float] = time.time, rejections: Rejections | None = None
) -> Dispatch[None]:
    """Every message type the view shows, routed to the state's handler (any other type is
    counted in `rejections` as unexpected)."""

    def route(handler: Callable[[str, M, float], None]) -> Callable[[str, M], Awaitable[None]]:
        async def handle(key: str, msg: M) -> None:
            try:
                handler(key, msg, clock())
            except Exception as exc:  # a valid message the state cannot place: counted (and logged
                # at the rejections' bounded rate), never fatal to the view
                state.reject(key, "unplaceable", f"{type(msg).__name__}: {type(exc).__name__}: {exc}")

        return handle

    return (
        Dispatch[None]("view", rejections)
        .on(m.RunStatus, route(state.on_status))
        .on(m.BoundaryStart, route(state.on_boundary))
        .on(m.RoundEnd, route(state.on_round_end))
        .on(m.PolicyReady, route(state.on_policy))
        .on(m.BoardMsg, route(state.on_board))
        .on(m.TickProgress, route(state.on_progress))
        .on(m.RecordRow, route(state.on_record))
        .on(m.RoundCommitted, route(state.on_committed))
        .on(m.ExportsWritten, route(state.on_exports))
        .on(m.RejectionReport, route(state.on_rejections))
        .on(m.TickBatch, route(state.on_ticks))
        .on(m.LlmCallRow, route(state.on_llm_call))
    )


class Bridge:
    """Follows one run on the bus for as long as it runs (cancel it to stop)."""

    def __init__(
        self, run_id: str, endpoints: Sequence[str], state: ViewState, signal: Signal,
        clock: Callable[[], float] = time.time,
    ) -> None:  # fmt: skip
        self.run_id = run_id
        self.endpoints = list(endpoints)
        self.state = state
        self.signal = signal
        self.clock = clock
        self.bus: ZenohBus | None = None

    async def run(self) -> None:
        while True:
            try:
                bus = await ZenohBus.connect(self.endpoints, wait_s=30.0, reader=True)
            except SecureConfigError:
                raise
            except BusError as exc:
                self.state.set_link("unreachable", str(exc))
                self.signal.notify()
                log.warning("view: %s (retrying)", exc)
                continue
            self.bus = bus
            try:
                await self._follow(bus)
            finally:
                self.bus = None
                await bus.close()

    async def _follow(self, bus: ZenohBus) -> None:
        state = self.state
        rejections = bus.stats.rejections
        rejections.where = "view"
        state.reject = rejections.note
        state.set_link("connected", ", ".join(self.endpoints))
        dispatch = dispatch_for(state, self.clock, rejections)
        small = bus.subscribe(*small_patterns(self.run_id))
        small.max_bytes = SMALL_QUEUE_BYTES
        large = bus.subscribe(*large_patterns(self.run_id))
        large.max_bytes = LARGE_QUEUE_BYTES
        presence = bus.watch_presence(keys.alive_all(self.run_id))
        self.signal.notify()
        try:
            async with asyncio.TaskGroup() as group:
                group.create_task(self._consume(small, dispatch))
                group.create_task(self._consume(large, dispatch))
                group.create_task(self._presence(presence))
                group.create_task(self._poll(bus))
                group.create_task(self._counts(bus))
        finally:
            small.close()
            large.close()
            presence.close()

    async def _consume(self, sub: Subscription, dispatch: Dispatch[None]) -> None:
        while True:
            sample = await sub.get()
            await dispatch(sample)
            self.signal.notify()

    async def _presence(self, watch: PresenceWatch) -> None:
        while True:
            change = await watch.get()
            self.state.on_presence(change.key, change.alive)
            self.signal.notify()

    async def _counts(self, bus: ZenohBus) -> None:
        """The bus's rejection and overflow counts, into the state once a second when they changed."""
        while True:
            rej = bus.stats.rejections
            by_reason: dict[str, int] = {}
            for (_, reason), n in rej.counts.items():
                by_reason[reason] = by_reason.get(reason, 0) + n
            before = self.state.version
            self.state.set_rejected(rej.total, by_reason, bus.stats.overflow)
            if self.state.version != before:
                self.signal.notify()
            await asyncio.sleep(1.0)

    async def _poll(self, bus: Bus) -> None:
        """Ask the world, the board and metrics what the subscriptions cannot know."""
        state, rid = self.state, self.run_id
        asked_config = asked_metrics = asked_history = -1e9
        requester = f"view-{rid}"
        while True:
            now = time.monotonic()
            running = not state.terminal and state.phase != "idle"
            if (state.want_config and now - asked_config >= CONFIG_RETRY_S) or (
                running and now - asked_config >= CONFIG_EVERY_S
            ):
                asked_config = now
                key = keys.world_config(rid)
                for reply in await self._ask(bus, key, m.ConfigQuery(requester=requester), m.ConfigReply):
                    state.on_config(key, reply, self.clock())
                self.signal.notify()
            wants_history = state.cfg is not None and not state.history_loaded and not state.terminal
            if wants_history and now - asked_history >= CONFIG_RETRY_S:
                asked_history = now
                await self._history(bus)
            if state.cfg is not None and running and now - asked_metrics >= METRICS_EVERY_S:
                asked_metrics = now
                key = keys.metrics_state(rid)
                for reply_state in await self._ask(bus, key, m.MetricsStateQuery(requester=requester),
                                                   m.MetricsState):  # fmt: skip
                    state.on_metrics_state(key, reply_state, self.clock())
                self.signal.notify()
            await asyncio.sleep(0.5)

    async def _history(self, bus: Bus) -> None:
        """The rounds that ended before the view started: the board's history, else metrics'."""
        state, rid = self.state, self.run_id
        key = keys.board_history(rid)
        replies = await self._ask(bus, key, m.BoardQuery(round=None), m.BoardHistory)
        if replies:
            state.on_history(key, replies[0].boards, self.clock())
        else:
            key = keys.metrics_summaries(rid)
            summaries = await self._ask(bus, key, m.SummariesQuery(requester=f"view-{rid}"), m.SummariesReply)
            if summaries:
                state.on_summaries(key, summaries[0], self.clock())
        self.signal.notify()

    async def _ask(self, bus: Bus, key: str, request: m.Message, reply: type[M]) -> list[M]:
        with contextlib.suppress(BusError):
            return await query_typed(bus, key, request, reply, timeout=QUERY_TIMEOUT_S)
        return []
