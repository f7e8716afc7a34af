"""A lossy, late, noisy board (issue #11 item 3) as real processes over real Zenoh: the exports equal
an in-process run's byte for byte (board_views.jsonl and the prompts included), also when a robot
process is SIGKILLed mid-run and restarted from its checkpoint (its delayed board is recomputed
from the board service's history, nothing about it is stored)."""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Callable
from pathlib import Path

import pytest

from crossllm.launch import launch_distributed
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import pids_of_run
from tests.integration.test_supervision import crossllm_run, services, stderr_of, wait_until_running
from tests.oracle import check_run

RunIds = Callable[[str], str]
FILES = ("records.csv", "ticks.csv", "llm_calls.jsonl", "llm_transcripts.jsonl", "board_views.jsonl",
         "summary.json", "config.json")  # fmt: skip


def _same(a: Path, b: Path) -> None:
    for name in FILES:
        if name == "llm_calls.jsonl":  # distributed calls go over HTTP (status 200) and take wall time
            raw = [[json.loads(line) for line in (d / name).read_text().splitlines()] for d in (a, b)]
            assert all(c["http_status"] == 200 for c in raw[0]) and all(
                c["http_status"] is None for c in raw[1]
            )
            calls = [[{**c, "latency_ms": 0, "http_status": 0} for c in side] for side in raw]
            assert calls[0] == calls[1], name
            continue
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def _views(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "board_views.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("delay", [1, 0])
def test_lossy_board_distributed_equals_in_process(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds, delay: int
) -> None:
    run_id = unique_run_id(f"lossy{delay}")
    over = [("rounds", 4), ("max_ticks", 300), ("seed", 2), ("board_delivery.delay_rounds", delay)]
    cfg = resolve_config("C4-lossy-board", overrides=over)
    launch_distributed(cfg, run_id, tmp_path / "dist", zenoh_router, timeout_s=240)
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    _same(tmp_path / "dist", tmp_path / "inproc")
    views = _views(tmp_path / "dist")
    assert len(views) == 3 * 3  # N robots x (K - 1) boundaries
    assert [v["source_round"] for v in views[:3]] == ([None] * 3 if delay else [1] * 3)
    assert any(v["lost"] for v in views), "loss 0.3 over 9 views x 2 entries lost nothing"
    noisy = [
        t for v in views for rid, t in v["finish_ticks"].items() if rid != v["robot_id"] and t[0] != t[1]
    ]
    assert noisy, "tick noise sd 25 changed no received tick"
    # the prompts carry what was received: a lost robot is not on the prompt's board
    prompts = [
        json.loads(line) for line in (tmp_path / "dist" / "llm_transcripts.jsonl").read_text().splitlines()
    ]
    refine = [p for p in prompts if p["stage"] == "refine"]
    for view in views:
        (prompt,) = [
            p for p in refine if p["robot_id"] == view["robot_id"] and p["round"] == view["after_round"] + 1
        ]
        text = prompt["messages"][1]["content"]
        for lost in view["lost"]:
            assert f"- {lost} (" not in text
        if view["source_round"] is None:
            assert "Shared board after round" not in text
        else:
            assert f"Shared board after round {view['source_round']}:" in text
    verdict = check_run(tmp_path / "dist")
    assert not verdict.problems, verdict.text()
    assert verdict.checked["board views"] == len(views)
    assert not pids_of_run(run_id)


def test_a_robot_killed_mid_run_recomputes_its_late_board(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("lossy-kill")
    out = tmp_path / "run"
    rounds, ticks, seed = 5, 300, 4
    args = (
        "--config",
        "C4-lossy-board",
        "--rounds",
        str(rounds),
        "--max-ticks",
        str(ticks),
        "--seed",
        str(seed),
    )
    with crossllm_run(out, run_id, zenoh_router, *args) as proc:
        wait_until_running(proc, out, round_=3)
        robot = int(str(services(out)["robot-r2"]["pid"]))
        os.kill(robot, signal.SIGKILL)
        assert proc.wait(300) == 0, stderr_of(out, run_id)
    assert services(out)["robot-r2"]["restarts"] == 1
    cfg = resolve_config(
        "C4-lossy-board", overrides=[("rounds", rounds), ("max_ticks", ticks), ("seed", seed)]
    )
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv", "board_views.jsonl", "summary.json"):
        assert (out / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    assert not pids_of_run(run_id)
