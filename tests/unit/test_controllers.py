"""The controller glue under test (issue #13 item 2): `choose` then `learn` on hand-built
observations and transitions, and the EXACT replay row that lands in the agent's buffer.

Every expected value is computed by hand from SPEC section 5 (state encoding, the d_prev rule,
the C4 reward table, the C1/C2 progress reward, done = on goal OR timeout) and written as a
literal with its arithmetic in a comment; nothing here asks the project's encoder or reward
functions for an expectation.

The action index is made deterministic by a scripted generator: epsilon starts at 1.0, so
`select_action` explores (`random() = 0.0 < epsilon`) and takes `integers(5)` from the script.

Hand geometry used below (DEFAULT_POLICY: delta 1.5, delta_near 0.5, omega 30, alpha 10,
d_near 5; FM TURN_AND_FORWARD, FA FORWARD, NM TURN_ONLY, NA FORWARD_SMALL; goal (10, -5)):
- A: pose (10, 15) heading 150. dx = 0, dy = -20 -> towards 180, d = 20, e = 180 - 150 = 30:
  far (20 > 5), misaligned (30 > 10) -> FM = TURN_AND_FORWARD. Turn +min(30, 30) = 30 -> heading
  180, fd 1.5 -> (10, 13.5): d' = 18.5, e' = 0 -> far aligned -> FA = FORWARD.
- B: from (10, 13.5) heading 180, d = 18.5, e = 0 (FA = FORWARD): fd 1.5 -> (10, 12), d' = 17,
  e' = 0; this is the last tick (timeout_next) and not on the goal.
- C: pose (10, -2) heading 220: towards 180, d = 3, e = 180 - 220 = -40: near, misaligned ->
  NM = TURN_ONLY. Turn -min(30, 40) = -30 -> heading 190, no move: d' = 3, e' = 180 - 190 = -10
  -> |-10| <= 10 aligned -> NA = FORWARD_SMALL.
- D: pose (10, -4.2) heading 180 (patch y = floor(-3.7) = -4, not the goal): d = 0.8, e = 0 ->
  NA = FORWARD_SMALL, fd 0.5 -> (10, -4.7), patch y = floor(-4.2) = -5: on the goal, d' = 0.3.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from shared.config import ExperimentConfig, resolve_config
from shared.control.controllers import DqnController, RuleController, learner_spec
from shared.policy.schema import DEFAULT_POLICY, Action
from shared.world.geometry import Pose
from shared.world.rollout import Observation, Transition

ATOL = 1e-6  # the buffer holds float32: 30/180 = 0.16666667 there

# s^policy of DEFAULT_POLICY: [1.5/3, 0.5/1, 30/60, 10/45, 5/10]
POLICY_PART = [0.5, 0.5, 0.5, 0.2222222222, 0.5]
ONE_HOT = {
    "FORWARD": [1.0, 0.0, 0.0, 0.0, 0.0],
    "FORWARD_SMALL": [0.0, 1.0, 0.0, 0.0, 0.0],
    "TURN_ONLY": [0.0, 0.0, 1.0, 0.0, 0.0],
    "TURN_AND_FORWARD": [0.0, 0.0, 0.0, 1.0, 0.0],
    "TURN_AND_FORWARD_SMALL": [0.0, 0.0, 0.0, 0.0, 1.0],
}


class ScriptedRng:
    """Stands in for the agent's generator: always explores, then picks the scripted index."""

    def __init__(self, picks: list[int]) -> None:
        self.picks = list(picks)

    def random(self) -> float:
        return 0.0  # < epsilon = 1.0: explore

    def integers(self, n: int, *args: Any, **kwargs: Any) -> int:
        assert (n, args, kwargs) == (5, (), {}), "only action draws are scripted"
        return self.picks.pop(0)


def _cfg(preset: str) -> ExperimentConfig:
    return resolve_config(preset, overrides=[("rounds", 2), ("max_ticks", 50)])


def _controller(preset: str, picks: list[int], monkeypatch: pytest.MonkeyPatch) -> DqnController:
    cfg = _cfg(preset)
    controller = DqnController(cfg, learner_spec(cfg), np.random.default_rng(0))
    monkeypatch.setattr(controller.agent, "rng", ScriptedRng(picks))
    return controller


def _obs(tick: int, x: float, y: float, heading: float, d: float, e: float) -> Observation:
    return Observation("r1", 1, tick, Pose(x, y, heading), d, e)


def _transition(
    before: Observation,
    action: Action,
    turn: float,
    forward: float,
    after: Pose,
    d1: float,
    e1: float,
    on_goal: bool = False,
    timeout: bool = False,
) -> Transition:
    return Transition(before, action, turn, forward, after, d1, e1, on_goal, timeout)


