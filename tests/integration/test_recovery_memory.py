"""Crash recovery over the in-memory bus: the real service classes, one loop, no network.

A service "crashes" when its task is cancelled (its liveliness token goes away with it) and is
restarted as its process would be: a robot claims its slot again, restores the newest checkpoint
the world's restore point allows and runs; metrics and the board reopen what they had. Whatever
fails, the run must finish with exports equal to an uninterrupted in-process run of the same seed
(SPEC section 8, issue #8), and no LLM reply once received is requested again.
"""

from __future__ import annotations

import asyncio
import itertools
import json
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from contracts import keys
from contracts import messages as m
from services.board import BoardService
from services.bus import Subscription
from services.bus.memory import MemoryBus, MemoryHub
from services.llm_journal import JOURNAL_FILE, JournaledAsync, JournaledSync, LlmJournal
from services.llm_writers import AsyncWriter, ThreadedStub
from services.metrics import MetricsService
from services.robot import RobotService, claim_slot
from services.run_dir import write_run
from services.world import RunFailed, WorldService, WorldTimeouts
from shared.config import ExperimentConfig, resolve_config
from shared.control.factory import calls_llm_per_tick
from shared.experiment import run_experiment
from shared.llm.writers import LlmRequest, LlmResponse, PolicyWriter, StubPolicyWriter
from tests.helpers import queued

RUN = "recov"
CFG = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 60), ("seed", 11)])
"""Every robot runs all 60 ticks of round 2; in round 3 r2 reaches the goal at tick 36, r3 runs 60."""


def _with_budget(cfg: ExperimentConfig, tokens: int) -> ExperimentConfig:
    return cfg.model_copy(update={"llm": cfg.llm.model_copy(update={"token_budget": tokens})})


def _tokens_of_policies_1_and_2(reference: Path) -> int:
    """What the uninterrupted run spends on policies 1 and 2, e.g. (686+240 + 682+193 + 687+211) +
    (2282+202 + 2182+165 + 2191+182) = 2699 + 7204 = 9903 tokens on this machine (9,905 on the one
    before). It is read from the reference, not written in: the DQN's float arithmetic follows the
    software stack (numpy, BLAS, Python builds), so a finish tick (and the stub's reply about it, and its
    length) can move from one stack to another."""
    return sum(c["prompt_tokens"] + c["completion_tokens"] for c in _calls(reference) if c["round"] <= 2)


PER_TICK = resolve_config("LLM-per-tick", overrides=[("rounds", 3), ("max_ticks", 40), ("seed", 11)])
"""One LLM call per tick; in round 2 r2 and r3 run all 40 ticks."""
ROBOTS = ("r1", "r2", "r3")
SAME_BYTES = ("records.csv", "ticks.csv", "llm_transcripts.jsonl", "summary.json")
SCENARIO_S = 120.0  # a bound for one scenario (a run takes a few seconds here)


def _reference(tmp_path_factory: pytest.TempPathFactory, cfg: ExperimentConfig) -> Path:
    """The uninterrupted in-process run of `cfg` (what test_services_memory.py takes as the reference)."""
    assert tuple(slot.robot_id for slot in cfg.robots) == ROBOTS
    out = tmp_path_factory.mktemp(f"reference-{cfg.config}")
    write_run(out, run_experiment(cfg, StubPolicyWriter(cfg.seed), RUN))
    return out


@pytest.fixture(scope="module")
def references(tmp_path_factory: pytest.TempPathFactory) -> Callable[[ExperimentConfig], Path]:
    """The reference run of a configuration, made once per module."""
    made: dict[str, Path] = {}

    def reference_of(cfg: ExperimentConfig) -> Path:
        key = cfg.model_dump_json()
        if key not in made:
            made[key] = _reference(tmp_path_factory, cfg)
        return made[key]

    return reference_of


@pytest.fixture(scope="module")
def reference(references: Callable[[ExperimentConfig], Path]) -> Path:
    return references(CFG)


@pytest.fixture(scope="module")
def per_tick_reference(references: Callable[[ExperimentConfig], Path]) -> Path:
    return references(PER_TICK)


