"""Supervision of real runs: no orphan on any exit path of `crossllm run` (SIGKILL, SIGTERM, SIGHUP,
Ctrl-C twice), a killed service restarted, exit 2 final, `crossllm stop` and `--resume` errors.

Real processes over real Zenoh on loopback; every wait is bounded. The stop-and-resume and the
robot-recovery tests also exercise the services' side of issue 8 (the world's stop queryable,
restore points, robots rolling back to checkpoints).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from crossllm.launch.launcher import Launcher
from crossllm.launch.processes import LaunchFailed
from crossllm.launch.stop import ask_world_to_stop
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import REPO, log_has, pids_of_run, run_cli, services, wait_for

RunIds = Callable[[str], str]
NO_ORPHAN_S = 30.0  # after SIGKILL of the launcher, every process of the run is gone within this
# (PR_SET_PDEATHSIG acts at once, ~10 ms here; without it they would stay: the bound only needs to be finite)


@pytest.fixture
def router(zenoh_router: str) -> str:
    return zenoh_router


# ---------------------------------------------------------------- helpers


@contextmanager
def crossllm_run(out: Path, run_id: str, endpoint: str, *args: str) -> Iterator[subprocess.Popen[str]]:
    """`crossllm run` (distributed, stub LLM) in its own session, output in out/../<run id>.err;
    killed on the way out if the test left it running."""
    err = out.parent / f"{run_id}.err"
    argv = [sys.executable, "-m", "crossllm", "run", "--llm", "stub", "--out", str(out), "--run-id", run_id,
            "--endpoint", endpoint, "--no-report", "--quiet", *args]  # fmt: skip
    with err.open("w") as stderr:
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=stderr, text=True,
                                start_new_session=True)  # fmt: skip
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(30)


def stderr_of(out: Path, run_id: str) -> str:
    return (out.parent / f"{run_id}.err").read_text(errors="replace")


def wait_until_running(proc: subprocess.Popen[str], out: Path, round_: int = 1) -> None:
    """Until the world started round `round_` (every service is up and joined)."""
    started = log_has(out / "logs" / "world.log", f"round {round_} starts")
    wait_for(lambda: started() or proc.poll() is not None, 180, f"round {round_} of the run")
    assert proc.poll() is None, f"crossllm run exited early with {proc.returncode}"


# ---------------------------------------------------------------- no orphans


def test_sigkill_of_crossllm_run_kills_every_service_and_its_own_router(
    tmp_path: Path, unique_run_id: RunIds
) -> None:
    """SIGKILL skips every cleanup: PR_SET_PDEATHSIG must take the services (and the router this
    launcher started on a fresh port) down with it."""
    run_id = unique_run_id("sigkill")
    endpoint = "tcp/127.0.0.1:0"  # the launcher starts a router of its own, on a port it binds
    out = tmp_path / "run"
    with crossllm_run(out, run_id, endpoint, "--rounds", "20", "--max-ticks", "400") as proc:
        wait_until_running(proc, out)
        started = services(out)
        assert {"router", "llm-stub", "board", "metrics", "world", "robot-r1"} <= set(started)
        pids = {int(str(s["pid"])) for s in started.values()}
        assert set(pids) <= set(pids_of_run(run_id))
        proc.send_signal(signal.SIGKILL)
        took = wait_for(lambda: not pids_of_run(run_id), NO_ORPHAN_S, "every process of the run gone")
    print(f"no process of the run left {took:.2f} s after SIGKILL of crossllm run")


@pytest.mark.parametrize(
    ("signum", "code"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)], ids=["SIGTERM", "SIGHUP"]
)
def test_sigterm_and_sighup_stop_every_service(
    tmp_path: Path, router: str, unique_run_id: RunIds, signum: int, code: int
) -> None:
    run_id = unique_run_id(signal.Signals(signum).name.lower())
    out = tmp_path / "run"
    with crossllm_run(out, run_id, router, "--rounds", "20", "--max-ticks", "400") as proc:
        wait_until_running(proc, out)
        sent = time.monotonic()
        proc.send_signal(signum)
        assert proc.wait(30) == code
    print(f"crossllm run exited {code} {time.monotonic() - sent:.2f} s after {signal.Signals(signum).name}")
    assert not pids_of_run(run_id)
    assert f"interrupted by {signal.Signals(signum).name}: every service was stopped" in stderr_of(
        out, run_id
    )


def test_ctrl_c_asks_for_a_stop_at_the_commit_and_twice_stops_now(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("ctrl-c")
    out = tmp_path / "run"
    with crossllm_run(out, run_id, router, "--rounds", "20", "--max-ticks", "1000") as proc:
        wait_until_running(proc, out)
        proc.send_signal(signal.SIGINT)
        message = "stopping at the next round commit; Ctrl-C again to stop now"
        wait_for(lambda: message in stderr_of(out, run_id), 10, "the first Ctrl-C's message")
        assert proc.poll() is None  # a first Ctrl-C stops nothing at once
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 130
    assert not pids_of_run(run_id)


def test_a_child_dies_with_its_parent_even_when_the_parent_is_sigkilled(tmp_path: Path) -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c", "import os, subprocess, sys, time\n"
         "from crossllm.launch import spawn\n"
         "child = spawn(['sleep', '60'], os.environ, subprocess.DEVNULL)\n"
         "print(child.pid, flush=True)\n"
         "time.sleep(60)\n"],
        cwd=REPO, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert Path(f"/proc/{child}").exists()
        parent.kill()
        parent.wait(10)

        def gone() -> bool:
            try:
                return Path(f"/proc/{child}/stat").read_text().split()[2] == "Z"  # a zombie is dead
            except OSError:
                return True

        # without PR_SET_PDEATHSIG the child would live on: any bound tells the two apart
        took = wait_for(gone, 30, "the child of the SIGKILLed parent gone")
    finally:
        parent.kill()
    print(f"the child was gone {took:.3f} s after its parent's SIGKILL")


# ---------------------------------------------------------------- restarts


def test_a_killed_llm_stub_is_restarted_and_the_run_finishes(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    """The stub is stateless and the robots' HTTP clients retry: supervision alone recovers it."""
    run_id = unique_run_id("stub-kill")
    out = tmp_path / "run"
    with crossllm_run(out, run_id, router, "--rounds", "3", "--max-ticks", "200") as proc:
        wait_until_running(proc, out)
        stub = int(str(services(out)["llm-stub"]["pid"]))
        os.kill(stub, signal.SIGKILL)
        assert proc.wait(240) == 0, stderr_of(out, run_id)
    calls = [json.loads(line) for line in (out / "llm_calls.jsonl").read_text().splitlines()]
    fell_back = [c for c in calls if c["http_status"] != 200]
    print(f"{len(fell_back)} of {len(calls)} LLM calls fell back while the stub restarted")
    record = services(out)["llm-stub"]
    assert record["restarts"] == 1 and record["exit_codes"][0] == -9, record  # then: stopped at the end
    assert record["pid"] != stub
    assert (
        "--- crossllm: restart 1/5 of llm-stub, which exited with code -9 (SIGKILL) ---"
        in (out / "logs" / "llm-stub.log").read_text()
    )
    err = stderr_of(out, run_id)
    assert "llm-stub exited with code -9 (SIGKILL): restart 1/5 in 0.5 s" in err
    assert len((out / "records.csv").read_text().splitlines()) == 1 + 3 * 3
    assert not pids_of_run(run_id)