# the four hand cases of the module docstring
OBS_A = _obs(0, 10.0, 15.0, 150.0, 20.0, 30.0)
T_A = _transition(OBS_A, Action.TURN_AND_FORWARD, 30.0, 1.5, Pose(10.0, 13.5, 180.0), 18.5, 0.0)
OBS_B = _obs(1, 10.0, 13.5, 180.0, 18.5, 0.0)
T_B = _transition(OBS_B, Action.FORWARD, 0.0, 1.5, Pose(10.0, 12.0, 180.0), 17.0, 0.0, timeout=True)
OBS_C = _obs(2, 10.0, -2.0, 220.0, 3.0, -40.0)
T_C = _transition(OBS_C, Action.TURN_ONLY, -30.0, 0.0, Pose(10.0, -2.0, 190.0), 3.0, -10.0)
OBS_D = _obs(3, 10.0, -4.2, 180.0, 0.8, 0.0)
T_D = _transition(OBS_D, Action.FORWARD_SMALL, 0.0, 0.5, Pose(10.0, -4.7, 180.0), 0.3, 0.0, on_goal=True)


def _replay(controller: DqnController) -> dict[str, Any]:
    state = controller.agent.replay.state_dict()
    n = state["size"]
    return {
        "states": state["states"][:n],
        "actions": state["actions"][:n].tolist(),
        "rewards": state["rewards"][:n],
        "next_states": state["next_states"][:n],
        "next_priors": state["next_priors"][:n],
        "dones": state["dones"][:n].tolist(),
    }


