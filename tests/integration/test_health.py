"""Reliability at the edges, as a user meets it with `crossllm run`: a hung service is restarted, and
a full disk is a clear, resumable stop.

Real processes over real Zenoh on loopback (stub LLM); every wait is bounded. The disk tests mount a
small tmpfs (root only; they skip otherwise, which CROSSLLM_NO_SKIPS=1 turns into a failure) and
always unmount it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from crossllm.launch.health import space_needed
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import REPO, log_has, pids_of_run, services, wait_for

RunIds = Callable[[str], str]
needs_root = pytest.mark.skipif(
    os.geteuid() != 0, reason="mounting a small tmpfs to fill needs root (CI here runs as root)"
)


@pytest.fixture
def router(zenoh_router: str) -> str:
    return zenoh_router


@contextmanager
def crossllm_run(err: Path, endpoint: str, *args: str) -> Iterator[subprocess.Popen[str]]:
    """`crossllm run ARGS` (distributed; a fresh run with the stub LLM) in its own session, stderr
    into `err`; killed on the way out if the test left it running."""
    llm = [] if "--resume" in args else ["--llm", "stub"]
    argv = [sys.executable, "-m", "crossllm", "run", *llm, "--endpoint", endpoint, "--no-report", "--quiet",
            *args]  # fmt: skip
    with err.open("w") as stderr:
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=stderr, text=True,
                                start_new_session=True)  # fmt: skip
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(30)


def calls_without_latency(path: Path) -> list[dict[str, object]]:
    calls = [json.loads(line) for line in path.read_text().splitlines()]
    for call in calls:
        call.pop("latency_ms")
        call.pop("http_status", None)  # the stub over HTTP vs the in-process stub
    return calls


def assert_exports_equal_an_uninterrupted_run(
    out: Path, reference: Path, run_id: str, **overrides: int
) -> None:
    cfg = resolve_config("C4", overrides=list(overrides.items()))
    write_run(reference, run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert calls_without_latency(out / "llm_calls.jsonl") == calls_without_latency(
        reference / "llm_calls.jsonl"
    )


# ---------------------------------------------------------------- a hung service


def test_a_robot_stopped_past_the_vanish_timeout_is_killed_and_restarted(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    """SIGSTOP of one robot for 12 s (the nemesis' hold: past the Zenoh lease) is survived without a
    restart; SIGSTOP of another for 75 s (the world gives a vanished robot 60 s) stops its heartbeat,
    the supervisor kills it after its 20 s deadline and restarts it, the robot comes back from its
    checkpoint, and the run ends 0 with the uninterrupted run's exports; nothing else restarts."""
    run_id = unique_run_id("hung")
    out = tmp_path / "run"
    err = tmp_path / "run.err"
    rounds, ticks, seed = 4, 300, 2
    world_log = out / "logs" / "world.log"
    with crossllm_run(err, router, "--out", str(out), "--run-id", run_id, "--rounds", str(rounds),
                      "--max-ticks", str(ticks), "--seed", str(seed)) as proc:  # fmt: skip
        wait_for(lambda: log_has(world_log, "round 2 starts")() or proc.poll() is not None, 180, "round 2")
        assert proc.poll() is None, err.read_text()
        brief = int(services(out)["robot-r1"]["pid"])
        os.kill(brief, signal.SIGSTOP)
        time.sleep(12.0)
        os.kill(brief, signal.SIGCONT)
        wait_for(lambda: log_has(world_log, "round 3 starts")() or proc.poll() is not None, 120, "round 3")
        assert proc.poll() is None, err.read_text()
        robot = int(services(out)["robot-r2"]["pid"])
        os.kill(robot, signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            took = wait_for(lambda: services(out)["robot-r2"]["restarts"] == 1, 60, "robot-r2 restarted")
            assert proc.wait(240) == 0, err.read_text()
        finally:
            with contextlib.suppress(ProcessLookupError):  # killed by the supervisor, normally
                os.kill(robot, signal.SIGCONT)
        assert time.monotonic() - stopped < 75  # the run did not wait for the 75 s to pass
    print(f"the stopped robot was restarted {took:.1f} s after its SIGSTOP")
    assert 18 <= took < 40  # 20 s of silence, counted from its last beat (up to a second before the stop)
    status = services(out)
    assert status["robot-r1"]["pid"] == brief  # the 12 s SIGSTOP: the same process, never restarted
    assert status["robot-r2"]["restarts"] == 1 and status["robot-r2"]["hangs"] == 1
    assert status["robot-r2"]["exit_codes"][0] == -signal.SIGKILL
    assert {name: s["restarts"] for name, s in status.items() if name != "robot-r2"} == dict.fromkeys(
        set(status) - {"robot-r2"}, 0
    )
    text = err.read_text()
    assert (
        "crossllm: robot-r2 was hung (no heartbeat for 2" in text
        and "s) and killed: restart 1/5 in 0.5 s" in text
    )
    assert "which was hung (no heartbeat for" in (out / "logs" / "robot-r2.log").read_text()
    assert_exports_equal_an_uninterrupted_run(out, tmp_path / "ref", run_id, rounds=rounds, max_ticks=ticks,
                                              seed=seed)  # fmt: skip
    assert not pids_of_run(run_id)


def test_a_stopped_stub_llm_is_restarted_and_the_run_finishes(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    """The stub LLM beats from its event loop like the participants do: SIGSTOPped for good, it is
    killed and restarted, and the robots' HTTP clients reach the new one on the same port."""
    run_id = unique_run_id("hung-stub")
    out = tmp_path / "run"
    err = tmp_path / "run.err"
    with crossllm_run(err, router, "--out", str(out), "--run-id", run_id, "--rounds", "4",
                      "--max-ticks", "300") as proc:  # fmt: skip
        world_log = out / "logs" / "world.log"
        wait_for(lambda: log_has(world_log, "round 2 starts")() or proc.poll() is not None, 180, "round 2")
        assert proc.poll() is None, err.read_text()
        stub = int(services(out)["llm-stub"]["pid"])
        os.kill(stub, signal.SIGSTOP)
        try:
            took = wait_for(lambda: services(out)["llm-stub"]["restarts"] == 1, 60, "llm-stub restarted")
            assert proc.wait(240) == 0, err.read_text()
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(stub, signal.SIGCONT)
    print(f"the stopped stub was restarted {took:.1f} s after its SIGSTOP")
    status = services(out)
    assert status["llm-stub"]["hangs"] == 1 and status["llm-stub"]["exit_codes"][0] == -signal.SIGKILL
    assert all(s["restarts"] == 0 for name, s in status.items() if name != "llm-stub"), status
    assert len((out / "records.csv").read_text().splitlines()) == 1 + 4 * 3
    assert not pids_of_run(run_id)


# ---------------------------------------------------------------- a full disk


@contextmanager
def small_filesystem(where: Path, size_mb: int) -> Iterator[Path]:
    """A tmpfs of `size_mb` MB mounted at `where` for as long as the context lasts."""
    where.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)], check=True)
    try:
        yield where
    finally:
        if subprocess.run(["umount", str(where)], check=False).returncode != 0:
            subprocess.run(["umount", "-l", str(where)], check=False)  # busy: detached, freed when unused