def test_a_service_exiting_2_is_not_restarted(tmp_path: Path, router: str, unique_run_id: RunIds) -> None:
    run_id = unique_run_id("exit2")
    launcher = Launcher(tmp_path, router, run_id=run_id)
    env = {"ZENOH_CONNECT": router, "CROSSLLM_CONFIG_FILE": str(tmp_path / "missing.toml")}
    launcher.start("world", ["world"], env)
    try:
        with pytest.raises(LaunchFailed) as failure:
            launcher.run(timeout_s=60)
    finally:
        launcher.stop_all()
    assert str(failure.value).startswith(
        "world exited with code 2 (bad arguments or configuration; not restarted)"
    )
    assert "missing.toml: cannot read it" in str(failure.value)
    assert services(tmp_path)["world"]["restarts"] == 0


# ---------------------------------------------------------------- crossllm stop and --resume


def test_stop_request_without_a_world_gives_up_at_its_timeout(router: str, unique_run_id: RunIds) -> None:
    started = time.monotonic()
    reply = asyncio.run(ask_world_to_stop([router], unique_run_id("nobody"), "test", "", timeout_s=2.0))
    took = time.monotonic() - started
    assert reply is None
    assert took >= 1.9  # it waited its whole timeout for a world that never answered ...
    assert took < 2.0 + 30  # ... and then gave up (the bound is loose: a loaded machine is slow)


