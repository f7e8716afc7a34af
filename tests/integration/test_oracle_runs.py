"""Real runs checked row by row and metric by metric against the independent oracle (tests/oracle).

In-process runs of C1-C4 (the paper's three robots plus one that starts against the box edge, so
`fd` at the edge is exercised), a torus run, a run with a faulty LLM, one under a token budget, the
per-tick-LLM baseline with a call cap, the RL-only baseline, UCB with a small c over 20 rounds,
`crossllm run --in-process` as a process, and one distributed C4 run over a real Zenoh router.
Each run's exports must agree with the oracle exactly where the rules are discrete and within 1e-9
where they are continuous; the report's Tables II-IV must show the oracle's numbers; and every
case the checks rely on (timeouts, blocked moves, wraps, fallbacks, refusals, the cap) must
actually occur, so no check is vacuous.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from crossllm.launch import launch_distributed
from crossllm.report import build_report
from services.run_dir import write_run
from shared.config import ExperimentConfig, resolve_config
from shared.experiment import run_experiment
from shared.llm.stub import StubFaults
from shared.llm.writers import StubPolicyWriter
from tests.helpers import pids_with_env, run_cli
from tests.oracle import Verdict, check_run, report_problems

RunIds = Callable[[str], str]

PAPER = [
    {"robot_id": "r1", "start": [49, 40], "model": "Llama-3.3-70B-Instruct"},
    {"robot_id": "r2", "start": [-29, 40], "model": "Phi-4"},
    {"robot_id": "r3", "start": [-29, -50], "model": "Llama-3.1-70B-Instruct"},
]
EDGE = {"robot_id": "edge", "start": [50.2, 0.0], "model": "Phi-4", "heading": 90.0}
"""Facing east, 0.3 from the box edge at 50.5: its first moves are blocked or cut short."""
WRAP = [
    {"robot_id": "w1", "start": [-45, 40], "model": "Phi-4"},
    {"robot_id": "w2", "start": [48, -45], "model": "Llama-3.3-70B-Instruct"},
]
"""On a torus the goal (10, -5) is nearer across the edge for both: they leave one side, enter the other."""
FAULTS = "garbage=0.3,python_dict=0.2,out_of_range=0.2,missing_fields=0.2"

CASES: dict[str, tuple[str, list[tuple[str, Any]], str]] = {
    # name: (preset, overrides, stub faults)
    "C1": ("C1", [("rounds", 7), ("max_ticks", 100), ("roster", [*PAPER, EDGE])], ""),
    "C2": ("C2", [("rounds", 7), ("max_ticks", 100), ("roster", [*PAPER, EDGE])], ""),
    "C3": ("C3", [("rounds", 7), ("max_ticks", 100), ("roster", [*PAPER, EDGE])], ""),
    "C4": ("C4", [("rounds", 7), ("max_ticks", 100), ("roster", [*PAPER, EDGE])], ""),
    "torus": ("C4", [("rounds", 3), ("max_ticks", 120), ("roster", WRAP), ("world.topology", "torus")], ""),
    "faults": ("C4", [("rounds", 6), ("max_ticks", 100)], FAULTS),
    "budget": ("C2", [("rounds", 5), ("max_ticks", 100), ("llm.token_budget", 6000)], ""),
    "per-tick": ("LLM-per-tick", [("rounds", 3), ("max_ticks", 60), ("llm.tick_call_cap", 40)], ""),
    "rl-only": ("RL-only", [("rounds", 3), ("max_ticks", 100)], ""),
    # a small c lets the credits, not only the counts, decide: 60 choices by score after the untried arms
    "ucb-c0.1": ("C3", [("rounds", 20), ("max_ticks", 100), ("roster", [*PAPER, EDGE]), ("ucb_c", 0.1)], ""),
}


def _config(name: str, seed: int = 3) -> tuple[ExperimentConfig, str]:
    preset, overrides, faults = CASES[name]
    return resolve_config(preset, overrides=[*overrides, ("seed", seed)]), faults


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Every in-process case, exported as `crossllm run` does (run_dir.write_run)."""
    tmp = tmp_path_factory.mktemp("oracle")
    out: dict[str, Path] = {}
    for name in CASES:
        cfg, faults = _config(name)
        writer = StubPolicyWriter(cfg.seed, StubFaults.parse(faults) if faults else StubFaults())
        out[name] = tmp / name
        write_run(out[name], run_experiment(cfg, writer, f"oracle-{name}"))
    return out


