"""Evaluation rollouts (issue #11 item 1): the schedule, the greedy action, the in-process phase,
evals.csv, the metrics store's idempotence, the oracle's check and the report's section.

Hand-computed values: with DEFAULT_POLICY (no LLM) the regional rule drives each of the paper's
starts straight at the goal (they face it, so e = 0 throughout): d0 = sqrt(39^2 + 45^2) =
59.548..., FORWARD 1.5 while d > d_near = 5 (37 steps: d = 59.548 - 55.5 = 4.048), then
FORWARD_SMALL 0.5 until the patch is the goal's: along the unit direction (0.655, 0.756) the
patch test |dy| < 0.5 needs d < 0.662, reached after 7 more steps (d = 0.548). 37 + 7 = 44 ticks;
L = ceil(59.548 / 3) = 20.
"""

from __future__ import annotations

import asyncio
import copy
import csv
import math
from pathlib import Path

import numpy as np
import pytest

from contracts import keys
from contracts import messages as m
from crossllm.launch.deadline import run_deadline_s
from crossllm.report import build_report
from services.bus.memory import MemoryBus, MemoryHub
from services.metrics import MetricsService, MetricsStore
from services.run_dir import write_run
from shared.config import ConfigError, ExperimentConfig, resolve_config
from shared.control.controllers import DqnController, RuleController
from shared.control.factory import make_controller
from shared.evaluation import (
    EVAL_COLUMNS,
    check_eval_config,
    eval_outcomes,
    eval_rollout,
    eval_rounds,
    evaluates_after,
    greedy_action,
)
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from shared.policy.schema import DEFAULT_POLICY, Action
from shared.robot.agent import start_pose
from shared.world.geometry import Pose
from shared.world.rollout import NOISE_TAG_EVAL, NOISE_TAG_TRAIN, Observation, Rollout
from tests.oracle import check_run

D0 = math.sqrt(39**2 + 45**2)


def _cfg(name: str = "C4", **factors: object) -> ExperimentConfig:
    base: dict[str, object] = {"rounds": 4, "max_ticks": 300, "seed": 5}
    return resolve_config(name, overrides=list({**base, **factors}.items()))


def _obs(d: float, e: float) -> Observation:
    return Observation("r1", 1, 0, Pose(0.0, 0.0, 0.0), d, e)


# -- the schedule ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("every", "rounds", "expected"),
    [
        (0, 30, []),
        (5, 30, [5, 10, 15, 20, 25, 30]),
        (5, 12, [5, 10]),
        (3, 3, [3]),
        (7, 5, []),
        (1, 3, [1, 2, 3]),
    ],
)
def test_evaluations_follow_every_eth_round_the_last_included_when_a_multiple(
    every: int, rounds: int, expected: list[int]
) -> None:
    cfg = _cfg(eval_every=every, rounds=rounds)
    assert eval_rounds(cfg) == expected
    assert [k for k in range(0, rounds + 2) if evaluates_after(cfg, k)] == expected


def test_the_per_tick_llm_controller_refuses_evaluation_naming_the_factors() -> None:
    plain = resolve_config("LLM-per-tick", overrides=[("eval_every", 0)])
    check_eval_config(plain)  # off: fine
    with pytest.raises(ConfigError, match=r"eval_every = 5.*'llm_tick'.*no LLM call"):
        resolve_config("LLM-per-tick", overrides=[("eval_every", 5)])  # the configuration refuses it
    cfg = plain.model_copy(update={"eval_every": 5})  # past validation: the runners guard it again
    with pytest.raises(ConfigError, match=r"eval_every = 5.*'llm_tick'.*no LLM call"):
        check_eval_config(cfg)
    with pytest.raises(ConfigError, match="llm_tick"):
        run_experiment(cfg, StubPolicyWriter(0), "x")


