"""Fuzzing the services' handlers (issue #9, item 2): hostile messages change nothing.

A whole distributed run over the in-memory bus (the same service classes and wire format as over
Zenoh) is flooded by the flood nemesis on the same hub; every service must survive and the exports
must equal an undisturbed in-process run of the same seed, byte for byte. Then handler-level
properties on real messages captured from an undisturbed run: a robot fed Steps of stale or future
rounds and ticks keeps its state, a repeated Step is answered from cache with the identical action,
and metrics' store and the board's boards do not change under replays and detectable forgeries.
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import inspect
import random
import shutil
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contracts import keys
from contracts import messages as m
from contracts.registry import TOPICS, InvalidMessage, decode, encode
from crossllm.testing.nemesis.flood import INVALID_KINDS, Flooder, FloodReport, pattern_name
from services.board import BoardService
from services.bus import query_handler
from services.bus.memory import MemoryBus, MemoryHub
from services.in_memory import threaded_stub
from services.llm_writers import tick_writer
from services.metrics import MetricsService
from services.robot import RobotService, claim_slot
from services.run_dir import write_run
from services.world import WorldService
from shared.config import ExperimentConfig, resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from shared.policy.schema import Action
from shared.robot.agent import start_pose
from shared.wire import motion_of, observation_msg, transition_msg
from shared.world.rollout import Rollout
from tests.helpers import queued

RUN = "fuzz"
EXPORTS = ("records.csv", "ticks.csv")
PROPS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _cfg() -> ExperimentConfig:
    return resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 100), ("seed", 1)])


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The undisturbed in-process run of the same configuration and seed."""
    out = tmp_path_factory.mktemp("reference")
    cfg = _cfg()
    write_run(out, run_experiment(cfg, StubPolicyWriter(cfg.seed), RUN))
    return out


# -- a whole run over the in-memory bus, flooded ---------------------------------------------------------
@dataclass
class _Claiming:
    """A robot as its process runs it: claim its roster slot from the world (so the world knows its
    instance id), restore what the assignment says, then serve."""

    robot: RobotService

    async def run(self) -> str:
        assignment = await claim_slot(self.robot.bus, RUN, self.robot.instance_id, self.robot.slot)
        self.robot.restore(assignment.restore)
        return await self.robot.run()


@dataclass
class FloodedRun:
    phases: dict[str, str]  # service -> what its run() returned (or the exception's name)
    report: FloodReport
    rejected: int  # total over every service's bus
    by_reason: dict[str, int]


