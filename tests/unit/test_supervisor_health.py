"""The supervisor's rules beyond exit codes, on a fake clock with fake children (no process): a hung
child (its heartbeat file's mtime stopped changing) is killed and restarted, the same start-up
failure twice is not retried, a full disk stops the run, a status file that cannot be written is
said once; and the free space a run needs.

The services' side (the heartbeat, exit 4) is in tests/unit/test_service_health.py; the real runs
(SIGSTOP of a robot, a filled tmpfs) in tests/integration/test_health.py."""

from __future__ import annotations

import errno
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import pytest

from crossllm.launch import health, launcher, processes
from crossllm.launch.health import Liveness, failure_line, space_needed
from crossllm.launch.processes import DiskFull, LaunchFailed, RestartPolicy, Supervisor
from shared.config import resolve_config

POLICY = RestartPolicy(max_restarts=5, first_backoff_s=0.5, max_backoff_s=8.0)
LIVE = Liveness(deadline_s=20.0, first_beat_s=90.0)


class FakeProc:
    """A child process as the supervisor sees it: a pid, poll(), a kill that ends it."""

    pids = iter(range(10_000, 20_000))

    def __init__(self) -> None:
        self.pid = next(FakeProc.pids)
        self.returncode: int | None = None

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int | None:
        return self.returncode


class World:
    """A fake clock and the fake children it spawned: `outputs` is what each next incarnation
    writes to its log before it runs."""

    def __init__(self, tmp_path: Path) -> None:
        self.now = 1000.0
        self.procs: list[FakeProc] = []
        self.killed: list[int] = []
        self.outputs: list[str] = []
        self.notes: list[str] = []
        logs = tmp_path / "logs"
        self.sup = Supervisor(logs, POLICY, self.notes.append, logs / "services.json", clock=lambda: self.now,
                              spawner=self.spawn, kill=self.kill)  # fmt: skip

    def spawn(self, argv: Sequence[str], env: Mapping[str, str], log: IO[bytes]) -> Any:
        if self.outputs:
            log.write(self.outputs.pop(0).encode())
            log.flush()
        proc = FakeProc()
        self.procs.append(proc)
        return proc

    def kill(self, proc: Any) -> None:
        self.killed.append(proc.pid)
        proc.returncode = -9

    def at(self, t: float) -> list[processes.Child]:
        """Advance the clock to 1000 + t with a supervision pass every second at most (the
        launcher's loop makes one every 50 ms), the last one at 1000 + t."""
        target, ended = 1000.0 + t, []
        while True:
            self.now = min(target, self.now + 1.0)
            ended += self.sup.poll()
            if self.now >= target:
                return ended

    def jump(self, t: float) -> list[processes.Child]:
        """One pass at 1000 + t, none before it (the supervisor itself was stopped meanwhile)."""
        self.now = 1000.0 + t
        return self.sup.poll()


def beat(child: processes.Child, mtime: float, content: str = "starting") -> None:
    """The child's event loop touched its heartbeat file (mtime on any clock: only changes count)."""
    assert child.beat_file is not None
    child.beat_file.write_text(content)
    os.utime(child.beat_file, (mtime, mtime))


# ---------------------------------------------------------------- hung children


def test_a_child_beating_is_left_alone_and_one_that_stops_is_killed_after_its_deadline(
    tmp_path: Path,
) -> None:
    w = World(tmp_path)
    robot = w.sup.start("robot-r1", ["robot"], {}, liveness=LIVE)
    assert robot.env["CROSSLLM_HEARTBEAT_FILE"] == str(tmp_path / "logs" / "robot-r1.beat")
    for t in range(1, 31):  # beats every second for 30 s
        beat(robot, 5000.0 + t)
        w.at(t)
    assert w.killed == []
    w.at(50.0)  # last beat seen at t=30: 20 s of silence is not yet past the deadline
    assert w.killed == []
    w.at(50.5)
    assert w.killed == [robot.popen.pid]
    assert robot.hung == "no heartbeat for 20 s"
    w.at(50.6)  # its exit (-9) is noted like a crash's, and its restart scheduled
    assert w.notes == ["robot-r1 was hung (no heartbeat for 20 s) and killed: restart 1/5 in 0.5 s"]
    w.at(51.1)
    assert robot.restarts == 1 and robot.popen is w.procs[1] and robot.hung is None
    log = robot.log_path.read_text()
    marker = "--- crossllm: restart 1/5 of robot-r1, which was hung (no heartbeat for 20 s) and killed ---"
    assert marker in log
    doc = json.loads((tmp_path / "logs" / "services.json").read_text())
    assert doc["robot-r1"] == {"pid": robot.popen.pid, "restarts": 1, "hangs": 1, "exit_codes": [-9],
                               "state": "running"}  # fmt: skip