# -- the greedy action ----------------------------------------------------------------------------
def _dqn(cfg: ExperimentConfig) -> DqnController:
    controller = make_controller(cfg, np.random.default_rng(0))
    assert isinstance(controller, DqnController)
    return controller


def test_zero_weights_give_the_prior_action_with_beta_and_the_first_action_without() -> None:
    """Q = 0 everywhere: C4 (beta = 0.05) takes argmax beta p = the regional action; C1 (beta = 0)
    takes the lowest index of a tie, FORWARD."""
    fm = _obs(50.0, 30.0)  # d > 5, |e| > 10: far_misaligned -> TURN_AND_FORWARD
    na = _obs(3.0, 2.0)  # near_aligned -> FORWARD_SMALL
    c4, c1 = _dqn(_cfg("C4")), _dqn(_cfg("C1"))
    for controller in (c4, c1):
        controller.agent.learner._flat[:] = 0.0  # type: ignore[attr-defined]
    assert greedy_action(c4, DEFAULT_POLICY, fm) is Action.TURN_AND_FORWARD
    assert greedy_action(c4, DEFAULT_POLICY, na) is Action.FORWARD_SMALL
    assert greedy_action(c1, DEFAULT_POLICY, fm) is Action.FORWARD
    c4.agent.learner._online[-1][4] = 1.0  # type: ignore[attr-defined]  # output bias: Q(., a5) = 1 > beta
    assert greedy_action(c4, DEFAULT_POLICY, fm) is Action.TURN_AND_FORWARD_SMALL


def test_the_greedy_action_is_select_action_at_epsilon_zero_and_touches_nothing() -> None:
    cfg = _cfg("C4", rounds=2, max_ticks=200)
    controller = _dqn(cfg)
    rng = np.random.default_rng(1)
    for _ in range(300):  # some learning, so the network is not at its initial weights
        s = rng.random(15).astype(np.float32)
        controller.agent.observe(s, int(rng.integers(5)), float(rng.normal()), s, np.eye(5)[0], False)
    before = copy.deepcopy(controller.agent.state_dict())
    twin = copy.deepcopy(controller)
    twin.agent._epsilon = 0.0  # select_action then never explores (it still draws rng.random())
    for _ in range(200):
        d, e = float(rng.uniform(0, 80)), float(rng.uniform(-180, 180))
        want = twin.choose(DEFAULT_POLICY, _obs(d, e)).action
        assert greedy_action(controller, DEFAULT_POLICY, _obs(d, e)) is want
    after = controller.agent.state_dict()
    assert after["rng_state"] == before["rng_state"] and after["epsilon"] == before["epsilon"]
    assert after["updates"] == before["updates"] and len(controller.agent.replay) == len(twin.agent.replay)
    for a, b in zip(after["learner"]["online"], before["learner"]["online"], strict=True):
        assert np.array_equal(a, b)


def test_the_rule_controller_evaluates_with_the_regional_rule() -> None:
    assert greedy_action(RuleController(), DEFAULT_POLICY, _obs(50.0, -30.0)) is Action.TURN_AND_FORWARD
    assert greedy_action(RuleController(), DEFAULT_POLICY, _obs(50.0, 3.0)) is Action.FORWARD


# -- the in-process phase and evals.csv ----------------------------------------------------------
def test_default_policy_rule_episodes_take_the_hand_computed_44_ticks(tmp_path: Path) -> None:
    cfg = _cfg(
        "C3",
        rounds=3,
        max_ticks=100,
        eval_every=1,
        eval_episodes=2,
        ucb=False,
        board=False,
        llm={"backend": "none"},
    )
    write_run(tmp_path, run_experiment(cfg, StubPolicyWriter(0), "hand"))
    with (tmp_path / "evals.csv").open(newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames or ()) == EVAL_COLUMNS
        rows = list(reader)
    assert [(r["robot_id"], r["after_round"], r["episode"]) for r in rows] == [
        (rid, str(k), str(e)) for k in (1, 2, 3) for e in (1, 2) for rid in ("r1", "r2", "r3")
    ]
    assert {(r["success"], r["finish_tick"], r["lower_bound"]) for r in rows} == {("1", "44", "20")}
    assert {r["start_distance"] for r in rows} == {repr(D0)}  # SPEC 10: repr
    assert {(r["run_id"], r["config"], r["seed"]) for r in rows} == {("hand", "C3", "5")}
    verdict = check_run(tmp_path)
    assert not verdict.problems, verdict.text()
    assert verdict.checked["eval episodes re-derived"] == 18


