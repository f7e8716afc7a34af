"""Real processes over real Zenoh on loopback (multicast scouting off, explicit endpoints).

A router started as its own process, then the launcher's topology: stub LLM over HTTP, board,
metrics, world and one robot process per slot. Every test is bounded in time.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from crossllm.launch import launch_distributed
from services.run_dir import write_run
from shared.config import generated_roster, resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import pids_with_env
from tests.oracle import check_run

RunIds = Callable[[str], str]


def router_endpoint(run_dir: Path) -> str:
    """The router run.json records for the run (here the one the test passed)."""
    return str(json.loads((run_dir / "run.json").read_text())["endpoint"])


@pytest.fixture
def router(zenoh_router: str) -> str:
    """The session's router process (tests/conftest.py)."""
    return zenoh_router


def test_distributed_run_equals_in_process_record_for_record(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("dist-eq")
    cfg = resolve_config("C4", overrides=[("rounds", 4), ("max_ticks", 400), ("seed", 5)])
    launch_distributed(cfg, run_id, tmp_path / "dist", router, timeout_s=240)
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv", "summary.json", "config.json"):
        assert (tmp_path / "dist" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    verdict = check_run(tmp_path / "dist")  # equal bytes from one bug twice would pass the above
    assert not verdict.problems, verdict.text()
    calls = [json.loads(line) for line in (tmp_path / "dist" / "llm_calls.jsonl").read_text().splitlines()]
    assert len(calls) == 3 * 4 and all(c["http_status"] == 200 for c in calls)  # went over HTTP
    assert list((tmp_path / "dist" / "checkpoints" / run_id / "r1").glob("round-0004.ckpt"))
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
    # the hot path was taken (services/bus/hot.py `Inline`), not only its fallbacks
    logs = tmp_path / "dist" / "logs"
    inline, worker = _counts(r"lock-step: (\d+) robot samples handled on the network thread, (\d+)",
                             logs / "world.log")  # fmt: skip
    assert inline > 10 * worker, (inline, worker)
    for rid in ("r1", "r2", "r3"):
        strides, rides = _counts(rf"{rid}: (\d+) Steps handled on the network thread in (\d+) rides",
                                 logs / f"robot-{rid}.log")  # fmt: skip
        assert rides >= 4 and strides > 10 * rides, (rid, strides, rides)  # one ride a round at least


def _counts(pattern: str, log: Path) -> tuple[int, int]:
    found = re.search(pattern, log.read_text())
    assert found is not None, f"{log.name} has no line matching {pattern!r}"
    return int(found.group(1)), int(found.group(2))


def test_the_same_run_twice_into_one_directory_replaces_the_first(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    """`make run` twice: the second run must not count the first run's stored rows as its own."""
    run_id = unique_run_id("twice")  # the same run id both times, as `make run` uses
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("max_ticks", 200), ("seed", 3)])
    out = tmp_path / "run"
    first = launch_distributed(cfg, run_id, out, router, timeout_s=240)
    records = (out / "records.csv").read_bytes()
    ticks = (out / "ticks.csv").read_bytes()
    (out / "checkpoints" / "stale.ckpt").write_bytes(b"from an earlier run")
    notices: list[str] = []
    second = launch_distributed(cfg, run_id, out, router, timeout_s=240, notify=notices.append)
    assert second == first
    assert (out / "records.csv").read_bytes() == records and (out / "ticks.csv").read_bytes() == ticks
    assert not (out / "checkpoints" / "stale.ckpt").exists()
    notice, router = notices  # what was replaced, then the run's router (given: the test's own)
    assert router == f"Zenoh router {router_endpoint(out)} (follow the run: crossllm watch --run-dir {out})"
    assert notice.startswith(f"{out} held a finished run: replaced (")
    assert "metrics.sqlite" in notice and "summary.json" in notice and "checkpoints" in notice
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")


def test_eight_robots_as_processes(tmp_path: Path, router: str, unique_run_id: RunIds) -> None:
    roster = [slot.model_dump(mode="json") for slot in generated_roster(8)]
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("max_ticks", 300), ("roster", roster)])
    summary = launch_distributed(cfg, unique_run_id("eight"), tmp_path, router, timeout_s=300)
    assert summary["records"] == 16
    records = (tmp_path / "records.csv").read_text().splitlines()
    assert len(records) == 1 + 16
    assert {line.split(",")[3] for line in records[1:]} == {f"r{i}" for i in range(1, 9)}


SUBSCRIBER = """
import json, sys, threading, time, zenoh
run_id, endpoint = sys.argv[1], sys.argv[2]
conf = zenoh.Config.from_json5(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                           "scouting": {"multicast": {"enabled": False}}}))
session = zenoh.open(conf)
seen, done = {}, threading.Event()
def on_sample(sample):
    kind = "/".join(str(sample.key_expr).split("/")[3:5])
    seen[kind] = seen.get(kind, 0) + 1
    if kind == "metrics/done":
        done.set()
sub = session.declare_subscriber(f"crossllm/@v1/{run_id}/**", on_sample)
print("subscribed", flush=True)
done.wait(180)
sub.undeclare()
session.close()
print(json.dumps(seen), flush=True)
"""


