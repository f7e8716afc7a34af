"""A robot whose newest checkpoints are damaged, over the in-memory bus (issue #21 item 3).

The run is stopped at a commit (after round 2 and the boundary writing policy 3), r2's newest
checkpoints are damaged, the run is resumed: r2 sets the damaged files aside and restores the
newest intact one; when that is older than the round the run resumes at, the world rolls every
robot back to it and replays the rounds from there. The exports equal an uninterrupted run, no
LLM reply is asked for twice, and metrics takes the replayed rows as re-sent (no conflict).
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import pytest

from contracts import keys
from contracts import messages as m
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