def test_a_timeout_is_recorded_at_t_max(tmp_path: Path) -> None:
    cfg = _cfg(
        "C3", rounds=2, max_ticks=40, eval_every=2, ucb=False, board=False, llm={"backend": "none"}
    )  # 44 > 40 ticks
    rows = run_experiment(cfg, StubPolicyWriter(0), "to").evals
    assert [(r.after_round, r.success, r.finish_tick) for r in rows] == [(2, False, 40)] * 3


@pytest.mark.parametrize("name", ["C1", "C3", "C4"])
def test_evaluation_leaves_the_training_exports_byte_identical(tmp_path: Path, name: str) -> None:
    off, on = tmp_path / "off", tmp_path / "on"
    write_run(off, run_experiment(_cfg(name), StubPolicyWriter(5), "same"))
    result = run_experiment(_cfg(name, eval_every=2, eval_episodes=3), StubPolicyWriter(5), "same")
    write_run(on, result)
    for file in ("records.csv", "ticks.csv", "llm_calls.jsonl", "llm_transcripts.jsonl", "summary.json"):
        assert (on / file).read_bytes() == (off / file).read_bytes(), file
    assert not (off / "evals.csv").exists()
    lines = (on / "evals.csv").read_text().splitlines()
    assert len(lines) == 1 + 2 * 3 * 3  # after rounds 2 and 4, 3 episodes, 3 robots
    # an open world and a greedy controller: the episodes of one evaluation are the same
    by_point: dict[tuple[str, int], set[tuple[bool, int]]] = {}
    for r in result.evals:
        by_point.setdefault((r.robot_id, r.after_round), set()).add((r.success, r.finish_tick))
    assert all(len(v) == 1 for v in by_point.values())
    assert not check_run(on).problems
    write_run(on, run_experiment(_cfg(name), StubPolicyWriter(5), "same"))  # the same directory, no eval
    assert not (on / "evals.csv").exists()  # an earlier run's evals.csv is not left as this run's


def test_the_oracle_catches_a_wrong_evaluation_row(tmp_path: Path) -> None:
    cfg = _cfg("C3", rounds=2, max_ticks=100, eval_every=1, ucb=False, board=False, llm={"backend": "none"})
    write_run(tmp_path, run_experiment(cfg, StubPolicyWriter(0), "bad"))
    path = tmp_path / "evals.csv"
    text = path.read_text()
    path.write_text(text.replace(",1,1,44,", ",1,1,45,", 1))
    problems = check_run(tmp_path).problems
    assert any("the rule re-derived gives (True, 44)" in p for p in problems), problems
    path.write_text(text.replace(",20\n", ",19\n", 1))
    assert any("oracle L = 20" in p for p in check_run(tmp_path).problems)
    path.unlink()
    assert "evals.csv is missing (eval_every = 1)" in check_run(tmp_path).problems


# -- metrics: the store and the batch checks ------------------------------------------------------
def _batch(cfg: ExperimentConfig, k: int, tick: int = 44) -> m.EvalBatch:
    rows = [
        m.EvalRow(
            run_id="mx",
            config=cfg.config,
            seed=cfg.seed,
            robot_id=slot.robot_id,
            after_round=k,
            episode=e,
            success=True,
            finish_tick=tick,
            start_distance=D0,
            lower_bound=20,
        )
        for e in range(1, cfg.eval_episodes + 1)
        for slot in cfg.robots
    ]
    return m.EvalBatch(round=k, rows=rows)