async def _flooded_run(cfg: ExperimentConfig, out: Path, seed: int, messages: int, rate: float) -> FloodedRun:
    hub = MemoryHub()
    buses: list[MemoryBus] = []

    def bus() -> MemoryBus:
        buses.append(MemoryBus(hub))
        return buses[-1]

    world = WorldService(bus(), cfg, RUN)
    services: dict[str, Any] = {
        "board": BoardService(bus(), RUN, cfg),
        "metrics": MetricsService(bus(), RUN, cfg, out),
    }
    for i, slot in enumerate(cfg.robots):
        robot = RobotService(
            bus(),
            RUN,
            cfg,
            i,
            threaded_stub(cfg, i),
            tick_writer=tick_writer(cfg, i),
            instance_id=f"mem-{i}-{seed}",
        )
        services[f"robot.{slot.robot_id}"] = _Claiming(robot)
    flooder = Flooder(MemoryBus(hub), RUN, seed=seed, messages=messages, rate=rate, huge_count=2,
                      huge_total_bytes=6 * 1024 * 1024)  # fmt: skip
    await flooder.start(config_timeout_s=0.0)  # capture from the start; the world is not up yet
    tasks = {name: asyncio.create_task(s.run()) for name, s in services.items()}
    tasks["world"] = asyncio.create_task(world.run())
    flooding: asyncio.Task[FloodReport] | None = None
    try:
        assert await flooder.learn_config(10.0), "the world did not answer the configuration query"
        assert await flooder.wait_running(30.0), "the run did not start"
        flooding = asyncio.create_task(flooder.flood())
        await asyncio.wait(tasks.values(), timeout=120.0, return_when=asyncio.ALL_COMPLETED)
    finally:
        for task in (*tasks.values(), *([flooding] if flooding else [])):
            task.cancel()
        results = await asyncio.gather(*tasks.values(), return_exceptions=True)
        if flooding is not None:
            await asyncio.gather(flooding, return_exceptions=True)
        await flooder.close()
        for b in buses:
            await b.close()
    phases = {
        name: (f"{type(r).__name__}: {r}" if isinstance(r, BaseException) else str(r))
        for name, r in zip(tasks, results, strict=True)
    }
    by_reason: dict[str, int] = {}
    for b in buses:
        for (_, reason), n in b.stats.rejections.counts.items():
            by_reason[reason] = by_reason.get(reason, 0) + n
    return FloodedRun(phases, flooder.report, sum(by_reason.values()), by_reason)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_flooded_in_memory_run_survives_and_equals_the_undisturbed_run(
    tmp_path: Path, reference: Path, seed: int
) -> None:
    cfg = _cfg()
    run = asyncio.run(_flooded_run(cfg, tmp_path / "flooded", seed, messages=3000, rate=2500.0))
    print(f"\nseed {seed}: {run.report.table()}\nrejected {run.rejected} by reason {run.by_reason}")
    assert run.phases == {name: "done" for name in run.phases}, run.phases
    for name in EXPORTS:
        assert (tmp_path / "flooded" / name).read_bytes() == (reference / name).read_bytes(), name
    report = run.report
    assert report.sent == 3000
    assert set(report.by_pattern) == {pattern_name(t) for t in TOPICS}  # every key pattern
    assert {"replay", "mutated", "other_run", "valid_query", *INVALID_KINDS} <= set(report.by_kind)
    invalid = sum(report.by_kind[k] for k in INVALID_KINDS)
    assert run.rejected >= 0.5 * invalid, (run.rejected, invalid)


# -- real messages of an undisturbed run ------------------------------------------------------------------
class Messages(list[tuple[str, bytes]]):
    """Captured (key, payload) pairs; a short repr (hypothesis prints the test's arguments)."""

    def __repr__(self) -> str:
        return f"<{len(self)} captured messages>"


@pytest.fixture(scope="module")
def captured(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[str, bytes]]:
    """Every message of one undisturbed in-memory run, in publication order (key, payload)."""
    out = tmp_path_factory.mktemp("captured")

    async def scenario() -> list[tuple[str, bytes]]:
        cfg = _cfg()
        hub = MemoryHub()
        seen: list[tuple[str, bytes]] = []
        original = hub.deliver

        def deliver(key: str, payload: bytes) -> None:
            seen.append((key, payload))
            original(key, payload)

        hub.deliver = deliver  # type: ignore[method-assign]
        world = WorldService(MemoryBus(hub), cfg, RUN)
        services: list[Any] = [
            BoardService(MemoryBus(hub), RUN, cfg),
            MetricsService(MemoryBus(hub), RUN, cfg, out),
        ]
        services += [
            RobotService(MemoryBus(hub), RUN, cfg, i, threaded_stub(cfg, i)) for i in range(len(cfg.robots))
        ]
        tasks = [asyncio.create_task(s.run()) for s in services]
        try:
            assert await asyncio.wait_for(world.run(), 120) == "done"
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        return seen

    return Messages(asyncio.run(scenario()))


def _of(captured: list[tuple[str, bytes]], model: type[m.Message]) -> list[tuple[str, m.Message]]:
    out = []
    for key, payload in captured:
        msg = _decoded(key, payload)
        if isinstance(msg, model):
            out.append((key, msg))
    return out


def _fingerprint(value: Any) -> Any:
    """A comparable digest of nested state (numpy arrays by dtype, shape and bytes)."""
    if isinstance(value, np.ndarray):
        return (
            "ndarray",
            str(value.dtype),
            value.shape,
            hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest(),
        )
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return tuple(sorted((str(k), _fingerprint(v)) for k, v in value.items()))
    if isinstance(value, list | tuple):
        return tuple(_fingerprint(v) for v in value)
    if isinstance(value, m.Message):
        return encode(value)
    return value