def _calls(out: Path) -> list[dict[str, Any]]:
    """llm_calls.jsonl without the latency field (a wall-clock measurement)."""
    rows = [json.loads(line) for line in (out / "llm_calls.jsonl").read_text().splitlines()]
    for row in rows:
        del row["latency_ms"]
    return rows


def assert_same_exports(out: Path, reference: Path) -> None:
    for name in SAME_BYTES:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert _calls(out) == _calls(reference)


# -- writers -------------------------------------------------------------------------------
@dataclass
class Counting:
    """An AsyncWriter around the stub that records the policy round of every call it makes."""

    inner: AsyncWriter
    calls: list[int] = field(default_factory=list)

    async def complete(self, request: LlmRequest) -> LlmResponse:
        self.calls.append(request.policy_round)
        return await self.inner.complete(request)


@dataclass
class CountingSync:
    """The tick-level (blocking) stub writer, recording the (round, tick) of every call it makes."""

    inner: PolicyWriter
    calls: list[tuple[int, int | None]] = field(default_factory=list)

    def complete(self, request: LlmRequest) -> LlmResponse:
        self.calls.append((request.policy_round, request.tick))
        return self.inner.complete(request)


@dataclass
class HangAt:
    """Hangs (a process about to be killed) at the call of `policy_round`, before (`after`
    False) or after (`after` True) the inner writer answered; `reached` is set then."""

    inner: AsyncWriter
    policy_round: int
    after: bool = False
    reached: asyncio.Event = field(default_factory=asyncio.Event)

    async def complete(self, request: LlmRequest) -> LlmResponse:
        if request.policy_round == self.policy_round and not self.after:
            self.reached.set()
            await asyncio.Event().wait()
        response = await self.inner.complete(request)
        if request.policy_round == self.policy_round:
            self.reached.set()
            await asyncio.Event().wait()
        return response


# -- buses ---------------------------------------------------------------------------------
class HangOnPublish(MemoryBus):
    """A robot's bus that hangs when `when(key, message)` is published (the message is lost)."""

    def __init__(self, hub: MemoryHub, when: Callable[[str, m.Message], bool]) -> None:
        super().__init__(hub)
        self.when = when
        self.reached = asyncio.Event()

    async def publish(self, key: str, message: m.Message) -> None:
        if self.when(key, message):
            self.reached.set()
            await asyncio.Event().wait()
        await super().publish(key, message)


class DropOnPublish(MemoryBus):
    """A robot's bus that loses every message `when(key, message)` picks (a broken link)."""

    def __init__(self, hub: MemoryHub, when: Callable[[str, m.Message], bool]) -> None:
        super().__init__(hub)
        self.when = when
        self.dropped = 0

    async def publish(self, key: str, message: m.Message) -> None:
        if self.when(key, message):
            self.dropped += 1
            return
        await super().publish(key, message)


class StepTwice(MemoryBus):
    """The world's bus delivering every Step twice (a duplicating network, or a re-send)."""

    async def publish(self, key: str, message: m.Message) -> None:
        await super().publish(key, message)
        if isinstance(message, m.Step):
            await super().publish(key, message)

    def publish_now(self, key: str, message: m.Message) -> None:  # the world's lock-step sends here
        super().publish_now(key, message)
        if isinstance(message, m.Step):
            super().publish_now(key, message)


# -- the harness ---------------------------------------------------------------------------
_instances = itertools.count(1)