def test_a_plain_zenoh_client_in_another_process_sees_live_telemetry(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("live")
    proc = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, run_id, router], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "subscribed"
        cfg = resolve_config("C3", overrides=[("rounds", 3), ("max_ticks", 300)])
        launch_distributed(cfg, run_id, tmp_path, router, timeout_s=240)
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    seen = json.loads(out.strip().splitlines()[-1])
    assert seen["telemetry/progress"] >= 3  # 10 Hz while running plus one per round end; droppable
    assert seen["world/round_end"] == 3 and seen["metrics/done"] == 1
    assert seen["robot/r1"] > 10  # steps and actions of the lock-step protocol


def _llm_calls_without_latency(path: Path) -> list[dict[str, object]]:
    calls = [json.loads(line) for line in path.read_text().splitlines()]
    for call in calls:
        call.pop("latency_ms")
    return calls


def _kill_in_round_2(world_log: Path, run_id: str, env: str, killed: list[int]) -> threading.Thread:
    """A thread that kill -9s the run's processes with `env` (e.g. ROBOT_SLOT=1) as round 2 starts.
    Their pids are found while round 1 runs, so the kill follows the world's "round 2 starts"
    within one poll (20 ms), well inside the round (~0.5 s) even on a loaded machine."""

    def kill() -> None:
        deadline = time.monotonic() + 120
        pids: list[int] = []
        while time.monotonic() < deadline:
            if not pids:
                pids = pids_with_env(f"CROSSLLM_RUN_ID={run_id}", env)
            elif world_log.exists() and "round 2 starts" in world_log.read_text():
                for pid in pids:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=kill, daemon=True)
    thread.start()
    return thread


def test_a_robot_killed_mid_round_is_restarted_and_the_run_ends_with_the_same_records(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    """kill -9 of a robot in round 2: the launcher restarts it, it restores its checkpoint of the
    round's start, the world replays its round; the exports equal an uninterrupted run's."""
    run_id = unique_run_id("killed")
    cfg = resolve_config("C4", overrides=[("rounds", 4), ("max_ticks", 300), ("seed", 2)])
    killed: list[int] = []
    killer = _kill_in_round_2(tmp_path / "dist" / "logs" / "world.log", run_id, "ROBOT_SLOT=1", killed)
    launch_distributed(cfg, run_id, tmp_path / "dist", router, timeout_s=240)
    killer.join(10)
    assert killed, "the robot process was not found"
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv"):
        assert (tmp_path / "dist" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    verdict = check_run(tmp_path / "dist")
    assert not verdict.problems, verdict.text()
    dist_calls = _llm_calls_without_latency(tmp_path / "dist" / "llm_calls.jsonl")
    inproc_calls = _llm_calls_without_latency(tmp_path / "inproc" / "llm_calls.jsonl")
    for call in (*dist_calls, *inproc_calls):  # the stub over HTTP vs the in-process stub
        call.pop("http_status")
    assert dist_calls == inproc_calls
    world_log = (tmp_path / "dist" / "logs" / "world.log").read_text()
    assert "robot/r2 disappeared" in world_log and "replaying" in world_log
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")  # nothing of the run is left running


# ---------------------------------------------------------------- several robots in one process


def test_robots_grouped_in_processes_equal_the_in_process_run(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    """`--robots-per-process 2` with five robots: three robot processes (r1+r2, r3+r4, r5), each on
    one Zenoh session; the exports equal the in-process run's byte for byte."""
    run_id = unique_run_id("grouped")
    roster = [slot.model_dump(mode="json") for slot in generated_roster(5)]
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 300), ("seed", 4), ("roster", roster)])
    launch_distributed(cfg, run_id, tmp_path / "dist", router, timeout_s=300, robots_per_process=2)
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv", "summary.json"):
        assert (tmp_path / "dist" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    status = json.loads((tmp_path / "dist" / "logs" / "services.json").read_text())
    robots = sorted(name for name in status if name.startswith("robot"))
    assert robots == ["robots-r1-r2", "robots-r3-r4", "robots-r5"]
    log = (tmp_path / "dist" / "logs" / "robots-r1-r2.log").read_text()
    assert "robot r1 (slot 0" in log and "robot r2 (slot 1" in log
    assert "handled on the network thread" not in log  # robots sharing a loop never park it
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")


def test_a_killed_process_of_two_robots_restarts_both_and_the_exports_stay_the_same(
    tmp_path: Path, router: str, unique_run_id: RunIds
) -> None:
    """kill -9 of the process that runs r1 and r2, in round 2: both robots come back from their
    checkpoints in the restarted process and the run ends with the uninterrupted run's exports."""
    run_id = unique_run_id("grouped-kill")
    cfg = resolve_config("C4", overrides=[("rounds", 4), ("max_ticks", 300), ("seed", 2)])
    killed: list[int] = []
    killer = _kill_in_round_2(tmp_path / "dist" / "logs" / "world.log", run_id, "ROBOT_SLOTS=0,1", killed)
    launch_distributed(cfg, run_id, tmp_path / "dist", router, timeout_s=240, robots_per_process=2)
    killer.join(10)
    assert killed, "the process of r1 and r2 was not found"
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv"):
        assert (tmp_path / "dist" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    status = json.loads((tmp_path / "dist" / "logs" / "services.json").read_text())
    assert status["robots-r1-r2"]["restarts"] == 1 and status["robots-r3"]["restarts"] == 0
    world_log = (tmp_path / "dist" / "logs" / "world.log").read_text()
    assert "robot/r1 disappeared" in world_log and "robot/r2 disappeared" in world_log
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