def _robot_state(robot: RobotService) -> Any:
    fields = ("installed", "ended", "tokens_spent", "_begun", "_expected_tick", "_rolled", "_replay",
              "_answered", "_tick_calls", "_epoch", "stage")  # fmt: skip
    service = {name: getattr(robot, name) for name in fields}
    service["_rows"] = list(robot._rows)
    service["_last"] = repr(robot._last)
    service["outbox"] = sorted(robot.outbox.entries)
    return _fingerprint({"agent": robot.agent.state_dict(), "service": service, "ready": robot.ready})


async def _call(handler: Callable[..., Awaitable[Any]], key: str, msg: m.Message) -> Any:
    """A handler as `handler(message)` or `handler(key, message)` (the signature is the service's)."""
    if len(inspect.signature(handler).parameters) >= 2:
        return await handler(key, msg)
    return await handler(msg)


# -- the robot's Step handler ------------------------------------------------------------------------------
class RobotRig:
    """One RobotService mid-round: policy 1 installed, `ticks` ticks of round 1 acted and learned."""

    def __init__(self, ticks: int = 6) -> None:
        self.loop = asyncio.new_event_loop()
        self.cfg = _cfg()
        hub = MemoryHub()
        self.bus = MemoryBus(hub)
        self.robot = RobotService(self.bus, RUN, self.cfg, 0, threaded_stub(self.cfg, 0))
        self.robot.resend_s = 0.0  # a repeat is answered at once (no rate limit in the way)
        self.rid = self.robot.robot_id
        self.actions = MemoryBus(hub).subscribe(keys.robot_action(RUN, self.rid))
        self.others = MemoryBus(hub).subscribe(
            keys.robot_joined(RUN, self.rid), keys.robot_policy(RUN, self.rid)
        )
        self.step_key = keys.robot_step(RUN, self.rid)
        self.run(
            _call(self.robot._on_boundary_start, keys.world_boundary(RUN), m.BoundaryStart(policy_round=1))
        )
        assert self.robot.ready is not None and self.robot.installed == 1
        self.drain()
        slot = self.cfg.robots[0]
        rollout = Rollout(
            self.cfg.world_spec,
            self.cfg.goal,
            self.cfg.max_ticks,
            1,
            [(self.rid, start_pose(self.cfg, slot))],
        )
        pending: m.TransitionMsg | None = None
        self.last_step: m.Step | None = None
        self.last_action: bytes = b""
        for _ in range(ticks):
            tick = rollout.robot_ticks(self.rid)
            step = m.Step(
                round=1, tick=tick, observation=observation_msg(rollout.observe(self.rid)), previous=pending
            )
            self.run(_call(self.robot._step, self.step_key, step))
            (action,) = self.drain()
            assert isinstance(action, m.ActionMsg) and action.action is not None
            self.last_step, self.last_action = step, encode(action)
            pending = transition_msg(rollout.step(self.rid, Action(action.action), motion_of(action)))
            rollout.advance_robot(self.rid)
        self.next_tick = rollout.robot_ticks(self.rid)

    def run(self, coro: Awaitable[Any]) -> Any:
        return self.loop.run_until_complete(coro)

    def drain(self) -> list[m.Message]:
        return queued(self.actions)

    def drain_others(self) -> list[m.Message]:
        return queued(self.others)


@pytest.fixture(scope="module")
def rig() -> Iterator[RobotRig]:
    made = RobotRig()
    yield made
    made.loop.close()


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
observations = st.builds(
    m.ObservationMsg, x=finite, y=finite, heading=finite, distance=finite, angle_error=finite
)
transitions = st.builds(
    m.TransitionMsg, action=st.sampled_from(["FORWARD", "TURN_ONLY"]), turn_deg=finite, forward=finite,
    x_next=finite, y_next=finite, heading_next=finite, distance_next=finite, angle_error_next=finite,
    on_goal_next=st.booleans(), timeout_next=st.booleans(),
)  # fmt: skip