@dataclass
class Harness:
    """Every service of one run on one hub; each service is a task that a test may cancel."""

    out_dir: Path
    checkpoints: Path
    cfg: ExperimentConfig = CFG
    robot_resend_s: float = 2.0
    hub: MemoryHub = field(default_factory=MemoryHub)
    tasks: dict[str, asyncio.Task[str]] = field(default_factory=dict)
    robots: dict[str, RobotService] = field(default_factory=dict)
    writers: dict[str, list[Counting]] = field(default_factory=dict)
    tick_writers: dict[str, list[CountingSync]] = field(default_factory=dict)
    journals: list[LlmJournal] = field(default_factory=list)
    buses: list[MemoryBus] = field(default_factory=list)
    world: WorldService | None = None

    def bus(self) -> MemoryBus:
        self.buses.append(MemoryBus(self.hub))
        return self.buses[-1]

    def spy(self, *patterns: str) -> Subscription:
        return self.bus().subscribe(*patterns)

    def start(self, name: str, run: Awaitable[str]) -> asyncio.Task[str]:
        self.tasks[name] = asyncio.ensure_future(run)
        return self.tasks[name]

    def start_world(self, bus: MemoryBus | None = None, **timeouts_s: float) -> WorldService:
        if bus is not None:
            self.buses.append(bus)
        limits: dict[str, float] = dict(join_s=30, step_s=30, boundary_s=30, board_s=30, recover_s=30,
                                        exports_s=30, resend_s=2.0, retrigger_s=1.0)  # fmt: skip
        timeouts = WorldTimeouts(**{**limits, **timeouts_s})
        self.world = WorldService(bus or self.bus(), self.cfg, RUN, timeouts)
        self.start("world", self.world.run())
        return self.world

    def start_metrics(self) -> None:
        self.start("metrics", MetricsService(self.bus(), RUN, self.cfg, self.out_dir).run())

    def start_board(self) -> None:
        self.start("board", BoardService(self.bus(), RUN, self.cfg).run())

    async def start_robot(
        self,
        slot: int,
        wrap: Callable[[AsyncWriter], AsyncWriter] = lambda w: w,
        bus: MemoryBus | None = None,
        checkpoints: Path | None = None,
    ) -> RobotService:
        """A robot process as `services.robot.serve` runs one: claim the slot, open the journal,
        restore what the world's restore point allows, run."""
        if bus is not None:
            self.buses.append(bus)
        bus = bus or self.bus()
        me = f"robot-{slot}-{next(_instances)}"
        assignment = await claim_slot(bus, RUN, me, slot, timeout_s=30)
        assert assignment.slot == slot and assignment.robot_id is not None
        checkpoints = checkpoints or self.checkpoints
        journal = LlmJournal(checkpoints / RUN / assignment.robot_id / JOURNAL_FILE)
        self.journals.append(journal)
        counting = Counting(ThreadedStub(StubPolicyWriter(self.cfg.seed)))
        self.writers.setdefault(assignment.robot_id, []).append(counting)
        writer = wrap(JournaledAsync(counting, journal))
        tick: PolicyWriter | None = None
        if calls_llm_per_tick(self.cfg):
            ticks = CountingSync(StubPolicyWriter(self.cfg.seed))
            self.tick_writers.setdefault(assignment.robot_id, []).append(ticks)
            tick = JournaledSync(ticks, journal)
        robot = RobotService(bus, RUN, self.cfg, slot, writer, checkpoints, tick_writer=tick,
                             instance_id=me, resend_s=self.robot_resend_s)  # fmt: skip
        robot.restore(assignment.restore)
        self.robots[robot.robot_id] = robot
        self.start(robot.robot_id, robot.run())
        return robot

    async def start_all(self) -> None:
        self.start_metrics()
        self.start_board()
        self.start_world()
        for slot in range(len(self.cfg.robots)):
            await self.start_robot(slot)

    async def start_all_until_action(self, robot_id: str, round_index: int, tick: int) -> None:
        """Start every service and wait until `robot_id` answered the Step of (round, tick)."""
        status = self.spy(keys.world_status(RUN))
        await self.start_all()
        await until(status, running(round_index))
        answers = self.spy(keys.robot_action(RUN, robot_id))
        await until(
            answers, lambda a: isinstance(a, m.ActionMsg) and (a.round, a.tick) == (round_index, tick)
        )

    async def kill(self, name: str) -> None:
        """Cancel a service's task (its token goes away when the task ends)."""
        task = self.tasks.pop(name)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    async def finish(self) -> str:
        """The world's result; then every other service ends on the world's last status."""
        phase = await self.tasks.pop("world")
        rest = list(self.tasks.items())
        results = await asyncio.wait_for(asyncio.gather(*(t for _, t in rest)), 30)
        assert all(r == phase for r in results), dict(zip((n for n, _ in rest), results, strict=True))
        self.tasks.clear()
        return phase

    async def close(self) -> None:
        for task in self.tasks.values():
            task.cancel()
        await asyncio.gather(*self.tasks.values(), return_exceptions=True)
        for journal in self.journals:
            journal.close()
        for bus in self.buses:
            await bus.close()

    def calls(self, robot_id: str) -> list[list[int]]:
        """The policy rounds each process of `robot_id` requested from its LLM, process by process."""
        return [w.calls for w in self.writers[robot_id]]


