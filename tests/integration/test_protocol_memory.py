"""Protocol validation (issue #9): well-formed messages that do not fit the protocol state are
ignored without side effects and counted, and the run ends exactly as an undisturbed one.

Each scenario runs every real service class over the in-memory bus (the harness of
test_recovery_memory.py) while a forger on the same hub publishes one kind of message that
passes schema validation but must not be acted on: the case that crashed a robot before (a
Step far in the future), terminal statuses nobody ended with, restore points no world set,
announcements of instances that hold no slot, commits metrics never made, rows on another
robot's key or of rounds not yet run, second versions of stored rows. The exports must equal the
in-process reference byte for byte, and each forgery must show in the rejection counts under
its key pattern and reason.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from pathlib import Path

from contracts import keys
from contracts import messages as m
from services.bus.memory import MemoryBus, MemoryHub
from tests.integration.test_recovery_memory import (
    RUN,
    Harness,
    assert_same_exports,
    reference,  # noqa: F401  (a fixture)
    references,  # noqa: F401  (a fixture)
    run_scenario,
    running,
    until,
)


def rejected(h: Harness) -> Counter[tuple[str, str]]:
    """Every service's rejections, summed over the buses of the run."""
    total: Counter[tuple[str, str]] = Counter()
    for bus in h.buses:
        total.update(bus.stats.rejections.counts)
    return total


async def started_round(h: Harness, k: int) -> None:
    """Start every service and wait until round `k` runs."""
    status = h.spy(keys.world_status(RUN))
    await h.start_all()
    await until(status, running(k))