def test_the_first_beat_has_a_longer_grace_and_the_old_beats_do_not_count(tmp_path: Path) -> None:
    w = World(tmp_path)
    beat_file = tmp_path / "logs" / "world.beat"
    beat_file.parent.mkdir(parents=True)
    beat_file.write_text("up")  # an earlier incarnation's (a resumed run): removed at the start
    world = w.sup.start("world", ["world"], {}, liveness=LIVE)
    assert not beat_file.exists()
    w.at(89.0)
    assert w.killed == []
    w.at(90.5)
    assert w.killed == [world.popen.pid] and world.hung == "no heartbeat for 90 s since it started"


def test_a_restarted_child_gets_the_first_beat_grace_again(tmp_path: Path) -> None:
    w = World(tmp_path)
    robot = w.sup.start("robot-r1", ["robot"], {}, liveness=LIVE)
    beat(robot, 1.0)
    w.at(1.0)
    w.at(21.5)  # hung: killed
    w.at(21.6)  # exit noted: restart in 0.5 s
    w.at(22.1)  # restarted at t=22.1
    assert robot.restarts == 1
    w.at(22.1 + 89.0)
    assert w.killed == [w.procs[0].pid]  # the new incarnation has not beaten yet: within its grace
    w.at(22.1 + 90.5)
    assert w.killed == [w.procs[0].pid, w.procs[1].pid]


def test_only_the_hung_child_is_killed_and_one_without_liveness_has_no_deadline(tmp_path: Path) -> None:
    w = World(tmp_path)
    hung = w.sup.start("robot-r1", ["robot"], {}, liveness=LIVE)
    healthy = w.sup.start("robot-r2", ["robot"], {}, liveness=LIVE)
    stub = w.sup.start("llm-stub", ["llm-stub"], {})
    assert stub.beat_file is None and "CROSSLLM_HEARTBEAT_FILE" not in stub.env
    first = hung.popen.pid
    beat(hung, 1.0)
    for t in range(1, 40):
        beat(healthy, 100.0 + t)
        w.at(t)
    assert w.killed == [first]  # at t = 22, then restarted (its new incarnation within its grace)
    assert (hung.hangs, hung.restarts) == (1, 1)
    assert (healthy.hangs, healthy.restarts, stub.hangs, stub.restarts) == (0, 0, 0, 0)


def test_a_stalled_supervisor_does_not_take_its_own_pause_for_hung_children(tmp_path: Path) -> None:
    """A pass 30 s after the one before (the launcher itself was stopped or starved): nobody watched,
    so the silence counts from now, and a child that beats again is left alone."""
    w = World(tmp_path)
    robot = w.sup.start("robot-r1", ["robot"], {}, liveness=LIVE)
    beat(robot, 1.0)
    w.at(1.0)
    w.jump(31.0)
    assert w.killed == []
    beat(robot, 2.0)
    w.at(32.0)
    w.at(51.0)
    assert w.killed == []
    w.at(52.5)  # silent since 32: now it is hung
    assert w.killed == [robot.popen.pid]


def test_nothing_is_killed_once_the_run_is_over(tmp_path: Path) -> None:
    w = World(tmp_path)
    w.sup.start("metrics", ["metrics"], {}, liveness=LIVE)
    w.sup.freeze()
    w.at(500.0)
    assert w.killed == []


# ---------------------------------------------------------------- the same start-up failure