async def until(sub: Subscription, accept: Callable[[m.Message], bool]) -> m.Message:
    """The first message of `sub` that `accept`s; what is queued already is read without
    yielding to the run, so the test keeps up with it."""
    while True:
        ready = sub.queue.get_nowait() if not sub.queue.empty() else None
        sample = ready or await sub.get(SCENARIO_S)
        if accept(sample.message):
            return sample.message


async def ask(h: Harness, stop: m.StopRequest) -> m.Message:
    """The world's reply to a stop request (asked again until the world serves the key)."""
    bus = h.bus()
    while not (replies := await bus.query(keys.world_stop(RUN), stop)):
        await asyncio.sleep(0.01)
    return replies[0]


def running(k: int) -> Callable[[m.Message], bool]:
    return lambda msg: isinstance(msg, m.RunStatus) and msg.phase == "running" and msg.round == k


def run_scenario(tmp_path: Path, body: Callable[[Harness], Awaitable[None]], **options: Any) -> Harness:
    harness = Harness(tmp_path / "out", tmp_path / "checkpoints", **options)

    async def scenario() -> None:
        try:
            await asyncio.wait_for(body(harness), SCENARIO_S)
        finally:
            await harness.close()

    asyncio.run(scenario())
    return harness


# -- robots --------------------------------------------------------------------------------
def test_a_robot_killed_mid_round_has_its_round_replayed_and_the_run_is_exact(
    tmp_path: Path, reference: Path
) -> None:
    async def body(h: Harness) -> None:
        await h.start_all_until_action("r2", 2, 12)
        await h.kill("r2")
        robot = await h.start_robot(1)
        assert robot.stage == ("policy", 2)  # its checkpoint from before round 2: the round is replayed
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 1

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    assert h.calls("r2") == [[1, 2], [3]]  # policy 2 came from the checkpoint, not from the LLM
    assert h.calls("r1") == [[1, 2, 3]]


def test_a_robot_killed_after_its_round_end_resends_its_rows(tmp_path: Path, reference: Path) -> None:
    """Killed between its round-2 checkpoint and its first row: the rows are in the checkpoint's
    outbox, the restarted robot re-sends them, nothing is replayed."""

    def first_row_of_round_2(key: str, msg: m.Message) -> bool:
        return isinstance(msg, m.TickBatch) and msg.round == 2

    async def body(h: Harness) -> None:
        h.start_metrics()
        h.start_board()
        h.start_world()
        crashing = HangOnPublish(h.hub, first_row_of_round_2)
        for slot in range(3):
            await h.start_robot(slot, bus=crashing if slot == 2 else None)
        await asyncio.wait_for(crashing.reached.wait(), SCENARIO_S)
        await h.kill("r3")
        robot = await h.start_robot(2)
        assert robot.stage == ("round", 2)
        assert sorted(robot.outbox.entries) == ["record/2", "summary/2", "ticks/2"]
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 0

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    assert h.calls("r3") == [[1, 2], [3]]


