"""Issue #21 as a user meets it, with real `python -m crossllm` processes over real Zenoh: one owner
per run directory (a second run or a `--resume` of a live run is refused at once, naming the
owner; a SIGKILLed owner's lock is taken over), a run meets only its own router by default (not
one listening on the shared port), `watch --run-dir` finds that router, and a bad argument is
refused before anything starts."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from crossllm.launch import Router
from services.bus.zenoh_bus import DEFAULT_ENDPOINT
from tests.helpers import REPO, pids_of_run, run_cli

RunIds = Callable[[str], str]
EXPORTS = ("records.csv", "ticks.csv", "summary.json", "config.json")


def _start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "crossllm", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def _wait_for(
    what: str, check: Callable[[], object], proc: subprocess.Popen[str], timeout_s: float = 90
) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert proc.poll() is None, f"the run exited ({proc.returncode}) before {what}: {proc.communicate()}"
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
        time.sleep(0.05)


def _owner(run_dir: Path) -> dict[str, object] | None:
    try:
        doc = json.loads((run_dir / ".lock").read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _recorded_endpoint(run_dir: Path) -> str | None:
    try:
        return json.loads((run_dir / "run.json").read_text()).get("endpoint")
    except (OSError, ValueError):
        return None


@contextmanager
def _shared_router() -> Iterator[str]:
    """A router on the shared default port (one of ours, or whoever's already listens there)."""
    with Router(DEFAULT_ENDPOINT) as router:
        yield router.endpoint


def test_a_live_run_owns_its_directory_and_meets_only_its_own_router(
    tmp_path: Path, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("owner")
    out = tmp_path / "run"
    shape = [
        "--config",
        "C3",
        "--rounds",
        "8",
        "--max-ticks",
        "200",
        "--seed",
        "11",
        "-q",
        "--no-report",
        "--set",
        "llm.stub_latency_ms=1000",
    ]  # 8 s of LLM calls at least: still going at the refusals
    with _shared_router() as shared:
        # someone else's watcher on the shared router: it must never see this run
        stranger = _start("watch", "--connect", shared, "--run-id", run_id)
        first = _start("run", *shape, "--out", str(out), "--run-id", run_id)
        try:
            _wait_for("a lock owner", lambda: _owner(out), first)
            _wait_for("the run's router in run.json", lambda: _recorded_endpoint(out), first)
            endpoint = str(_recorded_endpoint(out))
            assert endpoint.startswith("tcp/127.0.0.1:") and endpoint != shared
            owner = _owner(out)
            assert owner is not None and owner["pid"] == first.pid
            watcher = _start("watch", "--run-dir", str(out))

            intruder = unique_run_id("intruder")
            started = time.perf_counter()
            second = run_cli("run", *shape, "--out", str(out), "--run-id", intruder, timeout=60)
            refused_s = time.perf_counter() - started
            resumed = run_cli("run", "--resume", str(out), timeout=60)
            assert first.poll() is None, "the first run ended before the refusals: the test proves nothing"
            for refused in (second, resumed):
                assert refused.returncode == 2, refused.stderr
                assert f"{out} belongs to a run still going: pid {first.pid}, started {owner['started']}" in (
                    refused.stderr
                )
                assert "Traceback" not in refused.stderr
            assert not pids_of_run(intruder)  # nothing of the second run was started
            print(f"refusal of a second run into a live directory: {refused_s:.2f} s (fresh interpreter)")

            _, err_text = first.communicate(timeout=300)
            assert first.returncode == 0, err_text
            assert f"Zenoh router {endpoint}" in err_text and "held an unfinished run" not in err_text
            lines, _ = watcher.communicate(timeout=60)
            assert watcher.returncode == 0 and f"[{run_id}] exports written to {out}: 24/24" in lines, lines
        finally:
            for proc in (first, stranger):
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
        seen, _ = stranger.communicate(timeout=30)
        assert run_id not in seen, f"the shared router carried the run's traffic: {seen}"
    # the run's exports are its own: equal to a solo run of the same seed and run id
    solo = tmp_path / "solo"
    alone = run_cli("run", *shape, "--in-process", "--out", str(solo), "--run-id", run_id, timeout=300)
    assert alone.returncode == 0, alone.stderr
    for name in EXPORTS:
        assert (out / name).read_bytes() == (solo / name).read_bytes(), name
    assert not pids_of_run(run_id)


def test_a_stopped_then_killed_run_is_taken_over_by_its_resumption(
    tmp_path: Path, unique_run_id: RunIds
) -> None:
    """`crossllm stop --run-dir` finds the run's own router; each resumption gets a new one; a
    SIGKILLed owner leaves its lock file behind, and the next `--resume` takes it over."""
    run_id = unique_run_id("killed-owner")
    out = tmp_path / "run"
    shape = ["--config", "C3", "--rounds", "4", "--max-ticks", "200", "--seed", "4", "-q", "--no-report",
             "--set", "llm.stub_latency_ms=500"]  # fmt: skip
    first = _start("run", *shape, "--out", str(out), "--run-id", run_id)
    resumed: subprocess.Popen[str] | None = None
    try:
        _wait_for("the run's router in run.json", lambda: _recorded_endpoint(out), first)
        endpoints = [_recorded_endpoint(out)]
        deadline = time.monotonic() + 90
        while True:  # the world refuses a stop until it runs (joining, the first boundary)
            stop = run_cli("stop", "--run-dir", str(out), "--timeout", "10", timeout=90)
            if stop.returncode == 0 or "is not running" not in stop.stderr or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert stop.returncode == 0, stop.stderr
        first.communicate(timeout=120)
        assert first.returncode == 3  # stopped at a round commit, resumable

        resumed = _start("run", "--resume", str(out), "-q", "--no-report")
        _wait_for("the resumption's own router", lambda: _recorded_endpoint(out) not in endpoints, resumed)
        endpoints.append(_recorded_endpoint(out))
        owner = _owner(out)
        assert owner is not None and owner["pid"] == resumed.pid
        resumed.send_signal(signal.SIGKILL)
        resumed.communicate(timeout=30)
        deadline = time.monotonic() + 30  # its services die with it (PDEATHSIG)
        while pids_of_run(run_id) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not pids_of_run(run_id)
        assert _owner(out) == owner  # the stale lock file is still there, naming the dead owner

        again = run_cli("run", "--resume", str(out), "-q", "--no-report", timeout=300)
        assert again.returncode == 0, again.stderr
        taken = _owner(out)
        assert taken is not None and taken["pid"] not in (first.pid, resumed.pid)
        assert _recorded_endpoint(out) not in endpoints  # a third private router, recorded
        summary = json.loads((out / "summary.json").read_text())
        assert summary["configurations"]["C3"]["records"] == 4 * 3
    finally:
        for proc in (first, resumed):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=30)


def test_a_distributed_campaign_meets_only_its_own_router(tmp_path: Path, unique_run_id: RunIds) -> None:
    name = unique_run_id("camp")
    out = tmp_path / "camp"
    with _shared_router() as shared:
        stranger = _start("watch", "--connect", shared)  # every run on the shared router
        try:
            grid = ["--config", "C3", "--seeds", "0", "--rounds", "2", "--max-ticks", "100", "--name", name]
            done = run_cli("campaign", *grid, "--out", str(out), "--jobs", "1", "-q", timeout=300)
            assert done.returncode == 0, done.stderr
        finally:
            stranger.send_signal(signal.SIGINT)
        seen, _ = stranger.communicate(timeout=30)
    assert name not in seen, f"the shared router carried the campaign's traffic: {seen}"
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["mode"] == "distributed" and doc["endpoint"].startswith("tcp/127.0.0.1:")
    assert doc["endpoint"] not in (shared, "tcp/127.0.0.1:0")  # its own router, on the port it bound
    assert json.loads((out / "C3" / "s0" / "run.json").read_text())["endpoint"] == doc["endpoint"]


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--seed", "-1"], "seed: Input should be greater than or equal to 0"),
     (["--set", "beta=inf"], "beta: Input should be a finite number"),
     (["--endpoint", "tcp/127.0.0.1:99999"], "port 99999 is outside 0-65535"),
     (["--endpoint", "garbage"], "expected SCHEME/HOST:PORT")],
)  # fmt: skip
def test_a_bad_argument_starts_nothing(
    tmp_path: Path, unique_run_id: RunIds, args: list[str], message: str
) -> None:
    run_id = unique_run_id("refused")
    out = tmp_path / "run"
    started = time.perf_counter()
    refused = run_cli("run", "--rounds", "1", "--out", str(out), "--run-id", run_id, *args, timeout=60)
    print(f"refusal of {args}: {time.perf_counter() - started:.2f} s (fresh interpreter)")
    assert refused.returncode == 2 and message in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr
    assert not out.exists() and not pids_of_run(run_id)