@st.composite
def hostile_steps(draw: st.DrawFn, current_tick: int) -> m.Step:
    """A Step of another round, or of this round at a tick that is neither the next nor the last."""
    if draw(st.booleans()):
        k = draw(st.integers(2, 10**6))  # round 1 runs: every other round is stale or future
        t = draw(st.integers(0, 10**6))
    else:
        k = 1
        t = draw(
            st.integers(0, max(0, current_tick - 3)) | st.integers(current_tick + 2, current_tick + 10**6)
        )  # the last answered tick is current_tick - 1, the next one current_tick
    return m.Step(
        round=k, tick=t, observation=draw(st.none() | observations), previous=draw(st.none() | transitions)
    )


@PROPS
@given(data=st.data())
def test_a_step_of_a_stale_or_future_round_or_tick_changes_nothing_in_the_robot(
    rig: RobotRig, data: st.DataObject
) -> None:
    step = data.draw(hostile_steps(rig.next_tick))
    before = _robot_state(rig.robot)
    rig.run(_call(rig.robot._step, rig.step_key, step))
    assert _robot_state(rig.robot) == before, step
    assert rig.drain() == [], f"an action for {step.round}/{step.tick}"
    announced = [msg for msg in rig.drain_others() if isinstance(msg, m.RobotJoined)]
    assert not announced, f"a live robot re-announced itself after Step {step.round}/{step.tick}: {announced}"


@PROPS
@given(repeats=st.integers(1, 4))
def test_a_repeated_step_is_answered_from_cache_with_the_identical_action(
    rig: RobotRig, repeats: int
) -> None:
    assert rig.last_step is not None
    before = _robot_state(rig.robot)
    for _ in range(repeats):
        rig.run(_call(rig.robot._step, rig.step_key, rig.last_step))
        answers = rig.drain()
        assert [encode(a) for a in answers] == [rig.last_action]
    assert _robot_state(rig.robot) == before


# -- metrics and board: replays and detectable forgeries change nothing -----------------------------
ROWS = (m.TickBatch, m.RecordRow, m.LlmCallRow, m.RoundSummaryMsg)


async def _settle(bus: MemoryBus) -> None:
    """Until every subscription of `bus` is drained by its service (bounded)."""
    for _ in range(1000):
        pending = [
            sub for _, sub, stats in bus.hub.subscribers if stats is bus.stats and not sub.queue.empty()
        ]
        if not pending:
            break
        await asyncio.sleep(0)
    for _ in range(5):
        await asyncio.sleep(0)


def _hostile_rows(
    captured: list[tuple[str, bytes]], seed: int, count: int, delivered: int = 2
) -> list[tuple[str, bytes, str]]:
    """Exact replays and valid-shaped detectable mutations of the real rows of rounds 1..`delivered`
    (those the service already has; invalid payloads never reach a handler): what a service must
    not let change its state."""
    cfg = _cfg()
    flooder = Flooder(MemoryBus(MemoryHub()), RUN, seed=seed, robot_ids=[s.robot_id for s in cfg.robots],
                      rounds=cfg.rounds, max_ticks=cfg.max_ticks)  # fmt: skip
    flooder.latest_round = flooder.running_round = cfg.rounds
    rows = [(k, msg) for model in ROWS for k, msg in _of(captured, model) if msg.round <= delivered]  # type: ignore[attr-defined]
    rng = random.Random(seed)
    out: list[tuple[str, bytes, str]] = []
    for _ in range(count * 20):
        if len(out) >= count:
            break
        key, msg = rng.choice(rows)
        if rng.random() < 0.3:
            out.append((key, encode(msg), "replay"))
            continue
        made = flooder.mutate(key, msg)
        if made is None:
            continue
        new_key, payload, how = made
        try:
            decode(new_key, payload)
        except InvalidMessage:
            continue
        out.append((new_key, payload, how))
    return out


def _store_rows(service: MetricsService) -> list[Any]:
    assert service.store is not None
    db = service.store.db
    tables = [
        name for (name,) in db.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
    ]
    return [(t, sorted(db.execute(f"SELECT * FROM {t}").fetchall(), key=repr)) for t in tables]


