"""A robot whose newest checkpoints are damaged, over the in-memory bus (issue #21 item 3).

The run is stopped at a commit (after round 2 and the boundary writing policy 3), r2's newest
checkpoints are damaged, the run is resumed: r2 sets the damaged files aside and restores the
newest intact one; when that is older than the round the run resumes at, the world rolls every
robot back to it and replays the rounds from there. The exports equal an uninterrupted run, no
LLM reply is asked for twice, and metrics takes the replayed rows as re-sent (no conflict).
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from pathlib import Path

import pytest

from contracts import keys
from contracts import messages as m
from services.robot import claim_slot
from services.world import RunFailed
from tests.helpers import queued
from tests.integration.test_recovery_memory import (
    ROBOTS,
    RUN,
    Harness,
    ask,
    assert_same_exports,
    reference,  # noqa: F401  (a fixture)
    references,  # noqa: F401  (a fixture)
    run_scenario,
    running,
    until,
)


def _rejected(h: Harness) -> Counter[str]:
    total: Counter[str] = Counter()
    for bus in h.buses:
        for (_, reason), n in bus.stats.rejections.counts.items():
            total[reason] += n
    return total


def _stopped_after_round_2(tmp_path: Path) -> Harness:
    async def first(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        await h.start_all()
        await until(status, running(2))
        await ask(h, m.StopRequest(requester="test", reason="the test asks"))
        assert await h.finish() == "stopped"

    return run_scenario(tmp_path, first)


def _damage(path: Path, how: str) -> None:
    blob = path.read_bytes()
    if how == "truncate":
        path.write_bytes(blob[: len(blob) // 2])
    else:  # one bit in the middle of the payload
        damaged = bytearray(blob)
        damaged[len(blob) // 2] ^= 0x10
        path.write_bytes(bytes(damaged))


def _resume(tmp_path: Path, statuses: list[m.RunStatus]) -> Harness:
    async def resume(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        await h.start_all()
        assert await h.finish() == "done"
        statuses.extend(s for s in queued(status) if isinstance(s, m.RunStatus))

    return run_scenario(tmp_path, resume)


@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_round_end_before_it(
    tmp_path: Path,
    reference: Path,  # noqa: F811  (the fixture)
    how: str,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """policy-0003 of r2 damaged: r2 restores round-0002 (still at the restore point, policy 3)
    and writes policy 3 again, its reply from the journal; no rollback of the others."""
    stopped = _stopped_after_round_2(tmp_path)
    where = tmp_path / "checkpoints" / RUN / "r2"
    _damage(where / "policy-0003.ckpt", how)
    statuses: list[m.RunStatus] = []
    with caplog.at_level(logging.ERROR, logger="crossllm.robot"):
        resumed = _resume(tmp_path, statuses)
    assert_same_exports(tmp_path / "out", reference)
    assert resumed.world is not None and resumed.world.rollbacks == 0
    assert [s.round for s in statuses if s.phase == "running"] == [2, 3]
    assert (where / "policy-0003.ckpt.bad").exists()
    assert any("policy-0003.ckpt is unusable" in r.getMessage() for r in caplog.records)
    for robot in ROBOTS:  # each policy asked of the LLM once over both runs
        asked = [k for calls in stopped.calls(robot) + resumed.calls(robot) for k in calls]
        assert asked == [1, 2, 3], robot
    assert _rejected(resumed)["conflict"] == 0


def test_damaged_checkpoints_back_to_round_2s_start_roll_every_robot_back(
    tmp_path: Path,
    reference: Path,  # noqa: F811  (the fixture)
    caplog: pytest.LogCaptureFixture,
) -> None:
    """policy-0003 and round-0002 of r2 damaged: r2 restores policy-0002, the start of round 2,
    which metrics committed: the world rolls r1 and r3 back to it too and replays round 2; the
    replayed rows are the ones metrics holds."""
    stopped = _stopped_after_round_2(tmp_path)
    where = tmp_path / "checkpoints" / RUN / "r2"
    _damage(where / "policy-0003.ckpt", "flip")
    _damage(where / "round-0002.ckpt", "truncate")
    statuses: list[m.RunStatus] = []
    with caplog.at_level(logging.WARNING):
        resumed = _resume(tmp_path, statuses)
    assert_same_exports(tmp_path / "out", reference)
    world = resumed.world
    assert world is not None and world.rollbacks == 1
    assert [s.round for s in statuses if s.phase == "running"] == [2, 1, 2, 3]  # back to round 2's start
    assert sorted(p.name for p in where.glob("*.bad")) == ["policy-0003.ckpt.bad", "round-0002.ckpt.bad"]
    assert any("rolls back to the start of round 2" in r.getMessage() for r in caplog.records)
    for robot in ROBOTS:  # the replayed boundary 3 answered from the journal
        asked = [k for calls in stopped.calls(robot) + resumed.calls(robot) for k in calls]
        assert asked == [1, 2, 3], robot
    assert [r.stage for r in resumed.robots.values()] == [("round", 3)] * 3
    assert _rejected(resumed)["conflict"] == 0


def test_a_robot_with_no_usable_checkpoint_fails_the_run_naming_the_files(tmp_path: Path) -> None:
    _stopped_after_round_2(tmp_path)
    where = tmp_path / "checkpoints" / RUN / "r2"
    for path in sorted(where.glob("*.ckpt")):
        _damage(path, "truncate")
    failures: list[str] = []

    async def resume(h: Harness) -> None:
        await h.start_all()
        with pytest.raises(RunFailed) as failure:
            await h.tasks.pop("world")
        failures.append(str(failure.value))

    run_scenario(tmp_path, resume)
    names = ", ".join(f"{stage}-{k:04d}.ckpt.bad" for stage, k in
                      [("policy", 1), ("policy", 2), ("policy", 3), ("round", 1), ("round", 2)])  # fmt: skip
    assert failures == [
        f"r2 has no usable checkpoint to resume from (needed: round 2's end); set aside as unusable: {names} "
        "(see its log for why)"
    ]


def test_a_robot_that_dies_after_its_claim_frees_its_slot_at_once(tmp_path: Path) -> None:
    """A robot process holds its liveliness token from its claim on (services/robot/process.py):
    dying in its restore, its token goes, the world frees the slot and the restarted robot gets it
    at once. Without the token the claim held the slot for claim_s (30 s), at every restart."""
    waits: list[float] = []

    async def body(h: Harness) -> None:
        h.start_metrics()
        h.start_board()
        world = h.start_world()
        assert world.timeouts.claim_s == 30.0
        crashed = h.bus()
        assert (await claim_slot(crashed, RUN, "robot-r2-first", 1)).granted
        squatter = h.bus()  # a claim without a token still holds its slot for claim_s
        reply = await squatter.query(keys.world_claim(RUN), m.SlotClaim(instance_id="other", slot=1))
        assert isinstance(reply[0], m.SlotAssignment) and reply[0].reason == "slot 1 is taken"
        token = crashed.token(keys.alive(RUN, "robot", "r2"))
        await asyncio.sleep(0.05)
        token.close()  # the process died restoring: its token goes with it
        started = asyncio.get_running_loop().time()
        again = await claim_slot(h.bus(), RUN, "robot-r2-second", 1, timeout_s=10)
        waits.append(asyncio.get_running_loop().time() - started)
        assert again.granted and again.robot_id == "r2"
        for task in h.tasks.values():
            task.cancel()

    run_scenario(tmp_path, body)
    assert waits[0] < 1.5, waits


def test_a_robot_killed_mid_round_with_a_damaged_round_start_rolls_the_round_back(
    tmp_path: Path,
    reference: Path,  # noqa: F811  (the fixture)
) -> None:
    """r2 dies at tick 12 of round 2 and its policy-0002 (the round's start) is damaged: it
    restores round-0001, one stage short of round 2's start. The world stops round 2 mid-way for
    every robot, rolls them back to policy 2 (r2 writes it again, from its journal) and runs
    round 2 again from tick 0."""

    async def body(h: Harness) -> None:
        await h.start_all_until_action("r2", 2, 12)
        await h.kill("r2")
        _damage(h.checkpoints / RUN / "r2" / "policy-0002.ckpt", "flip")
        robot = await h.start_robot(1)
        assert robot.stage == ("round", 1)
        assert await h.finish() == "done"
        assert h.world is not None and h.world.rollbacks == 1

    h = run_scenario(tmp_path, body)
    assert_same_exports(h.out_dir, reference)
    assert h.calls("r2") == [[1, 2], [3]]  # policy 2 again from the journal, not from the LLM
    assert h.calls("r1") == [[1, 2, 3]]
    assert _rejected(h)["conflict"] == 0