def test_a_repeated_eval_batch_is_stored_once_and_a_different_one_is_a_conflict(tmp_path: Path) -> None:
    cfg = _cfg("C4", eval_every=2, eval_episodes=2)
    store = MetricsStore(tmp_path / "m.sqlite", "mx")
    assert not store.has_evals(2)
    assert store.add_evals(_batch(cfg, 2)) == "new"
    assert store.add_evals(_batch(cfg, 2)) == "same"
    assert store.add_evals(_batch(cfg, 2, tick=45)) == "conflict"
    assert store.has_evals(2) and not store.has_evals(4)
    evals = store.result(cfg, "mx").evals
    assert len(evals) == 6 and {r.finish_tick for r in evals} == {44}  # the first batch is kept
    first = evals[0].model_dump(exclude={"schema_version"})
    assert first == {"run_id": "mx", "config": "C4", "seed": 5, "robot_id": "r1", "after_round": 2,
                     "episode": 1, "success": True, "finish_tick": 44, "start_distance": D0,
                     "lower_bound": 20}  # fmt: skip
    store.close()


def test_metrics_commits_an_evaluated_round_only_with_its_evals_and_rejects_bad_batches(
    tmp_path: Path,
) -> None:
    cfg = _cfg("C4", eval_every=2, eval_episodes=2)

    async def scenario() -> tuple[list[str], dict[tuple[str, str], int], MetricsService]:
        service = MetricsService(MemoryBus(MemoryHub()), "mx", cfg, tmp_path)
        service.store = MetricsStore(tmp_path / "m.sqlite", "mx")
        service.committed = 1
        assert "world: evaluation episodes" in service._missing(2)
        assert "world: evaluation episodes" not in service._missing(3)  # no evaluation after round 3
        key = keys.world_evals("mx")
        await service._on_evals(key, _batch(cfg, 2))
        await service._on_evals(key, _batch(cfg, 2))  # a duplicate delivery: a no-op
        first = service._missing(2)
        wrong_round = _batch(cfg, 2).model_copy(update={"round": 1})
        short = m.EvalBatch(round=2, rows=_batch(cfg, 2).rows[:3])
        await service._on_evals(key, wrong_round)
        await service._on_evals(key, short)
        await service._on_evals(key, _batch(cfg, 4))  # round 4: past the next one to commit
        await service._on_evals(key, _batch(cfg, 2, tick=45))
        return first, dict(service.bus.stats.rejections.counts), service

    first, counts, service = asyncio.run(scenario())
    assert "world: evaluation episodes" not in first
    assert counts == {
        ("world/evals", "invalid"): 2,
        ("world/evals", "future"): 1,
        ("world/evals", "conflict"): 1,
    }
    assert service.store is not None and len(service.store.result(cfg, "mx").evals) == 6


# -- the report -------------------------------------------------------------------------------------
def test_the_report_adds_table_ii_on_the_evaluation_episodes_and_the_figure(tmp_path: Path) -> None:
    cfg = _cfg(
        "C3",
        rounds=2,
        max_ticks=100,
        eval_every=1,
        eval_episodes=2,
        ucb=False,
        board=False,
        llm={"backend": "none"},
    )
    write_run(tmp_path / "run", run_experiment(cfg, StubPolicyWriter(0), "rep"))
    paths = build_report([tmp_path / "run"], tmp_path / "out")
    assert paths.fig_eval is not None and paths.fig_eval.stat().st_size > 10_000
    assert paths.files[-1] == paths.fig_eval
    text = paths.markdown.read_text()
    section = text[text.index("## Evaluation rollouts") : text.index("## LLM calls")]
    assert "| Metric | C3 training | C3 evaluation |" in section
    assert "| Success (SR %) | 6/6 (100.0) | 12/12 (100.0) |" in section  # 3 robots x 2 rounds x 2
    assert "| Median [IQR] | 44.0 [44.0, 44.0] | 44.0 [44.0, 44.0] |" in section
    assert "episodes after rounds 1, 2" in section
    (tmp_path / "run" / "evals.csv").unlink()
    plain = build_report([tmp_path / "run"], tmp_path / "out3")
    assert plain.fig_eval is None and len(plain.files) == 3
    assert "Evaluation rollouts" not in plain.markdown.read_text()


