"""The launcher's supervision with real child processes: restarts with the log kept, exit 2 never
restarted, the run's end with the world, deadlines, signals, and the environment each service gets."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from crossllm.launch.launcher import Launcher, RunInterrupted
from crossllm.launch.processes import LaunchFailed, RestartPolicy
from tests.helpers import FLAKY, launcher, py


def exits(code: int, after_s: float = 0.0) -> list[str]:
    return py(f"import sys, time; print('running', flush=True); time.sleep({after_s}); sys.exit({code})")


def status(tmp_path: Path) -> dict[str, dict[str, object]]:
    doc: dict[str, dict[str, object]] = json.loads((tmp_path / "logs" / "services.json").read_text())
    return doc


def test_a_failed_service_is_restarted_with_its_log_kept(tmp_path: Path) -> None:
    notes: list[str] = []
    run = launcher(tmp_path, notes)
    run.start_command("world", py(FLAKY, tmp_path / "n", 2, 0), {"MARK": "x"})
    try:
        assert run.run(timeout_s=30) == 0
    finally:
        run.stop_all()
    world = status(tmp_path)["world"]
    assert world["restarts"] == 2 and world["exit_codes"] == [1, 1, 0] and world["state"] == "exited"
    log = (tmp_path / "logs" / "world.log").read_text()
    assert [line for line in log.splitlines() if line.startswith("start")] == [
        "start 1",
        "start 2",
        "start 3",
    ]
    assert "--- crossllm: restart 1/3 of world, which exited with code 1 ---" in log
    assert "--- crossllm: restart 2/3 of world, which exited with code 1 ---" in log
    assert notes == [
        "world exited with code 1: restart 1/3 in 0.1 s",
        "world exited with code 1: restart 2/3 in 0.1 s",
    ]
    assert not list((tmp_path / "logs").glob(".*.tmp"))  # the status file is replaced atomically


def test_exit_2_is_never_restarted_and_fails_the_run_with_the_log_tail(tmp_path: Path) -> None:
    run = launcher(tmp_path)
    run.start_command("world", exits(0, after_s=30), {})
    run.start_command("metrics", py("import sys; print('bad flag --x'); sys.exit(2)"), {})
    started = time.monotonic()
    try:
        with pytest.raises(LaunchFailed, match=r"metrics exited with code 2 .*not restarted.*bad flag --x"):
            run.run(timeout_s=30)
    finally:
        run.stop_all()
    assert time.monotonic() - started < 5
    assert status(tmp_path)["metrics"]["restarts"] == 0


def test_a_service_that_used_up_its_restarts_fails_the_run_naming_it(tmp_path: Path) -> None:
    run = launcher(tmp_path)
    run.start_command("world", exits(0, after_s=30), {})
    run.start_command("robot-r2", py(FLAKY, tmp_path / "n", 99, 0), {})
    try:
        with pytest.raises(LaunchFailed) as failure:
            run.run(timeout_s=30)
    finally:
        run.stop_all()
    message = str(failure.value)
    assert message.startswith("robot-r2 exited with code 1 after 3 restarts, its limit: ")
    assert "start 4" in message  # the log's tail
    robot = status(tmp_path)["robot-r2"]
    assert robot["restarts"] == 3 and robot["exit_codes"] == [1, 1, 1, 1]


def test_no_restarts_at_all_fails_at_the_first_failure(tmp_path: Path) -> None:
    run = Launcher(tmp_path, "tcp/127.0.0.1:1", policy=RestartPolicy(max_restarts=0))
    run.start_command("world", exits(0, after_s=30), {})
    run.start_command("robot-r1", py("import os, signal; os.kill(os.getpid(), signal.SIGKILL)"), {})
    try:
        with pytest.raises(LaunchFailed, match=r"^robot-r1 exited with code -9 \(SIGKILL\) after 0 restarts"):
            run.run(timeout_s=30)
    finally:
        run.stop_all()


def test_the_run_ends_with_the_world_and_waits_for_the_others(tmp_path: Path) -> None:
    run = launcher(tmp_path)
    run.start_command("world", exits(0, after_s=0.3), {})
    run.start_command("metrics", exits(0, after_s=1.0), {})
    run.start_command("llm-stub", exits(0, after_s=60), {})  # a server: stopped, not waited for
    try:
        assert run.run(timeout_s=30) == 0
    finally:
        run.stop_all()
    doc = status(tmp_path)
    assert doc["metrics"]["exit_codes"] == [0]
    assert doc["llm-stub"]["exit_codes"] == [-signal.SIGTERM]


def test_nothing_restarts_after_the_world_finished_and_a_late_failure_is_named(tmp_path: Path) -> None:
    lines: list[str] = []
    run = launcher(tmp_path, lines)
    run.start_command("world", exits(0, after_s=0.2), {})
    run.start_command("board", exits(1, after_s=0.8), {})
    try:
        assert run.run(timeout_s=30) == 0  # the world said done: the exports are complete
    finally:
        run.stop_all()
    assert status(tmp_path)["board"]["restarts"] == 0
    assert any(line.startswith("board exited with code 1 after world exited 0;") for line in lines), lines


def test_a_stopped_world_ends_the_run_with_exit_3(tmp_path: Path) -> None:
    run = launcher(tmp_path)
    run.start_command("world", exits(3, after_s=0.2), {})
    run.start_command("robot-r1", exits(3, after_s=0.4), {})
    try:
        assert run.run(timeout_s=30) == 3
    finally:
        run.stop_all()
    assert status(tmp_path)["world"]["restarts"] == 0


def test_the_deadline_names_what_still_runs(tmp_path: Path) -> None:
    run = launcher(tmp_path)
    world = run.start_command("world", exits(0, after_s=60), {})
    run.start_command("robot-r1", exits(0, after_s=60), {})
    try:
        with pytest.raises(LaunchFailed) as failure:
            run.run(timeout_s=0.5)
    finally:
        run.stop_all()
    message = str(failure.value)
    assert message.startswith("run not finished after 0 s (its deadline; --run-timeout sets it)")
    assert f"still running: world (pid {world.popen.pid}), robot-r1 (pid " in message
    assert "world log: running" in message


def test_participants_that_do_not_exit_after_the_world_are_named_and_stopped(tmp_path: Path) -> None:
    lines: list[str] = []
    run = launcher(tmp_path, lines)
    run.finish_grace_s = 0.5
    run.start_command("world", exits(0), {})
    run.start_command("metrics", exits(0, after_s=60), {})
    try:
        assert run.run(timeout_s=30) == 0
    finally:
        run.stop_all()
    assert "metrics still running 0 s after world exited 0: stopped" in lines
    assert status(tmp_path)["metrics"]["exit_codes"] == [-signal.SIGTERM]


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_sigterm_and_sighup_stop_everything_at_once(tmp_path: Path, signum: int, code: int) -> None:
    run = launcher(tmp_path, run_id="t-run")
    world = run.start_command("world", exits(0, after_s=60), {})
    run.on_signal(signum)
    try:
        with pytest.raises(RunInterrupted) as interrupted:
            run.run(timeout_s=30)
    finally:
        run.stop_all()
    assert interrupted.value.exit_code == code
    assert world.popen.poll() is not None


def test_children_carry_the_run_id(tmp_path: Path) -> None:
    run = launcher(tmp_path, run_id="t-run")
    child = run.start_command("world", py("import os; print(os.environ['CROSSLLM_RUN_ID'])"), {})
    child.popen.wait(10)
    run.stop_all()
    assert (tmp_path / "logs" / "world.log").read_text().strip() == "t-run"


def test_a_first_sigint_asks_the_world_to_stop_and_a_second_stops_now(tmp_path: Path) -> None:
    notes: list[str] = []
    run = launcher(tmp_path, notes, run_id="t-run")
    run.start_command("world", exits(0, after_s=60), {})
    run.on_signal(signal.SIGINT)
    run._handle_signals()  # the loop's first pass
    assert notes == ["stopping at the next round commit; Ctrl-C again to stop now"]
    run.on_signal(signal.SIGINT)
    try:
        with pytest.raises(RunInterrupted) as interrupted:
            run.run(timeout_s=30)
    finally:
        run.stop_all()
    assert interrupted.value.exit_code == 130


def test_a_users_robot_slot_variables_do_not_reach_the_services(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ROBOT_SLOT / ROBOT_SLOTS in the launcher's own environment (left from `crossllm serve robot`,
    say) would pin every robot it starts: the launcher sets them per service, or not at all."""
    monkeypatch.setenv("ROBOT_SLOTS", "0,1,2")
    monkeypatch.setenv("ROBOT_SLOT", "1")
    monkeypatch.setenv("CROSSLLM_KEEP", "yes")  # everything else is passed on
    names = "('ROBOT_SLOT', 'ROBOT_SLOTS', 'CROSSLLM_KEEP')"
    show = f"import os; print('env', *(os.environ.get(k) for k in {names}))"
    run = launcher(tmp_path)
    run.start_command("world", py(show), {})
    run.start_command("metrics", py(show), {"ROBOT_SLOTS": "4,5"})
    try:
        assert run.run(timeout_s=30) == 0
    finally:
        run.stop_all()
    assert "env None None yes" in (tmp_path / "logs" / "world.log").read_text()
    assert "env None 4,5 yes" in (tmp_path / "logs" / "metrics.log").read_text()


def test_the_same_start_up_failure_twice_is_not_retried(tmp_path: Path) -> None:
    """A service that fails the same way at every start (a corrupt file, say) stops the run after its
    second start, naming the error and the log, instead of being retried to its limit."""
    notes: list[str] = []
    run = launcher(tmp_path, notes)
    run.start_command("world", exits(0, after_s=30), {})
    crash = (
        "import logging; logging.basicConfig(); raise ValueError('r1/round-0002.ckpt is not a checkpoint')"
    )
    robot = run.start_command("robot-r1", py(crash), {})
    started = time.monotonic()
    try:
        with pytest.raises(LaunchFailed) as failure:
            run.run(timeout_s=30)
    finally:
        run.stop_all()
    assert time.monotonic() - started < 10
    assert str(failure.value) == (
        "robot-r1 failed the same way at two starts in a row (code 1: ValueError: r1/round-0002.ckpt "
        f"is not a checkpoint); not restarted again (log: {robot.log_path})"
    )
    assert status(tmp_path)["robot-r1"]["restarts"] == 1
    assert notes == ["robot-r1 exited with code 1: restart 1/3 in 0.1 s"]