# ---- C4: the 15-D policy-conditioned state, the Table I reward ---------------------------------------
def test_c4_far_transition_stores_d_prev_as_the_pre_action_distance_and_the_next_prior(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    controller = _controller("C4", [3], monkeypatch)  # explore -> index 3 = TURN_AND_FORWARD
    choice = controller.choose(DEFAULT_POLICY, OBS_A)
    assert (choice.action, choice.llm_action, choice.epsilon) == (
        Action.TURN_AND_FORWARD,
        Action.TURN_AND_FORWARD,  # FM
        1.0,  # epsilon_0, before any update
    )
    outcome = controller.learn(DEFAULT_POLICY, T_A)
    # Table I: -0.01 base; not away (18.5 <= 20 + 1e-6); not TURN_ONLY; d_t = 20 > 5: no near terms
    assert outcome.reward == pytest.approx(-0.01, abs=1e-12)
    assert outcome.loss is None  # 1 < 32 stored: no update yet
    row = _replay(controller)
    assert row["actions"] == [3]
    np.testing.assert_allclose(row["rewards"], [-0.01], atol=ATOL)
    # s_t: [20/100, 30/180, 1[20<=5], 1[30<=10], d_prev = d_t = 20/100] ++ policy ++ onehot(FM = TAF)
    np.testing.assert_allclose(
        row["states"][0], [0.2, 0.1666666667, 0.0, 0.0, 0.2, *POLICY_PART, *ONE_HOT["TURN_AND_FORWARD"]],
        atol=ATOL,
    )  # fmt: skip
    # s_{t+1}: [18.5/100, 0/180, 1[18.5<=5], 1[0<=10], d_prev = d_t = 20/100 (NOT 0.185)] ++ policy
    # ++ onehot of the regional action at s_{t+1} (FA = FORWARD)
    np.testing.assert_allclose(
        row["next_states"][0], [0.185, 0.0, 0.0, 1.0, 0.2, *POLICY_PART, *ONE_HOT["FORWARD"]], atol=ATOL
    )
    # p' = one-hot of a^LLM(s_{t+1}) = FA = FORWARD, not a^LLM(s_t) = TURN_AND_FORWARD
    np.testing.assert_array_equal(row["next_priors"][0], ONE_HOT["FORWARD"])
    assert row["dones"] == [0.0]


def test_c4_timeout_only_transition_is_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = _controller("C4", [0], monkeypatch)  # index 0 = FORWARD
    choice = controller.choose(DEFAULT_POLICY, OBS_B)
    assert (choice.action, choice.llm_action) == (Action.FORWARD, Action.FORWARD)  # FA
    outcome = controller.learn(DEFAULT_POLICY, T_B)
    # -0.01 base; 17 < 18.5: not away; far; not on goal; timeout -1.0 -> -1.01
    assert outcome.reward == pytest.approx(-1.01, abs=1e-12)
    row = _replay(controller)
    assert row["actions"] == [0]
    # s_t: [0.185, 0, 0, 1, d_prev = 0.185] ++ policy ++ onehot(FA = FORWARD)
    np.testing.assert_allclose(
        row["states"][0], [0.185, 0.0, 0.0, 1.0, 0.185, *POLICY_PART, *ONE_HOT["FORWARD"]], atol=ATOL
    )
    # s_{t+1}: [17/100, 0, 0, 1, d_prev = 18.5/100 (NOT 0.17)] ++ policy ++ onehot(FA = FORWARD)
    np.testing.assert_allclose(
        row["next_states"][0], [0.17, 0.0, 0.0, 1.0, 0.185, *POLICY_PART, *ONE_HOT["FORWARD"]], atol=ATOL
    )
    np.testing.assert_array_equal(row["next_priors"][0], ONE_HOT["FORWARD"])
    assert row["dones"] == [1.0]  # eta = on_goal (False) OR timeout (True)


def test_c4_near_turn_only_and_arrival_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = _controller("C4", [2, 1], monkeypatch)  # TURN_ONLY, then FORWARD_SMALL
    choice = controller.choose(DEFAULT_POLICY, OBS_C)
    assert (choice.action, choice.llm_action) == (Action.TURN_ONLY, Action.TURN_ONLY)  # NM
    # -0.01 base; 3 <= 3 + 1e-6: not away; TURN_ONLY with |e_t| = 40 > 10 and |e'| = 10 < 40 - 1e-6:
    # corrective +0.005; TURN_ONLY is not a large motion -> -0.005
    assert controller.learn(DEFAULT_POLICY, T_C).reward == pytest.approx(-0.005, abs=1e-12)
    choice = controller.choose(DEFAULT_POLICY, OBS_D)
    assert (choice.action, choice.llm_action) == (Action.FORWARD_SMALL, Action.FORWARD_SMALL)  # NA
    # -0.01 base; 0.3 < 0.8: not away; FORWARD_SMALL is not a large motion; on goal +1.0 -> 0.99
    assert controller.learn(DEFAULT_POLICY, T_D).reward == pytest.approx(0.99, abs=1e-12)

    row = _replay(controller)
    assert row["actions"] == [2, 1]
    np.testing.assert_allclose(row["rewards"], [-0.005, 0.99], atol=ATOL)
    # C: s_t = [3/100, -40/180, 1, 0, 0.03] ++ policy ++ onehot(NM = TURN_ONLY)
    np.testing.assert_allclose(
        row["states"][0], [0.03, -0.2222222222, 1.0, 0.0, 0.03, *POLICY_PART, *ONE_HOT["TURN_ONLY"]],
        atol=ATOL,
    )  # fmt: skip
    # C: s' = [0.03, -10/180, 1, 1[10<=10] = 1, 0.03] ++ policy ++ onehot(NA = FORWARD_SMALL)
    np.testing.assert_allclose(
        row["next_states"][0],
        [0.03, -0.0555555556, 1.0, 1.0, 0.03, *POLICY_PART, *ONE_HOT["FORWARD_SMALL"]],
        atol=ATOL,
    )
    # D: s_t = [0.8/100, 0, 1, 1, 0.008] ++ policy ++ onehot(NA); s' = [0.3/100, 0, 1, 1, d_prev 0.008]
    np.testing.assert_allclose(
        row["states"][1], [0.008, 0.0, 1.0, 1.0, 0.008, *POLICY_PART, *ONE_HOT["FORWARD_SMALL"]], atol=ATOL
    )
    np.testing.assert_allclose(
        row["next_states"][1],
        [0.003, 0.0, 1.0, 1.0, 0.008, *POLICY_PART, *ONE_HOT["FORWARD_SMALL"]],
        atol=ATOL,
    )
    # p' at s' of C is NA = FORWARD_SMALL (at s_t it was NM = TURN_ONLY); at s' of D also NA
    np.testing.assert_array_equal(row["next_priors"], [ONE_HOT["FORWARD_SMALL"], ONE_HOT["FORWARD_SMALL"]])
    assert row["dones"] == [0.0, 1.0]  # C: neither flag; D: on the goal

    # round feedback: -0.005 + 0.99 = 0.985; epsilon still 1.0 (no update); no loss yet
    stats = controller.round_stats()
    assert stats.episode_reward == pytest.approx(0.985, abs=1e-12)
    assert (stats.epsilon, stats.mean_loss) == (1.0, None)


def test_c4_round_stats_sum_every_reward_and_begin_round_clears_them(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = _controller("C4", [3, 0, 2, 1, 3], monkeypatch)
    for obs, transition in ((OBS_A, T_A), (OBS_B, T_B), (OBS_C, T_C), (OBS_D, T_D)):
        controller.choose(DEFAULT_POLICY, obs)
        controller.learn(DEFAULT_POLICY, transition)
    # -0.01 + (-1.01) + (-0.005) + 0.99 = -0.035
    assert controller.round_stats().episode_reward == pytest.approx(-0.035, abs=1e-12)
    assert len(controller.agent.replay) == 4
    controller.begin_round()
    assert controller.round_stats().episode_reward == 0.0
    assert len(controller.agent.replay) == 4  # replay persists across rounds (SPEC 5)
    controller.choose(DEFAULT_POLICY, OBS_A)
    controller.learn(DEFAULT_POLICY, T_A)
    assert controller.round_stats().episode_reward == pytest.approx(-0.01, abs=1e-12)


def test_learn_without_a_pending_choose_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    controller = _controller("C4", [3, 3], monkeypatch)
    with pytest.raises(RuntimeError, match="without a preceding choose"):
        controller.learn(DEFAULT_POLICY, T_A)
    controller.choose(DEFAULT_POLICY, OBS_A)
    controller.learn(DEFAULT_POLICY, T_A)
    with pytest.raises(RuntimeError, match="without a preceding choose"):  # one learn per choose
        controller.learn(DEFAULT_POLICY, T_A)
    controller.choose(DEFAULT_POLICY, OBS_A)
    controller.begin_round()  # a new round drops the pending choice
    with pytest.raises(RuntimeError, match="without a preceding choose"):
        controller.learn(DEFAULT_POLICY, T_A)
    assert len(controller.agent.replay) == 1  # nothing stored by the refused calls


# ---- C1/C2: the 5-D navigation state, the distance-progress reward ---------------------------------
@pytest.mark.parametrize("preset", ["C1", "C2"])
def test_vanilla_rows_use_the_progress_reward_and_the_5d_state(
    preset: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    controller = _controller(preset, [3, 0], monkeypatch)
    assert controller.agent.spec.state_dim == 5 and controller.agent.spec.beta == 0.0
    controller.choose(DEFAULT_POLICY, OBS_A)
    # -0.01 + 0.1 * (20 - 18.5) = -0.01 + 0.15 = 0.14
    assert controller.learn(DEFAULT_POLICY, T_A).reward == pytest.approx(0.14, abs=1e-12)
    controller.choose(DEFAULT_POLICY, OBS_B)
    # -0.01 + 0.1 * (18.5 - 17) - 1.0 (timeout) = -0.86
    assert controller.learn(DEFAULT_POLICY, T_B).reward == pytest.approx(-0.86, abs=1e-12)
    row = _replay(controller)
    assert row["actions"] == [3, 0]
    np.testing.assert_allclose(row["rewards"], [0.14, -0.86], atol=ATOL)
    np.testing.assert_allclose(
        row["states"],
        [[0.2, 0.1666666667, 0.0, 0.0, 0.2], [0.185, 0.0, 0.0, 1.0, 0.185]],  # d_prev = d_t at selection
        atol=ATOL,
    )
    np.testing.assert_allclose(
        row["next_states"],
        [[0.185, 0.0, 0.0, 1.0, 0.2], [0.17, 0.0, 0.0, 1.0, 0.185]],  # d_prev = pre-action distance
        atol=ATOL,
    )
    np.testing.assert_array_equal(row["next_priors"], [ONE_HOT["FORWARD"], ONE_HOT["FORWARD"]])
    assert row["dones"] == [0.0, 1.0]  # the timeout-only transition is terminal
    # 0.14 + (-0.86) = -0.72
    assert controller.round_stats().episode_reward == pytest.approx(-0.72, abs=1e-12)


# ---- C3: the regional rule ---------------------------------------------------------------------------
def test_rule_controller_executes_the_regional_action_and_learns_nothing() -> None:
    rule = RuleController()
    expected = [
        (OBS_A, Action.TURN_AND_FORWARD),  # far misaligned
        (OBS_B, Action.FORWARD),  # far aligned
        (OBS_C, Action.TURN_ONLY),  # near misaligned
        (OBS_D, Action.FORWARD_SMALL),  # near aligned
    ]
    for obs, action in expected:
        choice = rule.choose(DEFAULT_POLICY, obs)
        assert (choice.action, choice.llm_action, choice.epsilon) == (action, action, None)
    learned = rule.learn(DEFAULT_POLICY, T_A)
    assert (learned.reward, learned.loss) == (None, None)
    stats = rule.round_stats()
    assert (stats.episode_reward, stats.epsilon, stats.mean_loss) == (None, None, None)


# ---- the Transition's own terminal flag ------------------------------------------------------------
@pytest.mark.parametrize(
    ("on_goal", "timeout", "done"),
    [(False, False, False), (True, False, True), (False, True, True), (True, True, True)],
)
def test_transition_done_is_on_goal_or_timeout(on_goal: bool, timeout: bool, done: bool) -> None:
    t = _transition(OBS_B, Action.FORWARD, 0.0, 1.5, Pose(10.0, 12.0, 180.0), 17.0, 0.0, on_goal, timeout)
    assert t.done is done