CORRUPT = (
    "2026-12-24 23:10:01,123 crossllm.robot INFO robot starting\n"
    "2026-12-24 23:10:01,456 crossllm.serve ERROR service crashed\n"
    "Traceback (most recent call last):\n"
    '  File "services/checkpoint.py", line 80, in load_checkpoint\n'
    "    raise ValueError(...)\n"
    "ValueError: runs/x/checkpoints/r1/round-0002.ckpt is not a checkpoint\n"
    "2026-12-24 23:10:01,999 crossllm.serve INFO robot rejected 0 message(s)\n"
)


def test_failure_line_is_the_last_error_without_its_time_stamp() -> None:
    assert failure_line(CORRUPT) == "ValueError: runs/x/checkpoints/r1/round-0002.ckpt is not a checkpoint"
    logged = "2026-12-24 23:10:01,456 crossllm.world ERROR run t failed: no robot joined\nbye\n"
    assert failure_line(logged) == "crossllm.world ERROR run t failed: no robot joined"
    assert failure_line("starting\n2026-12-24 23:10:01,456 crossllm.x INFO last words\n\n") == (
        "crossllm.x INFO last words"
    )
    assert failure_line("--- crossllm: restart 1/5 of x, which exited with code 1 ---\n") == ""


def test_the_same_start_up_failure_twice_stops_the_run_naming_the_error_and_the_log(tmp_path: Path) -> None:
    w = World(tmp_path)
    w.outputs = [CORRUPT, CORRUPT.replace("23:10:01", "23:10:33")]  # the same but for the time
    robot = w.sup.start("robot-r1", ["robot"], {}, liveness=LIVE)
    w.procs[0].returncode = 1
    w.at(1.0)
    assert w.notes == ["robot-r1 exited with code 1: restart 1/5 in 0.5 s"]
    w.at(1.5)
    w.procs[1].returncode = 1
    with pytest.raises(LaunchFailed) as failure:
        w.at(2.0)
    assert str(failure.value) == (
        "robot-r1 failed the same way at two starts in a row (code 1: ValueError: "
        "runs/x/checkpoints/r1/round-0002.ckpt is not a checkpoint); not restarted again "
        f"(log: {robot.log_path})"
    )
    assert len(w.procs) == 2 and robot.state == "exited"


def test_different_failures_kills_and_failures_after_joining_are_restarted(tmp_path: Path) -> None:
    w = World(tmp_path)
    w.outputs = ["ValueError: one\n", "ValueError: two\n", "ValueError: two\n", "", "ValueError: two\n"]
    robot = w.sup.start("robot-r1", ["robot"], {}, liveness=LIVE)
    t = 0.0

    def fail(code: int, up: bool = False) -> None:
        nonlocal t
        if up:
            beat(robot, 7.0 + t, "up")  # this incarnation joined its run
        w.procs[-1].returncode = code
        t += 10.0
        w.at(t)  # exit noted
        w.at(t + 9.0)  # restarted

    fail(1)  # "one"
    fail(1)  # "two": another error
    fail(1, up=True)  # "two" again, but after it joined: not a start-up failure
    fail(-9)  # killed: no error of its own
    fail(1)  # "two" again, but the failure before was a kill
    assert robot.restarts == 5 and len(w.procs) == 6


# ---------------------------------------------------------------- a full disk, an unwritable status


def test_a_child_out_of_disk_stops_the_run_naming_the_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(processes, "free_bytes", lambda _: 3_400_000)
    w = World(tmp_path)
    w.sup.start("metrics", ["metrics"], {}, liveness=LIVE)
    w.procs[0].returncode = 4
    with pytest.raises(DiskFull) as full:
        w.at(1.0)
    assert str(full.value) == (
        f"{tmp_path}'s filesystem is full (3 MB free): free space and resume with "
        f"crossllm run --resume {tmp_path}"
    )
    assert w.notes == []


