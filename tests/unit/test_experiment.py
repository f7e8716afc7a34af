"""End-to-end runs of every configuration, checked against the paper's rules from the exports alone.

Motion, rewards, epsilon, UCB choices and credits, the LLM schedule and the metrics are re-derived
from the written files by the independent oracle (tests/oracle, which imports none of the project's
rules), so a wrong rule is caught rather than reproduced; the other tests check columns and cases.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from services.run_dir import EXPORT_FILES, write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.exports import LLM_CALL_COLUMNS, RECORD_COLUMNS, TICK_COLUMNS
from shared.llm.stub import StubFaults
from shared.llm.writers import StubPolicyWriter
from shared.policy.schema import POLICY_FIELDS, policy_from_dict
from tests.oracle import check_run

ROUNDS = 7
MAX_TICKS = 300


def _run(tmp: Path, name: str, seed: int = 3, faults: str = "", run_id: str = "t", **over: Any) -> Path:
    overrides = [("rounds", ROUNDS), ("max_ticks", MAX_TICKS), ("seed", seed), *over.items()]
    cfg = resolve_config(name, overrides=overrides)
    writer = StubPolicyWriter(seed=seed, faults=StubFaults.parse(faults) if faults else StubFaults())
    out = tmp / f"{name}-{run_id}-{seed}-{faults}"
    write_run(out, run_experiment(cfg, writer, run_id))
    return out


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("runs")
    return {name: _run(tmp, name) for name in ("C1", "C2", "C3", "C4")}


def _policies(records: list[dict[str, str]]) -> dict[tuple[str, int], Any]:
    return {
        (r["robot_id"], int(r["round"])): policy_from_dict({f: r[f] for f in POLICY_FIELDS}) for r in records
    }


@pytest.mark.parametrize("name", ["C1", "C2", "C3", "C4"])
def test_exports_carry_every_column_and_the_llm_schedule(runs: dict[str, Path], name: str) -> None:
    out = runs[name]
    records, ticks, calls = (
        _csv(out / "records.csv"),
        _csv(out / "ticks.csv"),
        _jsonl(out / "llm_calls.jsonl"),
    )
    assert tuple(records[0]) == RECORD_COLUMNS
    assert tuple(ticks[0]) == TICK_COLUMNS
    assert all(list(c) == [name for name in LLM_CALL_COLUMNS if name != "tick"] for c in calls)
    # one record per robot-round, N = 3
    assert sorted((r["robot_id"], int(r["round"])) for r in records) == sorted(
        (rid, k) for rid in ("r1", "r2", "r3") for k in range(1, ROUNDS + 1)
    )
    # exactly K calls per robot: one init for round 1, one refinement producing rounds 2..K
    for rid in ("r1", "r2", "r3"):
        mine = [c for c in calls if c["robot_id"] == rid]
        assert [(c["stage"], c["round"]) for c in mine] == [("init", 1)] + [
            ("refine", k) for k in range(2, ROUNDS + 1)
        ]
        assert all(c["mode"] == "" for c in mine if c["stage"] == "init")
    config = json.loads((out / "config.json").read_text())
    assert config["config"] == name and config["rounds"] == ROUNDS and config["max_ticks"] == MAX_TICKS
    assert config["goal"] == [10, -5] and config["world"] == {
        "min": -50,
        "max": 50,
        "topology": "box",
        "obstacles": [],
    }
    assert [s["robot_id"] for s in config["roster"]] == ["r1", "r2", "r3"]


@pytest.mark.parametrize("name", ["C1", "C2", "C3", "C4"])
def test_every_row_and_metric_rederived_by_the_independent_oracle(runs: dict[str, Path], name: str) -> None:
    """Motion and tick accounting, rewards and epsilon, UCB credits and choices, the LLM schedule
    and the summary, each re-derived from SPEC by tests/oracle (which imports none of the code it
    checks) from this run's exports."""
    verdict = check_run(runs[name])
    assert not verdict.problems, verdict.text()
    assert verdict.checked["tick rows"] > 0 and verdict.checked["records"] > 0, verdict.checked


def test_c3_executes_the_regional_rule_and_has_no_learner(runs: dict[str, Path]) -> None:
    ticks, records = _csv(runs["C3"] / "ticks.csv"), _csv(runs["C3"] / "records.csv")
    assert all(t["action"] == t["llm_action"] for t in ticks)
    assert all(t["reward"] == "" and t["epsilon"] == "" for t in ticks)
    assert all(r[c] == "" for r in records for c in ("episode_reward", "epsilon_end", "mean_loss"))


def test_c1_carries_no_ucb_arms(runs: dict[str, Path]) -> None:
    records, calls = _csv(runs["C1"] / "records.csv"), _jsonl(runs["C1"] / "llm_calls.jsonl")
    assert all(r["ucb_arm"] == "" and r["next_arm"] == "" and r["ucb_credit"] == "" for r in records)
    assert all(c["mode"] == "" for c in calls)
    transcripts = _jsonl(runs["C1"] / "llm_transcripts.jsonl")
    refine = [t for t in transcripts if t["stage"] == "refine"]
    assert refine and all('"board":null' in t["messages"][-1]["content"] for t in refine)


def test_same_seed_gives_byte_identical_exports(tmp_path: Path) -> None:
    a, b = _run(tmp_path / "a", "C4"), _run(tmp_path / "b", "C4")
    for name in EXPORT_FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    c = _run(tmp_path / "c", "C4", run_id="other")
    assert (a / "ticks.csv").read_text().replace("\nt,", "\nother,") == (c / "ticks.csv").read_text()
    d = _run(tmp_path / "d", "C4", seed=4)
    assert (a / "ticks.csv").read_bytes() != (d / "ticks.csv").read_bytes()


def test_faulty_llm_replies_fall_back_and_are_counted(tmp_path: Path) -> None:
    out = _run(tmp_path, "C4", faults="garbage=0.3,python_dict=0.2,out_of_range=0.2,missing_fields=0.2")
    calls, records = _jsonl(out / "llm_calls.jsonl"), _csv(out / "records.csv")
    assert any(c["fallback"] == "previous" for c in calls) or any(c["fallback"] == "default" for c in calls)
    assert any(c["clamped"] for c in calls) and any(c["defaulted"] for c in calls)
    by_round = {(c["robot_id"], c["round"]): c for c in calls}
    for rec in records:
        call = by_round[(rec["robot_id"], int(rec["round"]))]
        expected = {"none": "llm", "default": "fallback_default", "previous": "fallback_previous"}[
            call["fallback"]
        ]
        assert rec["policy_source"] == expected
        assert call["parsed"] == (call["fallback"] == "none")
    # a refinement that fell back keeps the previous round's policy
    recs = {(r["robot_id"], int(r["round"])): r for r in records}
    for c in calls:
        if c["fallback"] == "previous":
            now, before = recs[(c["robot_id"], c["round"])], recs[(c["robot_id"], c["round"] - 1)]
            assert all(now[f] == before[f] for f in POLICY_FIELDS)


def test_torus_and_more_robots_run(tmp_path: Path) -> None:
    models = ["Phi-4", "Phi-4", "some-other-model", "Llama-3.1-70B-Instruct"]
    roster = [{"robot_id": f"a{i}", "start": [-40 + 10 * i, 40], "model": m} for i, m in enumerate(models)]
    out = _run(tmp_path, "C4", roster=roster, **{"world.topology": "torus"})
    records = _csv(out / "records.csv")
    assert len(records) == 4 * ROUNDS
    assert {r["model"] for r in records} == {"Phi-4", "some-other-model", "Llama-3.1-70B-Instruct"}