def test_a_step_far_in_the_future_is_ignored_not_fatal(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    """The issue's case: a well-formed Step of round 1 tick 1,000,036 made robot r1 exit."""

    async def body(h: Harness) -> None:
        await h.start_all_until_action("r1", 1, 3)
        forger = h.bus()
        for tick in (1_000_036, 2, 0):  # far ahead; past (r1 acted on tick 3 already)
            forged = m.Step(round=1, tick=tick, observation=None,
                            previous=None if tick == 0 else _transition())  # fmt: skip
            await forger.publish(keys.robot_step(RUN, "r1"), forged)
        later = m.Step(round=7, tick=0, observation=None, previous=None)
        await forger.publish(keys.robot_step(RUN, "r1"), later)
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    counts = rejected(h)
    assert counts[("robot/*/step", "future")] == 2  # tick 1,000,036 and round 7
    assert counts[("robot/*/step", "stale")] == 2  # ticks 2 and 0


def _transition() -> m.TransitionMsg:
    return m.TransitionMsg(
        action="FORWARD", turn_deg=0.0, forward=1.0, x_next=1.0, y_next=1.0, heading_next=0.0,
        distance_next=10.0, angle_error_next=0.0, on_goal_next=False, timeout_next=False,
    )  # fmt: skip


def test_terminal_statuses_the_world_does_not_end_with_are_ignored(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    async def body(h: Harness) -> None:
        await started_round(h, 2)
        forger = h.bus()
        for phase in ("done", "failed", "stopped"):
            await forger.publish(keys.world_status(RUN), m.RunStatus(phase=phase, round=2))  # type: ignore[arg-type]
        await asyncio.sleep(0.2)
        assert all(not task.done() for task in h.tasks.values()), "a service ended on a forged status"
        assert await h.finish() == "done"  # every service ends with the world's own "done"

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    # robots, board and metrics each hold the newest as a candidate; the older ones are superseded
    assert rejected(h)[("world/status", "unverified")] >= 5 * 2


def test_a_restore_point_no_world_set_rolls_nothing_back(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    async def body(h: Harness) -> None:
        await started_round(h, 2)
        forger = h.bus()
        await forger.publish(keys.world_restore(RUN), m.Restore(stage="policy", round=1, epoch=42))
        await forger.publish(keys.world_restore(RUN), m.Restore(stage="round", round=99, epoch=43))
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 0

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    counts = rejected(h)
    assert counts[("world/restore", "unverified")] == 3  # every robot asked the world: not its epoch
    assert counts[("world/restore", "invalid")] == 3  # round 99 of a 3-round run


def test_announcements_of_instances_without_a_slot_replay_nothing(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    async def body(h: Harness) -> None:
        await h.start_all_until_action("r2", 2, 5)
        forger = h.bus()
        stranger = m.RobotJoined(robot_id="r2", instance_id="intruder", stage="policy", round=2)
        await forger.publish(keys.robot_joined(RUN, "r2"), stranger)
        on_wrong_key = m.RobotJoined(robot_id="r3", instance_id="intruder", stage="fresh", round=0)
        await forger.publish(keys.robot_joined(RUN, "r1"), on_wrong_key)
        holder = h.robots["r2"].instance_id  # a mutated repeat of the real instance's announcement
        repeat = m.RobotJoined(robot_id="r2", instance_id=holder, stage="policy", round=2)
        await forger.publish(keys.robot_joined(RUN, "r2"), repeat)
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 0

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    counts = rejected(h)
    assert counts[("robot/*/joined", "unknown_instance")] >= 1
    assert counts[("robot/*/joined", "wrong_sender")] >= 1


def test_commits_and_exports_metrics_never_announced_do_not_move_the_world(
    tmp_path: Path,
    reference: Path,  # noqa: F811
) -> None:
    async def body(h: Harness) -> None:
        await started_round(h, 1)
        forger = h.bus()
        boards = h.spy(keys.board_round(RUN))
        await forger.publish(keys.metrics_committed(RUN), m.RoundCommitted(round=1))
        await forger.publish(keys.metrics_committed(RUN), m.RoundCommitted(round=3))
        await forger.publish(keys.metrics_done(RUN), m.ExportsWritten(out_dir="/x", records=9, ticks=9,
                                                                      llm_calls=9, summary={}))  # fmt: skip
        await until(boards, lambda b: isinstance(b, m.BoardMsg) and b.round == 1)
        assert h.world is not None and h.world.committed <= 1
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    assert rejected(h)[("metrics/committed", "future")] >= 1


class HoldRound(MemoryBus):
    """r3's bus: its rows and summary of round `k` wait for `release`, so neither can metrics
    commit round k nor the board build B^k before the test lets them."""

    def __init__(self, hub: MemoryHub, k: int) -> None:
        super().__init__(hub)
        self.k = k
        self.release = asyncio.Event()

    async def publish(self, key: str, message: m.Message) -> None:
        if isinstance(message, m.RecordRow | m.RoundSummaryMsg | m.TickBatch) and message.round == self.k:
            await self.release.wait()
        await super().publish(key, message)


async def until_counted(h: Harness, expected: dict[tuple[str, str], int], timeout_s: float = 30.0) -> None:
    """Until the services have rejected at least `expected` (bounded; the failure names them)."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while any(rejected(h)[what] < n for what, n in expected.items()):
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(
                f"not rejected within {timeout_s:g} s: {expected}, counted {dict(rejected(h))}"
            )
        await asyncio.sleep(0.01)


def test_rows_of_other_keys_future_rounds_or_second_versions_change_no_export(
    tmp_path: Path,
    reference: Path,  # noqa: F811
) -> None:
    """Forged rows and summaries reach metrics and the board while round 2 runs. r3's round-2 rows
    are held until every forgery is handled, so round 3 is still the future for both, whatever the
    machine's speed (run free, a loaded machine once let metrics commit round 2 first and keep the
    forged round-3 row)."""

    async def body(h: Harness) -> None:
        rows = h.spy(keys.telemetry_record_all(RUN), keys.board_summary_all(RUN))
        status = h.spy(keys.world_status(RUN))
        held = HoldRound(h.hub, 2)
        h.start_metrics()
        h.start_board()
        h.start_world()
        for slot in range(2):
            await h.start_robot(slot)
        await h.start_robot(2, bus=held)
        await until(status, running(1))
        first = await until(rows, lambda r: isinstance(r, m.RecordRow) and r.robot_id == "r1")
        summary = await until(rows, lambda r: isinstance(r, m.RoundSummaryMsg) and r.robot_id == "r1")
        assert isinstance(first, m.RecordRow) and isinstance(summary, m.RoundSummaryMsg)
        # the real row and summary are queued at metrics and the board ahead of every forgery (FIFO)
        forger = h.bus()
        changed = first.model_copy(update={"finish_tick": 1, "success": not first.success})
        await forger.publish(keys.telemetry_record(RUN, "r1"), changed)  # a second version: kept out
        await forger.publish(keys.telemetry_record(RUN, "r2"), first)  # r1's row on r2's key
        await forger.publish(keys.telemetry_record(RUN, "r9"), first)  # a robot not in the roster
        ahead = first.model_copy(update={"round": 3})
        await forger.publish(keys.telemetry_record(RUN, "r1"), ahead)  # a round not yet run
        await forger.publish(keys.telemetry_record(RUN, "r1"), first.model_copy(update={"seed": 12345}))
        await forger.publish(keys.board_summary(RUN, "r3"), summary)  # r1's summary on r3's key
        await forger.publish(keys.board_summary(RUN, "r1"), summary.model_copy(update={"rationale": "x"}))
        await forger.publish(keys.board_summary(RUN, "r1"), summary.model_copy(update={"round": 3}))
        batch = m.TickBatch(robot_id="r1", round=1, rows=[], llm_calls=0)
        await forger.publish(keys.telemetry_ticks(RUN, "r1"), batch)  # another r1 round 1 (or too early)
        await until_counted(h, {("telemetry/record/*", "future"): 1, ("board/summary/*", "future"): 2})
        held.release.set()
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    counts = rejected(h)
    assert counts[("telemetry/record/*", "conflict")] == 1
    assert counts[("telemetry/record/*", "wrong_sender")] == 1
    assert counts[("telemetry/record/*", "unknown_robot")] == 1
    assert counts[("telemetry/record/*", "future")] == 1
    assert counts[("telemetry/record/*", "invalid")] == 1  # seed 12345 is not this run's
    assert counts[("board/summary/*", "wrong_sender")] == 2  # at metrics and at the board
    assert counts[("board/summary/*", "future")] == 2
    assert counts[("board/summary/*", "conflict")] >= 1  # metrics; the board has built B^1 or holds it
    assert counts[("telemetry/ticks/*", "conflict")] + counts[("telemetry/ticks/*", "invalid")] == 1


class ForgedAck(MemoryBus):
    """r2's bus: its first TickBatch is lost, and at that moment a forger acknowledges it."""

    def __init__(self, hub: MemoryHub) -> None:
        super().__init__(hub)
        self.lost = 0

    async def publish(self, key: str, message: m.Message) -> None:
        if isinstance(message, m.TickBatch) and message.round == 1 and not self.lost:
            self.lost += 1
            forged = m.RowsAck(robot_id="r2", ids=["ticks/1"])
            await super().publish(keys.metrics_ack(RUN, "r2"), forged)
            return
        await super().publish(key, message)


def test_a_forged_acknowledgement_loses_no_row(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    """An acknowledgement on the bus can be forged (the row ids are predictable): the robot keeps
    acknowledged rows until the world runs the next round, and re-sends them each time the world
    repeats the round's end while the commit waits."""
    bus: list[ForgedAck] = []

    async def body(h: Harness) -> None:
        h.start_metrics()
        h.start_board()
        h.start_world()  # repeats a round's end every second while its commit waits
        for slot in range(3):
            if slot == 1:
                bus.append(ForgedAck(h.hub))
            await h.start_robot(slot, bus=bus[0] if slot == 1 else None)
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body)
    assert bus[0].lost == 1
    assert_same_exports(h.out_dir, reference)


def test_a_forged_restore_just_before_a_world_restart_does_not_stop_the_rollback(
    tmp_path: Path,
    reference: Path,  # noqa: F811
) -> None:
    """The review's case: a Restore of another epoch arrives while the world is down; the real
    one follows within a second. Each robot asks the world and rolls back to what it answers."""

    async def body(h: Harness) -> None:
        await h.start_all_until_action("r1", 2, 12)
        await h.kill("world")
        forger = h.bus()
        await forger.publish(keys.world_restore(RUN), m.Restore(stage="policy", round=1, epoch=7))
        h.start_world()
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    assert rejected(h)[("world/restore", "unverified")] == 3  # no world answered: each robot kept its state


def test_a_slot_claimed_by_a_client_that_never_runs_is_free_again(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    """While r2 restarts, another client claims its slot and never comes up: the claim lapses
    after `claim_s` without a liveliness token, and the restarted r2 gets its slot back."""

    async def body(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        h.start_metrics()
        h.start_board()
        h.start_world(claim_s=2.0)
        for slot in range(3):
            await h.start_robot(slot)
        await until(status, running(2))
        await h.kill("r2")
        squatter = h.bus()
        while True:  # the slot is free once the world saw r2's token go
            replies = await squatter.query(keys.world_claim(RUN), m.SlotClaim(instance_id="squatter", slot=1))
            if replies and isinstance(replies[0], m.SlotAssignment) and replies[0].granted:
                break
            await asyncio.sleep(0.01)
        started = asyncio.get_running_loop().time()
        await h.start_robot(1)  # refused while the squatter's claim holds, then granted
        assert asyncio.get_running_loop().time() - started >= 1.0
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