def test_a_failure_with_no_space_left_is_a_full_disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A service that crashed some other way while the folder had under 1 MiB free: out of space."""
    free = [10 << 20]
    monkeypatch.setattr(processes, "free_bytes", lambda _: free[0])
    w = World(tmp_path)
    w.sup.start("robot-r1", ["robot"], {}, liveness=LIVE)
    w.procs[0].returncode = 1
    w.at(1.0)  # 10 MiB free: an ordinary crash, restarted
    w.at(2.0)
    free[0] = (1 << 20) - 1
    w.procs[1].returncode = 1
    with pytest.raises(DiskFull):
        w.at(3.0)


def test_a_status_file_that_cannot_be_written_is_said_once(tmp_path: Path) -> None:
    blocker = tmp_path / "logs" / "status"
    blocker.parent.mkdir(parents=True)
    blocker.write_text("a file where the status folder should be")
    notes: list[str] = []
    sup = Supervisor(tmp_path / "logs", POLICY, notes.append, blocker / "services.json",
                     spawner=lambda *_: FakeProc(), kill=lambda _: None)  # fmt: skip
    sup.start("world", ["world"], {})
    sup.start("board", ["board"], {})
    assert len(notes) == 1
    assert notes[0].startswith(f"cannot write {blocker / 'services.json'} (")
    assert notes[0].endswith("); supervising without it")
    blocker.unlink()
    sup.write_status()
    assert notes[1] == f"{blocker / 'services.json'} is written again"
    assert set(json.loads((blocker / "services.json").read_text())) == {"world", "board"}


# ---------------------------------------------------------------- the space a run needs


def test_the_space_a_run_needs_is_counted_from_its_rows_calls_and_checkpoints() -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 10), ("max_ticks", 300)])
    # 3 robots: 3 x 10 x 300 tick rows of 1,500 bytes, 30 calls of 32 KiB, 3 x 7 checkpoints of 1.5 MB, 8 MB
    assert space_needed(cfg) == 13_500_000 + 983_040 + 31_500_000 + 8_000_000


def test_the_kept_checkpoints_are_the_robots() -> None:
    from services.robot.recovery import KEEP_CHECKPOINTS

    assert health.KEPT_CHECKPOINTS == KEEP_CHECKPOINTS


def test_a_run_is_refused_when_its_folder_has_less_free_than_it_still_needs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 10), ("max_ticks", 300)])
    need = space_needed(cfg)  # 53,983,040 bytes
    monkeypatch.setattr(launcher, "free_bytes", lambda _: need - 1)
    monkeypatch.setattr(processes, "free_bytes", lambda _: need - 1)
    out = tmp_path / "run"
    with pytest.raises(DiskFull) as refused:
        launcher.check_free_space(cfg, out)
    assert str(refused.value) == (
        f"{out}'s filesystem has 54 MB free and this run needs about 54 MB: free space or choose "
        "another --out (nothing was started)"
    )
    out.mkdir()
    (out / "metrics.sqlite").write_bytes(b"\0" * 1000)  # a resumed run's rounds: it needs less
    launcher.check_free_space(cfg, out)


def test_a_write_of_the_launchers_own_on_a_full_disk_is_the_one_line_not_a_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """run.json, world-config.json or a log that the launcher itself cannot write: ConfigFailed
    (exit 1) with the full-disk line; any other OSError is not disguised as one."""
    from crossllm.launch import runs

    cfg = resolve_config("C4", overrides=[("rounds", 2)])
    settings = runs.RunSettings(quiet=True)
    monkeypatch.setattr(processes, "free_bytes", lambda _: 0)
    errors = [OSError(errno.ENOSPC, "No space left on device"), OSError(errno.EACCES, "Permission denied")]

    def launch(*args: object, **kwargs: object) -> None:
        raise errors.pop(0)

    monkeypatch.setattr(runs, "launch_distributed", launch)
    with pytest.raises(runs.ConfigFailed) as failed:
        runs._launch(cfg, "t-full", tmp_path, settings, runs.progress_display(cfg, True), resume=False)
    assert failed.value.exit_code == 1
    assert str(failed.value) == (
        f"{tmp_path}'s filesystem is full (0 MB free): free space and resume with "
        f"crossllm run --resume {tmp_path}"
    )
    with pytest.raises(PermissionError):
        runs._launch(cfg, "t-full", tmp_path, settings, runs.progress_display(cfg, True), resume=False)