@pytest.mark.parametrize(
    ("policy_round", "after_reply", "restored", "calls"),
    [
        (1, False, ("fresh", 0), [[], [1, 2, 3]]),
        (1, True, ("fresh", 0), [[1], [2, 3]]),
        (2, False, ("round", 1), [[1], [2, 3]]),
        (2, True, ("round", 1), [[1, 2], [3]]),
    ],
    ids=[
        "init-before-the-reply",
        "init-after-the-reply",
        "refine-before-the-reply",
        "refine-after-the-reply",
    ],
)
def test_a_robot_killed_during_a_boundary_writes_the_same_policy(
    tmp_path: Path,
    reference: Path,
    policy_round: int,
    after_reply: bool,
    restored: tuple[str, int],
    calls: list[list[int]],
) -> None:
    """Killed in its LLM call for policy `policy_round`: restored to the checkpoint before it, it
    writes that policy again; a reply that had arrived (journaled) is taken from the journal."""
    hang: list[HangAt] = []

    def hang_in_the_call(writer: AsyncWriter) -> AsyncWriter:
        hang.append(HangAt(writer, policy_round, after=after_reply))
        return hang[-1]

    async def body(h: Harness) -> None:
        h.start_metrics()
        h.start_board()
        h.start_world()
        await h.start_robot(0)
        await h.start_robot(1, wrap=hang_in_the_call)
        await h.start_robot(2)
        await asyncio.wait_for(hang[0].reached.wait(), SCENARIO_S)
        await h.kill("r2")
        robot = await h.start_robot(1)
        assert robot.stage == restored
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 0

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    assert h.calls("r2") == calls


def test_a_duplicated_step_is_answered_again_and_learned_once(tmp_path: Path, reference: Path) -> None:
    answers: dict[tuple[str, int, int], list[m.ActionMsg]] = {}

    async def body(h: Harness) -> None:
        spy = h.spy(keys.robot_action_all(RUN))
        h.start_metrics()
        h.start_board()
        h.start_world(StepTwice(h.hub))
        for slot in range(3):
            await h.start_robot(slot)
        assert await h.finish() == "done"
        while not spy.queue.empty():
            sample = spy.queue.get_nowait()
            assert sample is not None and isinstance(sample.message, m.ActionMsg)
            msg = sample.message
            answers.setdefault((keys.robot_of(sample.key), msg.round, msg.tick), []).append(msg)

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)  # ticks.csv: one row per tick, learned once
    ticks = (reference / "ticks.csv").read_text().count("\n") - 1
    terminal = 3 * 3  # every robot-round ends with an acknowledged terminal Step
    assert len(answers) == ticks + terminal
    for key, replies in answers.items():
        assert len(replies) >= 2 and all(r == replies[0] for r in replies), key