def test_eval_outcomes_read_csv_cells_and_dicts_alike() -> None:
    rows = [
        {"robot_id": "r1", "after_round": "5", "success": "0", "finish_tick": "1000", "lower_bound": "20"},
        {"robot_id": "r2", "after_round": 5, "success": True, "finish_tick": 41, "lower_bound": 20},
    ]
    got = [(o.robot_id, o.round, o.success, o.finish_tick, o.lower_bound) for o in eval_outcomes(rows)]
    assert got == [("r1", 5, False, 1000, 20), ("r2", 5, True, 41, 20)]


def test_an_evaluation_episode_draws_its_own_actuation_noise_stream() -> None:
    """C4-hetero's r3 has a noisy platform: an evaluation episode's move is drawn from
    (NOISE_TAG_EVAL, episode), the same episode draws the same, another episode or a training
    round draws otherwise."""
    cfg = _cfg("C4-hetero", eval_every=1)
    starts = [(s.robot_id, start_pose(cfg, s)) for s in cfg.robots]

    def first_move(rollout: Rollout) -> tuple[float, float]:
        after = rollout.step(
            "r3", Action.FORWARD, rollout.policy_motion("r3", Action.FORWARD, DEFAULT_POLICY)
        ).after
        return after.x, after.y

    assert NOISE_TAG_EVAL != NOISE_TAG_TRAIN
    ep1, ep1_again, ep2 = (first_move(eval_rollout(cfg, 2, e, starts)) for e in (1, 1, 2))
    training = first_move(Rollout(cfg.world_spec, cfg.goal, cfg.max_ticks, 2, starts))
    assert ep1 == ep1_again
    assert len({ep1, ep2, training}) == 3


def test_the_run_deadline_allows_for_the_evaluation_ticks() -> None:
    plain = _cfg("C4", rounds=3, max_ticks=40)
    evaluated = _cfg("C4", rounds=3, max_ticks=40, eval_every=1, eval_episodes=2)
    # join 120 + K (T_max x 0.5 s + boundary 120 s) + margin 120; + 3 evaluations x 2 episodes x 40 x 0.5 s
    assert run_deadline_s(plain) == 120 + 3 * (40 * 0.5 + 120) + 120
    assert run_deadline_s(evaluated) == run_deadline_s(plain) + 3 * 2 * 40 * 0.5


def test_an_evaluation_row_has_the_robots_platform_lower_bound(tmp_path: Path) -> None:
    """C4-hetero's r2 has max_step 1.0: L = ceil(59.548 / 1.0) = 60 in records.csv and evals.csv alike
    (r1 and r3 keep the paper's L = ceil(59.548 / 3) = 20); the metrics check and the oracle agree."""
    cfg = resolve_config("C4-hetero", overrides=[("rounds", 2), ("max_ticks", 60), ("eval_every", 1)])
    result = run_experiment(cfg, StubPolicyWriter(0), "hetero-eval")
    assert {(r.robot_id, r.lower_bound) for r in result.evals} == {("r1", 20), ("r2", 60), ("r3", 20)}
    assert {(r.robot_id, r.lower_bound) for r in result.records} == {("r1", 20), ("r2", 60), ("r3", 20)}
    write_run(tmp_path, result)
    verdict = check_run(tmp_path)
    assert not verdict.problems, verdict.text()
    assert verdict.checked["eval episodes"] == 6