@pytest.fixture(scope="module")
def verdicts(runs: dict[str, Path]) -> dict[str, Verdict]:
    return {name: check_run(path) for name, path in runs.items()}


@pytest.mark.parametrize("name", list(CASES))
def test_every_row_and_metric_agrees_with_the_oracle(verdicts: dict[str, Verdict], name: str) -> None:
    verdict = verdicts[name]
    assert verdict.problems == [], verdict.text()
    checked = verdict.checked
    cfg, _ = _config(name)
    n = len(cfg.robots)
    assert checked["records"] == checked["robot-rounds"] == checked["policies"] == n * cfg.rounds
    assert checked["tick rows"] > 0 and checked["metrics"] == 14
    if cfg.controller in ("dqn", "double_dqn"):
        assert checked["rewards"] == checked["tick rows"]
    if cfg.ucb:
        assert checked["ucb choices"] == n * cfg.rounds
    if cfg.llm.backend != "none":
        assert checked["llm calls"] == n * cfg.rounds
    if cfg.controller == "llm_tick":
        assert checked["tick calls"] == checked["tick rows"]
    if cfg.llm.token_budget is not None:
        assert checked["budget boundaries"] == cfg.rounds


def test_the_cases_the_checks_rely_on_occur(runs: dict[str, Path]) -> None:
    """Without these the oracle would pass for lack of data: timeouts, arrivals, blocked and cut
    moves at the box edge, wraps on the torus, turns both ways, every action, fallbacks of both
    stages, budget refusals, capped tick calls, and UCB past its five untried arms."""
    ticks = {name: _csv(path / "ticks.csv") for name, path in runs.items()}
    records = {name: _csv(path / "records.csv") for name, path in runs.items()}
    calls = {name: _jsonl(path / "llm_calls.jsonl") for name, path in runs.items()}
    paper = [r for name in ("C1", "C2", "C3", "C4") for r in records[name]]
    assert any(r["success"] == "0" for r in paper) and any(r["success"] == "1" for r in paper)
    edge = [t for name in ("C1", "C2", "C3", "C4") for t in ticks[name] if t["robot_id"] == "edge"]
    moved = [t for t in edge if float(t["forward"]) > 0]
    blocked = [t for t in moved if (t["x"], t["y"]) == (t["x_next"], t["y_next"])]
    assert len(blocked) >= 5 and len(blocked) < len(moved)
    wraps = [t for t in ticks["torus"] if abs(float(t["x_next"]) - float(t["x"])) > 50]
    assert wraps, "no robot crossed the torus edge"
    turns = [float(t["turn_deg"]) for name in ("C1", "C4") for t in ticks[name]]
    assert min(turns) < 0 < max(turns)
    assert {t["action"] for t in ticks["C1"]} == {
        "FORWARD", "FORWARD_SMALL", "TURN_ONLY", "TURN_AND_FORWARD", "TURN_AND_FORWARD_SMALL"
    }  # fmt: skip
    fallbacks = {c["fallback"] for c in calls["faults"]}
    assert {"previous", "none"} <= fallbacks
    refused = [c for c in calls["budget"] if str(c["error"] or "").startswith("token budget exhausted")]
    assert refused and len(refused) < len(calls["budget"])
    capped = [c for c in calls["per-tick"] if c["error"] == "tick call cap reached"]
    assert capped and len(capped) < len(calls["per-tick"])
    ucb_rounds = [r for r in records["C4"] if r["round"] == "7"]
    assert all(r["ucb_arm"] for r in ucb_rounds)  # round 7's arm was chosen by score, not by order