def fill(folder: Path) -> Path:
    """A ballast file that takes every free byte of `folder`'s filesystem."""
    ballast = folder / "ballast"
    with ballast.open("wb", buffering=0) as f:
        size = 0
        for chunk in (1 << 20, 4096):  # MBs while they fit, then pages (bounded: the filesystem is)
            with contextlib.suppress(OSError):
                while size < (1 << 30):
                    os.posix_fallocate(f.fileno(), size, chunk)
                    size += chunk
    assert shutil.disk_usage(folder).free < (1 << 20)
    return ballast


@needs_root
def test_a_full_disk_stops_the_run_at_its_last_commit_and_resume_finishes_it(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("full")
    rounds, ticks, seed = 10, 300, 4
    cfg = resolve_config("C4", overrides=[("rounds", rounds), ("max_ticks", ticks), ("seed", seed)])
    size_mb = int(space_needed(cfg) / 1e6) + 16
    with small_filesystem(tmp_path / "small", size_mb) as small:
        out = small / "run"
        err = tmp_path / "run.err"
        with crossllm_run(err, router, "--out", str(out), "--run-id", run_id, "--rounds", str(rounds),
                          "--max-ticks", str(ticks), "--seed", str(seed)) as proc:  # fmt: skip
            committed = log_has(out / "logs" / "world.log", "round 2 committed")
            wait_for(lambda: committed() or proc.poll() is not None, 180, "round 2 committed")
            assert proc.poll() is None, err.read_text()
            ballast = fill(small)
            filled = time.monotonic()
            code = proc.wait(120)
        took = time.monotonic() - filled
        text = err.read_text()
        print(f"crossllm run exited {code} {took:.1f} s after the disk was full; its stderr:\n{text}")
        assert code == 1, text
        full = f"crossllm: {out}'s filesystem is full (0 MB free): free space and resume with crossllm run "
        assert f"{full}--resume {out}" in text.splitlines()
        assert "Traceback" not in text
        assert not pids_of_run(run_id)
        world_log = (out / "logs" / "world.log").read_text(errors="replace")
        assert "round 10 committed" not in world_log  # stopped mid-run
        ballast.unlink()
        with crossllm_run(tmp_path / "resume.err", router, "--resume", str(out)) as resumed:
            assert resumed.wait(600) == 0, (tmp_path / "resume.err").read_text()
        assert_exports_equal_an_uninterrupted_run(
            out, tmp_path / "ref", run_id, rounds=rounds, max_ticks=ticks, seed=seed
        )
        assert not pids_of_run(run_id)


@needs_root
def test_a_folder_too_small_for_the_run_is_refused_before_anything_starts(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("small")
    with small_filesystem(tmp_path / "small", 4) as small:
        out = small / "run"
        err = tmp_path / "run.err"
        started = time.monotonic()
        with crossllm_run(err, router, "--out", str(out), "--run-id", run_id, "--rounds", "3") as proc:
            code = proc.wait(60)
        text = err.read_text()
        assert code == 1, text
        assert f"crossllm: {out}'s filesystem has 4 MB free and this run needs about " in text, text
        assert "MB: free space or choose another --out (nothing was started)" in text
        assert len(text.strip().splitlines()) == 1, text
        assert time.monotonic() - started < 30
        assert not (out / "run.json").exists() and not (out / "logs").exists()
        assert not pids_of_run(run_id)
