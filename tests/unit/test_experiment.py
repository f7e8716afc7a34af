"""End-to-end runs of every configuration, checked against the paper's rules from the exports alone.

Each test re-derives motion, rewards, UCB choices and metrics from the written files by hand and
compares them with what the run recorded.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

from crossllm.services.run_dir import EXPORT_FILES, write_run
from crossllm.shared.config import resolve_config
from crossllm.shared.control.rewards import c4_reward, progress_reward
from crossllm.shared.experiment import run_experiment
from crossllm.shared.exports import LLM_CALL_FIELDS, RECORD_COLUMNS, TICK_COLUMNS
from crossllm.shared.llm.stub import StubFaults
from crossllm.shared.llm.writers import StubPolicyWriter
from crossllm.shared.metrics.summary import RoundOutcome, summarize
from crossllm.shared.policy.schema import POLICY_FIELDS, Action, policy_from_dict, regional_action
from crossllm.shared.robot.ucb import ARMS, Arm, UcbState, ucb_credit
from crossllm.shared.world.geometry import Pose, WorldSpec, action_motion, execute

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
    assert all(set(LLM_CALL_FIELDS) <= set(c) for c in calls)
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
    assert config["goal"] == [10, -5] and config["world"] == {"min": -50, "max": 50, "topology": "box"}
    assert [s["robot_id"] for s in config["roster"]] == ["r1", "r2", "r3"]


@pytest.mark.parametrize("name", ["C1", "C2", "C3", "C4"])
def test_motion_and_tick_accounting_rederived_from_ticks(runs: dict[str, Path], name: str) -> None:
    out = runs[name]
    records, ticks = _csv(out / "records.csv"), _csv(out / "ticks.csv")
    policies = _policies(records)
    world = WorldSpec()
    per_round: dict[tuple[str, int], list[dict[str, str]]] = defaultdict(list)
    for row in ticks:
        key = (row["robot_id"], int(row["round"]))
        per_round[key].append(row)
        policy = policies[key]
        pose = Pose(float(row["x"]), float(row["y"]), float(row["heading"]))
        motion = action_motion(Action(row["action"]), policy, float(row["angle_error"]))
        after = execute(world, pose, motion)
        assert (after.x, after.y, after.heading) == (
            float(row["x_next"]),
            float(row["y_next"]),
            float(row["heading_next"]),
        )
        assert (motion.turn_deg, motion.forward) == (float(row["turn_deg"]), float(row["forward"]))
        assert (
            row["llm_action"]
            == regional_action(policy, float(row["distance"]), float(row["angle_error"])).value
        )
        assert row["timeout_next"] == ("1" if int(row["tick"]) + 1 >= MAX_TICKS else "0")
    for rec in records:
        rows = per_round[(rec["robot_id"], int(rec["round"]))]
        assert [int(r["tick"]) for r in rows] == list(range(len(rows)))  # one action per tick
        last = rows[-1]
        if rec["success"] == "1":
            assert last["on_goal_next"] == "1" and int(rec["finish_tick"]) == int(last["tick"]) + 1
        else:
            assert int(rec["finish_tick"]) == MAX_TICKS and last["timeout_next"] == "1"
        assert all(r["on_goal_next"] == "0" for r in rows[:-1])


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


@pytest.mark.parametrize("name", ["C1", "C2", "C4"])
def test_rewards_and_epsilon_rederived(runs: dict[str, Path], name: str) -> None:
    out = runs[name]
    records, ticks = _csv(out / "records.csv"), _csv(out / "ticks.csv")
    policies = _policies(records)
    episode: dict[tuple[str, int], float] = defaultdict(float)
    last_eps: dict[str, float] = {}
    for row in ticks:
        key = (row["robot_id"], int(row["round"]))
        args = (
            float(row["distance"]),
            float(row["distance_next"]),
            row["on_goal_next"] == "1",
            row["timeout_next"] == "1",
        )
        if name == "C4":
            r = c4_reward(policies[key], Action(row["action"]), args[0], float(row["angle_error"]), args[1],
                          float(row["angle_error_next"]), args[2], args[3])  # fmt: skip
        else:
            r = progress_reward(*args)
        assert float(row["reward"]) == r
        episode[key] += r
        eps = float(row["epsilon"])
        assert eps <= last_eps.get(row["robot_id"], 1.0)  # epsilon never grows
        last_eps[row["robot_id"]] = eps
    for rec in records:
        assert float(rec["episode_reward"]) == pytest.approx(
            episode[(rec["robot_id"], int(rec["round"]))], abs=1e-9
        )
    first = [t for t in ticks if t["round"] == "1" and t["tick"] == "0"]
    assert all(float(t["epsilon"]) == 1.0 for t in first)


@pytest.mark.parametrize("name", ["C2", "C3", "C4"])
def test_ucb_credit_and_choices_rederived(runs: dict[str, Path], name: str) -> None:
    records = _csv(runs[name] / "records.csv")
    calls = _jsonl(runs[name] / "llm_calls.jsonl")
    for rid in ("r1", "r2", "r3"):
        mine = sorted((r for r in records if r["robot_id"] == rid), key=lambda r: int(r["round"]))
        ucb = UcbState()
        for rec in mine:
            k = int(rec["round"])
            assert rec["ucb_arm"] == ("" if k == 1 else mine[k - 2]["next_arm"])
            if k == 1:
                assert rec["ucb_credit"] == ""
            else:
                credit = ucb_credit(rec["success"] == "1", int(rec["finish_tick"]), int(rec["lower_bound"]))
                assert float(rec["ucb_credit"]) == credit
                ucb.credit(Arm(rec["ucb_arm"]), credit)
            assert rec["next_arm"] == ucb.select().value
        # the first five advices are the untried arms in the fixed order
        assert [r["ucb_arm"] for r in mine[1:6]] == [a.value for a in ARMS]
        modes = [c["mode"] for c in calls if c["robot_id"] == rid and c["stage"] == "refine"]
        assert modes == [r["next_arm"] for r in mine[:-1]]


@pytest.mark.parametrize("name", ["C1", "C4"])
def test_summary_rederived_from_records(runs: dict[str, Path], name: str) -> None:
    records = _csv(runs[name] / "records.csv")
    outcomes = [
        RoundOutcome(
            r["robot_id"], int(r["round"]), r["success"] == "1", int(r["finish_tick"]), int(r["lower_bound"])
        )
        for r in records
    ]
    expected = summarize(outcomes, ROUNDS, MAX_TICKS, ["r1", "r2", "r3"])
    doc = json.loads((runs[name] / "summary.json").read_text())
    assert doc["configurations"][name] == json.loads(json.dumps(expected))


@pytest.mark.slow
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


@pytest.mark.slow
def test_torus_and_more_robots_run(tmp_path: Path) -> None:
    models = ["Phi-4", "Phi-4", "some-other-model", "Llama-3.1-70B-Instruct"]
    roster = [{"robot_id": f"a{i}", "start": [-40 + 10 * i, 40], "model": m} for i, m in enumerate(models)]
    out = _run(tmp_path, "C4", roster=roster, **{"world.topology": "torus"})
    records = _csv(out / "records.csv")
    assert len(records) == 4 * ROUNDS
    assert {r["model"] for r in records} == {"Phi-4", "some-other-model", "Llama-3.1-70B-Instruct"}