def test_the_report_tables_show_the_oracle_metrics(
    runs: dict[str, Path], verdicts: dict[str, Verdict], tmp_path: Path
) -> None:
    names = ["C1", "C2", "C3", "C4"]
    paths = build_report([runs[n] for n in names], tmp_path / "report")
    markdown = paths.markdown.read_text(encoding="utf-8")
    assert report_problems(markdown, {n: verdicts[n].summary for n in names}) == []
    # and the check can fail: one wrong oracle value is reported
    wrong = {**verdicts["C4"].summary, "p90": verdicts["C4"].summary["p90"] + 1.0}
    (problem,) = report_problems(markdown, {"C4": wrong})
    assert problem.startswith("report.md P90 / C4:")


def _edit_csv(path: Path, line: int, column: str, value: str) -> None:
    rows = _csv(path)
    rows[line - 2][column] = value
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


def test_the_oracle_reports_a_doctored_cell(runs: dict[str, Path], tmp_path: Path) -> None:
    """Each export edited in one cell: the oracle names the file, the row and the column."""
    cases = [
        (
            "ticks.csv",
            3,
            "reward",
            "-0.04",
            "ticks.csv line 3 (r2 round 1 tick 0): reward = '-0.04', oracle (c4)",
        ),
        ("ticks.csv", 9, "heading_next", "12.5", "ticks.csv line 9 (edge round 1 tick 1): next pose"),
        ("ticks.csv", 4, "timeout_next", "1", "ticks.csv line 4 (r3 round 1 tick 0): timeout_next = 1"),
        (
            "records.csv",
            5,
            "finish_tick",
            "99",
            "records.csv edge round 1: success, finish_tick = 1, 99; ticks.csv gives ('1', '81')",
        ),
        ("records.csv", 9, "ucb_credit", "0.5", "records.csv edge round 2: ucb_credit = '0.5', oracle"),
        ("records.csv", 2, "lower_bound", "19", "records.csv r1 round 1: lower_bound = 19, oracle L = 20"),
    ]
    for file, line, column, value, expect in cases:
        copy = tmp_path / f"{file}-{line}-{column}"
        shutil.copytree(runs["C4"], copy)
        _edit_csv(copy / file, line, column, value)
        problems = check_run(copy).problems
        assert any(p.startswith(expect) for p in problems), (expect, problems[:5])
    copy = tmp_path / "summary"
    shutil.copytree(runs["C4"], copy)
    doc = json.loads((copy / "summary.json").read_text())
    doc["configurations"]["C4"]["round_median"][2] += 1
    (copy / "summary.json").write_text(json.dumps(doc))
    assert [p for p in check_run(copy).problems if p.startswith("summary.json: round_median")]


def test_crossllm_run_in_process_as_a_process(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    args = ["run", "--config", "C3", "--in-process", "--rounds", "4", "--max-ticks", "100", "--seed", "5"]
    done = run_cli(*args, "--out", str(out), "--run-id", "oracle-cli", "--no-report", "-q", timeout=180)
    assert done.returncode == 0, done.stderr
    verdict = check_run(out)
    assert verdict.problems == [] and verdict.checked["tick rows"] > 0, verdict.text()


def test_a_distributed_c4_run_agrees_with_the_oracle(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("oracle-dist")
    cfg = resolve_config(
        "C4", overrides=[("rounds", 4), ("max_ticks", 100), ("seed", 4), ("roster", [*PAPER, EDGE])]
    )
    launch_distributed(cfg, run_id, tmp_path / "dist", zenoh_router, timeout_s=300)
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
    verdict = check_run(tmp_path / "dist")
    assert verdict.problems == [], verdict.text()
    assert verdict.checked["tick rows"] > 0 and verdict.checked["ucb choices"] == 4 * 4
    assert verdict.checked["llm calls"] == 4 * 4