@PROPS
@given(seed=st.integers(0, 2**32))
def test_metrics_store_does_not_change_under_replays_and_forged_rows(
    tmp_path_factory: pytest.TempPathFactory, captured: list[tuple[str, bytes]], seed: int
) -> None:
    cfg = _cfg()
    hostile = _hostile_rows(captured, seed, 12)
    real = [(k, p) for k, p in captured if isinstance(_decoded(k, p), ROWS) and _decoded(k, p).round <= 2]  # type: ignore[union-attr]
    out = tmp_path_factory.mktemp("metrics")

    async def scenario() -> tuple[Any, Any, int]:
        hub = MemoryHub()
        service = MetricsService(MemoryBus(hub), RUN, cfg, out)
        task = asyncio.create_task(service.run())
        sender = MemoryBus(hub)
        try:
            for _ in range(100):
                if service.store is not None:
                    break
                await asyncio.sleep(0.01)
            for key, payload in real:
                sender.publish_raw(key, payload)
                await _settle(service.bus)  # type: ignore[arg-type]
            before, committed = _store_rows(service), service.committed
            for key, payload, _ in hostile:
                sender.publish_raw(key, payload)
                await _settle(service.bus)  # type: ignore[arg-type]
            assert not task.done(), f"metrics stopped: {task}"
            return before, _store_rows(service), committed
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    before, after, committed = asyncio.run(scenario())
    shutil.rmtree(out, ignore_errors=True)
    assert committed == 2
    assert after == before, f"the store changed under {[(k, how) for k, _, how in hostile]}"


@functools.lru_cache(maxsize=8192)
def _decoded(key: str, payload: bytes) -> m.Message | None:
    try:
        return decode(key, payload)
    except InvalidMessage:
        return None


@PROPS
@given(seed=st.integers(0, 2**32))
def test_the_boards_do_not_change_under_replays_and_forged_summaries(
    captured: list[tuple[str, bytes]], seed: int
) -> None:
    cfg = _cfg()
    summaries = [(k, p) for k, p in captured if isinstance(_decoded(k, p), m.RoundSummaryMsg)]
    real = [(k, p) for k, p in summaries if _decoded(k, p).round <= 2]  # type: ignore[union-attr]
    hostile = [
        h for h in _hostile_rows(captured, seed, 40) if isinstance(_decoded(h[0], h[1]), m.RoundSummaryMsg)
    ]

    async def scenario() -> tuple[dict[int, bytes], dict[int, bytes], list[m.Message]]:
        hub = MemoryHub()
        board = BoardService(MemoryBus(hub), RUN, cfg)
        boards = MemoryBus(hub).subscribe(keys.board_round(RUN))

        async def no_summaries(key: str, request: m.SummariesQuery) -> m.Message:
            return m.SummariesReply(summaries=[])  # a fresh metrics: the board has nothing to rebuild

        MemoryBus(hub).serve(keys.metrics_summaries(RUN), query_handler(m.SummariesQuery, no_summaries))
        task = asyncio.create_task(board.run())
        sender = MemoryBus(hub)
        try:
            for _ in range(100):  # until it subscribed (after its rebuild query)
                if any(stats is board.bus.stats for _, _, stats in hub.subscribers):
                    break
                await asyncio.sleep(0.005)
            for key, payload in real:
                sender.publish_raw(key, payload)
                await _settle(board.bus)  # type: ignore[arg-type]
            before = {k: encode(b) for k, b in board.boards.items()}
            while not boards.queue.empty():
                boards.queue.get_nowait()
            for key, payload, _ in hostile:
                sender.publish_raw(key, payload)
                await _settle(board.bus)  # type: ignore[arg-type]
            assert not task.done(), f"the board stopped: {task}"
            published = []
            while not boards.queue.empty():
                sample = boards.queue.get_nowait()
                assert sample is not None
                published.append(sample.message)
            return before, {k: encode(b) for k, b in board.boards.items()}, published
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    before, after, published = asyncio.run(scenario())
    assert sorted(before) == [1, 2]
    assert after == before, f"the boards changed under {[(k, how) for k, _, how in hostile]}"
    assert published == [], f"a board was published under {[(k, how) for k, _, how in hostile]}"