# -- metrics, board, world -----------------------------------------------------------------
def test_metrics_restarted_mid_run_gets_the_rows_again_and_the_run_is_exact(
    tmp_path: Path, reference: Path
) -> None:
    batches: list[m.TickBatch] = []

    async def body(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        rows = h.spy(keys.telemetry_ticks_all(RUN))
        await h.start_all()
        await until(status, running(2))
        await h.kill("metrics")
        while {b.robot_id for b in batches} != set(ROBOTS):  # every round-2 batch went out into the void
            batch = await until(rows, lambda b: isinstance(b, m.TickBatch) and b.round == 2)
            assert isinstance(batch, m.TickBatch)
            batches.append(batch)
        h.start_metrics()
        assert await h.finish() == "done"
        batches.extend(b for b in queued(rows) if isinstance(b, m.TickBatch))

    h = run_scenario(tmp_path, body, robot_resend_s=0.3)
    assert_same_exports(h.out_dir, reference)
    sent = [b.robot_id for b in batches if b.round == 2]
    assert all(sent.count(robot) >= 2 for robot in ROBOTS), sent  # each one re-sent at least once


def test_a_board_restarted_after_the_summaries_rebuilds_its_boards_from_metrics(
    tmp_path: Path, reference: Path
) -> None:
    async def body(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        commits = h.spy(keys.metrics_committed(RUN))
        await h.start_all()
        await until(status, running(2))
        await h.kill("board")
        await until(commits, lambda c: isinstance(c, m.RoundCommitted) and c.round == 2)
        h.start_board()  # round 2's summaries reached only metrics
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)


def test_a_world_restarted_mid_round_resumes_from_the_last_commit(tmp_path: Path, reference: Path) -> None:
    async def body(h: Harness) -> None:
        await h.start_all_until_action("r1", 2, 12)
        await h.kill("world")
        again = h.spy(keys.world_status(RUN))
        world = h.start_world()  # the robots stay up: the new world's restore point rolls them back
        assert await h.finish() == "done"
        assert world.replays == 0
        resumed = [s.round for s in queued(again) if isinstance(s, m.RunStatus) and s.phase == "running"]
        assert resumed == [1, 2, 3]  # from round 2, the first one not committed
        assert [r.stage for r in h.robots.values()] == [("round", 3)] * 3

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    for robot in ROBOTS:
        assert h.calls(robot) == [[1, 2, 3]], robot


def test_a_stop_request_stops_at_the_next_commit_and_a_resume_finishes_the_run(
    tmp_path: Path, reference: Path
) -> None:
    replies: list[m.Message] = []
    statuses: list[m.RunStatus] = []

    async def first(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        stop = m.StopRequest(requester="test", reason="the test asks")
        h.start_world()
        replies.append(await ask(h, stop))  # waiting for its participants: refused
        h.start_metrics()
        h.start_board()
        for slot in range(3):
            await h.start_robot(slot)
        await until(status, running(2))
        replies.append(await ask(h, stop))
        assert await h.finish() == "stopped"
        statuses.extend(s for s in queued(status) if isinstance(s, m.RunStatus))

    stopped = run_scenario(tmp_path, first)
    assert [(r.accepted, r.message) for r in replies if isinstance(r, m.StopReply)] == [
        (False, f"run {RUN} is not running"),
        (True, f"run {RUN} stops after the next round commit"),
    ]
    last = statuses[-1]
    assert (last.phase, last.round) == ("stopped", 2)
    assert "the test asks" in last.message and "resumable" in last.message
    assert not (tmp_path / "out" / "records.csv").exists()  # no exports of an unfinished run

    async def resume(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        await h.start_all()
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 0
        resumed = [s.round for s in queued(status) if isinstance(s, m.RunStatus) and s.phase == "running"]
        assert resumed == [2, 3]  # the boundary writing policy 3, then round 3

    resumed = run_scenario(tmp_path, resume)
    assert_same_exports(tmp_path / "out", reference)
    for robot in ROBOTS:  # each policy asked for once over both runs
        asked = [k for calls in stopped.calls(robot) + resumed.calls(robot) for k in calls]
        assert asked == [1, 2, 3], robot


def test_a_robot_killed_after_its_own_rollout_ended_is_replayed_at_the_commit(
    tmp_path: Path, reference: Path
) -> None:
    """r2 reaches the goal at tick 36 of round 3 (the world is done with it) and dies while r1 and
    r3 still run: the world replays its round after the others' RoundEnd, then repeats RoundEnd."""

    async def body(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        await h.start_all()
        await until(status, running(3))
        answers = h.spy(keys.robot_action(RUN, "r2"))
        done = await until(
            answers, lambda a: isinstance(a, m.ActionMsg) and a.round == 3 and a.action is None
        )
        assert isinstance(done, m.ActionMsg) and done.tick == 36
        await h.kill("r2")
        robot = await h.start_robot(1)
        assert robot.stage == ("policy", 3)
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 1

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    assert h.calls("r2") == [[1, 2, 3], []]


@pytest.mark.parametrize("budget", [False, True], ids=["no-budget", "token-budget"])
def test_every_service_killed_mid_round_and_restarted_finishes_the_run(
    tmp_path: Path, references: Callable[[ExperimentConfig], Path], budget: bool
) -> None:
    """Everything dies in round 2; restarted from the store and the checkpoints, the world resumes
    round 2 with the tokens metrics counted (with a budget, policy 3's refusals name them)."""
    cfg = CFG
    if budget:  # exactly policies 1 and 2: every call for policy 3 is refused by the budget
        spent = _tokens_of_policies_1_and_2(references(CFG))
        cfg = _with_budget(CFG, spent)
    reference = references(cfg)
    if budget:
        errors = [c["error"] for c in _calls(reference) if c["round"] == 3]
        assert errors == [errors[0]] * 3 and f"{spent} of {spent} tokens spent" in errors[0]
        assert all(c["error"] is None for c in _calls(reference) if c["round"] <= 2)

    async def crash(h: Harness) -> None:
        await h.start_all_until_action("r3", 2, 12)
        for name in ("world", "metrics", "board", *ROBOTS):
            await h.kill(name)

    first = run_scenario(tmp_path, crash, cfg=cfg)
    assert not (tmp_path / "out" / "records.csv").exists()
    statuses: list[m.RunStatus] = []

    async def restart(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        await h.start_all()
        assert [r.stage for r in h.robots.values()] == [("policy", 2)] * 3
        assert await h.finish() == "done"
        statuses.extend(s for s in queued(status) if isinstance(s, m.RunStatus))

    second = run_scenario(tmp_path, restart, cfg=cfg)
    assert_same_exports(tmp_path / "out", reference)
    assert [s.round for s in statuses if s.phase == "running"] == [1, 2, 3]  # resumed in round 2
    for robot in ROBOTS:
        assert first.calls(robot) + second.calls(robot) == [[1, 2], [] if budget else [3]], robot


def test_a_robot_restarted_without_its_checkpoints_fails_the_run_clearly(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        await h.start_all_until_action("r2", 2, 12)
        await h.kill("r2")
        robot = await h.start_robot(1, checkpoints=tmp_path / "another-volume")
        assert robot.stage == ("fresh", 0)
        with pytest.raises(RunFailed) as failure:
            await h.tasks.pop("world")
        assert str(failure.value) == (
            "r2 came back restored to fresh 0, not to the start of round 2 "
            "(are its checkpoints on a volume that survives restarts?)"
        )
        failed = await until(status, lambda s: isinstance(s, m.RunStatus) and s.phase == "failed")
        assert isinstance(failed, m.RunStatus) and failed.message == str(failure.value)

    run_scenario(tmp_path, body)


def test_rows_that_never_reach_metrics_fail_the_round_naming_them(tmp_path: Path) -> None:
    def r2_ticks_of_round_2(key: str, msg: m.Message) -> bool:
        return isinstance(msg, m.TickBatch) and msg.round == 2

    async def body(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        h.start_metrics()
        h.start_board()
        h.start_world(board_s=3.0)
        lossy = DropOnPublish(h.hub, r2_ticks_of_round_2)
        for slot in range(3):
            await h.start_robot(slot, bus=lossy if slot == 1 else None)
        with pytest.raises(RunFailed) as failure:
            await h.tasks.pop("world")
        assert str(failure.value) == "round 2 not committed within 3 s: metrics lacks r2: ticks"
        failed = await until(status, lambda s: isinstance(s, m.RunStatus) and s.phase == "failed")
        assert isinstance(failed, m.RunStatus) and failed.message == str(failure.value)
        assert lossy.dropped >= 2  # sent, and re-sent while unacknowledged

    run_scenario(tmp_path, body, robot_resend_s=0.3)


# -- the per-tick LLM baseline: tick calls are rows too ---------------------------------------
@pytest.mark.parametrize("killed", ["r2", "world"])
def test_per_tick_llm_kill_mid_round_asks_no_tick_twice(
    tmp_path: Path, per_tick_reference: Path, killed: str
) -> None:
    """A robot killed mid-round replays its round; a world killed mid-round resumes from the last
    commit while the robots survive (they roll back in-process to their policy-2 checkpoints).
    Either way the exports are exact and the journal answers every replayed tick."""

    async def body(h: Harness) -> None:
        await h.start_all_until_action("r2", 2, 12)
        await h.kill(killed)
        if killed == "world":
            h.start_world(board_s=5.0)
        else:
            await h.start_robot(1)
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == (1 if killed == "r2" else 0)

    h = run_scenario(tmp_path, body, cfg=PER_TICK)
    assert_same_exports(h.out_dir, per_tick_reference)
    if killed == "r2":
        before, after = (w.calls for w in h.tick_writers["r2"])
        assert not set(before) & set(after)  # the replayed ticks were answered by the journal
        assert (2, 0) in before and (2, 12) in before and (3, 0) in after
