"""The envs and the project's own rollout give the same trajectory for the same actions.

The project's rollout is `shared.experiment.run_experiment` (its `run_rollout` tick loop,
its robots' controllers and the stub LLM writing a policy per robot and round). Its ticks.csv rows
are replayed action by action into `parallel_env` and `GoalNavEnv` with the same configuration and
each round's policies (from records.csv); every position, heading, tick, reward and terminal flag
must be equal, float for float.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import pytest

from contracts import messages as m
from crossllm.envs import GoalNavEnv, parallel_env
from shared.config import ExperimentConfig, resolve_config
from shared.experiment import RunResult, run_experiment
from shared.llm.writers import StubPolicyWriter
from shared.policy.schema import POLICY_FIELDS, Action

EDGE_ROBOT = {"robot_id": "edge", "start": [50.0, 0.0], "model": "Phi-4", "heading": 90.0}
SCENARIOS: dict[str, tuple[str, list[tuple[str, Any]]]] = {
    # the rule controller over the paper's three robots: arrivals, per-round LLM policies
    "C3-paper": ("C3", [("max_ticks", 120), ("rounds", 3)]),
    # C4's exploring Double DQN on a small torus: every action, wrapping, arrivals
    "C4-torus": (
        "C4",
        [
            ("max_ticks", 60),
            ("rounds", 3),
            ("world", {"min": -10, "max": 10, "topology": "torus"}),
            ("goal", [2, 1]),
            (
                "roster",
                [
                    {"robot_id": "a", "start": [6.0, 4.0], "model": "Phi-4"},
                    {"robot_id": "b", "start": [-9.0, -9.5], "model": "Phi-4", "heading": 45.0},
                ],
            ),
        ],
    ),
    # C4 in the paper's box with a robot pushed against the east edge: timeouts, the edge rule
    "C4-box-timeouts": (
        "C4",
        [
            ("max_ticks", 40),
            ("rounds", 2),
            ("roster", [EDGE_ROBOT, {"robot_id": "r1", "start": [49.0, 40.0], "model": "Phi-4"}]),
        ],
    ),
    # C1: the vanilla DQN's progress reward and the 5-wide state
    "C1-progress": ("C1", [("max_ticks", 50), ("rounds", 2)]),
}

COVERS = {"C3-paper": {True}, "C4-torus": {True}, "C4-box-timeouts": {False}, "C1-progress": {True, False}}
"""The outcomes (success True / timeout False) each scenario's rollout is known to produce."""


def _run(name: str) -> tuple[ExperimentConfig, RunResult]:
    preset, overrides = SCENARIOS[name]
    cfg = resolve_config(preset, overrides=overrides)
    return cfg, run_experiment(cfg, StubPolicyWriter(cfg.seed), f"envs-{name}")


def _round_policies(result: RunResult, k: int) -> dict[str, dict[str, Any]]:
    return {
        row.robot_id: {f: getattr(row, f) for f in POLICY_FIELDS} for row in result.records if row.round == k
    }


def _ticks_by_round(result: RunResult) -> dict[int, dict[int, list[m.TickRow]]]:
    out: dict[int, dict[int, list[m.TickRow]]] = defaultdict(lambda: defaultdict(list))
    for row in result.ticks:
        out[row.round][row.tick].append(row)
    return out


def _check_row(row: m.TickRow, info: dict[str, Any], reward: float, term: bool, trunc: bool) -> None:
    where = f"{row.robot_id} round {row.round} tick {row.tick}"
    assert (info["x"], info["y"], info["heading"]) == (row.x_next, row.y_next, row.heading_next), where
    assert info["tick"] == row.tick + 1, where
    assert (info["distance"], info["angle_error"]) == (row.distance_next, row.angle_error_next), where
    assert (info["turn_deg"], info["forward"]) == (row.turn_deg, row.forward), where
    if row.reward is not None:  # C3 has no learner, so no reward column
        assert reward == row.reward, where
    assert term == row.on_goal_next, where
    assert trunc == (row.timeout_next and not row.on_goal_next), where


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_parallel_env_replays_the_projects_rollout(name: str) -> None:
    cfg, result = _run(name)
    env = parallel_env(cfg)
    ticks = _ticks_by_round(result)
    assert result.ticks, "the scenario executed no action"
    outcomes_seen = set()
    for k in range(1, cfg.rounds + 1):
        _, infos = env.reset(options={"policy": _round_policies(result, k)})
        rows_of = ticks[k]
        for t in range(max(rows_of) + 1):
            rows = {row.robot_id: row for row in rows_of[t]}
            assert set(rows) == set(env.agents), f"round {k} tick {t}: live robots differ"
            for rid, row in rows.items():  # the pose the robot acted from
                assert (infos[rid]["x"], infos[rid]["y"], infos[rid]["heading"]) == (
                    row.x,
                    row.y,
                    row.heading,
                )
            actions = {rid: Action(row.action).position for rid, row in rows.items()}
            _, rewards, terms, truncs, step_infos = env.step(actions)
            for rid, row in rows.items():
                _check_row(row, step_infos[rid], rewards[rid], terms[rid], truncs[rid])
            infos = {**infos, **step_infos}
        assert env.agents == [], f"round {k}: the env has live robots after the rollout ended"
        for rec in (r for r in result.records if r.round == k):
            info = infos[rec.robot_id]
            assert (info["success"], info["finish_tick"]) == (rec.success, rec.finish_tick)
            outcomes_seen.add(rec.success)
    assert outcomes_seen == COVERS[name], f"{name} was meant to cover outcomes {COVERS[name]}"


@pytest.mark.parametrize("name", ["C4-torus", "C4-box-timeouts"])
def test_gym_env_replays_each_robot_of_the_projects_rollout(name: str) -> None:
    cfg, result = _run(name)
    for slot in cfg.robots:
        env = GoalNavEnv(cfg, robot=slot.robot_id)
        for k in range(1, cfg.rounds + 1):
            env.reset(options={"policy": _round_policies(result, k)[slot.robot_id]})
            rows = [r for r in result.ticks if r.robot_id == slot.robot_id and r.round == k]
            for row in rows:
                _, reward, term, trunc, info = env.step(Action(row.action).position)
                _check_row(row, info, float(reward), term, trunc)
            assert term or trunc


def test_the_edge_robot_was_held_by_the_box_edge() -> None:
    """The box-timeouts scenario really exercises the edge rule (else its replay proves little)."""
    _, result = _run("C4-box-timeouts")
    held = [r for r in result.ticks if r.robot_id == "edge" and r.forward > 0 and r.x_next == r.x == 50.0]
    assert held, "no FORWARD of the edge robot was stopped at the east edge"