def test_crossllm_stop_without_a_world_exits_1_naming_the_key(router: str, unique_run_id: RunIds) -> None:
    run_id = unique_run_id("nobody")
    result = run_cli("stop", "--run-id", run_id, "--connect", router, "--timeout", "2", timeout=60)
    assert result.returncode == 1, result.stderr
    assert f"no world answered crossllm/@v1/{run_id}/world/stop within 2 s (via {router})" in result.stderr


def test_crossllm_stop_rejects_a_bad_run_id() -> None:
    result = run_cli("stop", "--run-id", "a/b", "--timeout", "1", timeout=60)
    assert result.returncode == 2 and "run id 'a/b'" in result.stderr, result.stderr


def test_resume_errors_are_usage_errors(tmp_path: Path) -> None:
    result = run_cli("run", "--resume", str(tmp_path), timeout=60)
    assert result.returncode == 2
    assert f"--resume {tmp_path}: no run.json there" in result.stderr
    result = run_cli("run", "--resume", str(tmp_path), "--rounds", "3", "--set", "seed=1", timeout=60)
    assert result.returncode == 2
    assert "--resume takes the run id, configuration and directory from" in result.stderr
    assert "drop --rounds, --set" in result.stderr


# ---------------------------------------------------------------- stop, resume, recovery


def test_stop_then_resume_gives_the_uninterrupted_runs_exports(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("resume")
    out = tmp_path / "run"
    rounds, ticks, seed = 20, 1000, 3
    with crossllm_run(out, run_id, router, "--rounds", str(rounds), "--max-ticks", str(ticks),
                      "--seed", str(seed)) as proc:  # fmt: skip
        wait_until_running(proc, out, round_=2)
        args = ["--run-id", run_id, "--connect", router, "--timeout", "10", "--run-dir", str(out)]  # its key
        stop = run_cli("stop", *args, timeout=60)
        assert stop.returncode == 0, stop.stderr
        assert f"run {run_id} stops after the next round commit" in stop.stdout
        assert proc.wait(120) == 3, stderr_of(out, run_id)
    resume_hint = f"run {run_id} stopped at a round commit; resume with: crossllm run --resume {out}"
    assert resume_hint in stderr_of(out, run_id)
    assert not pids_of_run(run_id)
    committed = len((out / "logs" / "world.log").read_text().split(" committed"))
    assert 1 < committed <= rounds, "stopped mid-run"
    resumed = run_cli("run", "--resume", str(out), "--endpoint", router, "--no-report", timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming run {run_id} in {out}" in resumed.stderr
    assert len(json.loads((out / "run.json").read_text())["resumed"]) == 1
    cfg = resolve_config("C4", overrides=[("rounds", rounds), ("max_ticks", ticks), ("seed", seed)])
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv"):
        assert (out / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    again = run_cli("run", "--resume", str(out), "--endpoint", router, timeout=60)
    assert again.returncode == 2 and "already finished" in again.stderr, again.stderr


def test_one_ctrl_c_stops_the_run_at_the_next_commit(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("ctrl-c-once")
    out = tmp_path / "run"
    with crossllm_run(out, run_id, router, "--rounds", "30", "--max-ticks", "1000") as proc:
        wait_until_running(proc, out)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(120) == 3, stderr_of(out, run_id)
    err = stderr_of(out, run_id)
    assert "stopping at the next round commit; Ctrl-C again to stop now" in err
    assert f"run {run_id} stops after the next round commit" in err  # the world's answer
    assert f"resume with: crossllm run --resume {out}" in err
    assert {s["exit_codes"][-1] for n, s in services(out).items() if n not in ("router", "llm-stub")} == {3}
    assert not pids_of_run(run_id)
