"""Evaluation rollouts as real processes over real Zenoh (issue #11 item 1), and from the CLI.

The launcher's topology (router, stub LLM over HTTP, board, metrics, world, one robot process per
slot) with `eval_every` > 0: evals.csv equals the in-process run's byte for byte, and records.csv
and ticks.csv equal those of the same run without evaluation.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path

from crossllm.launch import launch_distributed
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import pids_with_env
from tests.helpers import run_cli as crossllm
from tests.oracle import check_run

RunIds = Callable[[str], str]


def test_distributed_evaluation_equals_in_process_and_leaves_training_unchanged(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("dist-eval")
    overrides = [("rounds", 4), ("max_ticks", 300), ("seed", 5), ("eval_every", 2), ("eval_episodes", 2)]
    cfg = resolve_config("C4", overrides=overrides)
    launch_distributed(cfg, run_id, tmp_path / "dist", zenoh_router, timeout_s=300)
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    plain = cfg.model_copy(update={"eval_every": 0})
    write_run(tmp_path / "plain", run_experiment(plain, StubPolicyWriter(cfg.seed), run_id))
    dist, inproc = tmp_path / "dist", tmp_path / "inproc"
    for name in ("records.csv", "ticks.csv", "summary.json", "evals.csv"):
        assert (dist / name).read_bytes() == (inproc / name).read_bytes(), name
    for name in ("records.csv", "ticks.csv", "summary.json"):
        assert (dist / name).read_bytes() == (tmp_path / "plain" / name).read_bytes(), name
    with (dist / "evals.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["after_round"], r["episode"], r["robot_id"]) for r in rows] == [
        (str(k), str(e), rid) for k in (2, 4) for e in (1, 2) for rid in ("r1", "r2", "r3")
    ]
    assert {r["run_id"] for r in rows} == {run_id}
    verdict = check_run(dist)
    assert not verdict.problems, verdict.text()
    assert verdict.checked["eval episodes"] == 12
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")


def test_the_cli_set_eval_every_writes_evals_and_the_report_section(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["run", "--config", "C4", "--rounds", "5", "--max-ticks", "200", "--seed", "3", "--in-process",
            "-q", "--run-id", "cli-eval", "--out", str(out), "--set", "eval_every=5"]  # fmt: skip
    result = crossllm(*args)
    assert result.returncode == 0, result.stdout + result.stderr
    lines = (out / "evals.csv").read_text().splitlines()
    header = "run_id,config,seed,robot_id,after_round,episode,success,finish_tick,start_distance,lower_bound"
    assert lines[0] == header
    assert [line.split(",")[3:6] for line in lines[1:]] == [
        ["r1", "5", "1"],
        ["r2", "5", "1"],
        ["r3", "5", "1"],
    ]
    report = (out / "report" / "report.md").read_text()
    assert "### Table II on the evaluation episodes" in report
    assert (out / "report" / "fig_eval_vs_training.png").is_file()
    cfg = resolve_config("C4", overrides=[("rounds", 5), ("max_ticks", 200), ("seed", 3)])
    write_run(tmp_path / "plain", run_experiment(cfg, StubPolicyWriter(3), "cli-eval"))
    for name in ("records.csv", "ticks.csv"):
        assert (out / name).read_bytes() == (tmp_path / "plain" / name).read_bytes(), name
