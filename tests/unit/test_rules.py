"""Encoders, rewards, UCB1 and the board, with hand-computed expectations (SPEC 3-5)."""

import math

import numpy as np
import pytest

from contracts import messages as m
from shared.control.encoding import encode_state, prior_one_hot
from shared.control.rewards import c4_reward, progress_reward
from shared.policy.schema import DEFAULT_POLICY, Action
from shared.robot.board import best_shared_policy, build_board, summary_dict
from shared.robot.ucb import ARMS, Arm, UcbState, lower_bound_ticks, ucb_credit

P = DEFAULT_POLICY  # delta 1.5, delta_near 0.5, omega 30, alpha 10, d_near 5


def test_state_15_layout_and_d_prev_channel() -> None:
    s = encode_state(15, P, distance=50.0, error=-90.0, prev_distance=51.5)
    expected = [
        0.5,
        -0.5,
        0.0,
        0.0,
        0.515,  # nav: d/100, e/180, near, aligned, d_prev/100
        0.5,
        0.5,
        0.5,
        10 / 45,
        0.5,  # policy: 1.5/3, 0.5/1, 30/60, 10/45, 5/10
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
    ]  # prior: far + misaligned -> TURN_AND_FORWARD
    np.testing.assert_allclose(s, np.array(expected, dtype=np.float32), rtol=1e-6)
    assert s.dtype == np.float32
    near = encode_state(5, P, distance=4.0, error=5.0, prev_distance=4.0)
    np.testing.assert_allclose(near, [0.04, 5 / 180, 1.0, 1.0, 0.04], rtol=1e-6)
    with pytest.raises(ValueError, match="state_dim"):
        encode_state(7, P, 1.0, 0.0, 1.0)


def test_prior_one_hot_order() -> None:
    np.testing.assert_array_equal(prior_one_hot(P, 3.0, 0.0), [0, 1, 0, 0, 0])  # NA FORWARD_SMALL
    np.testing.assert_array_equal(prior_one_hot(P, 3.0, 20.0), [0, 0, 1, 0, 0])  # NM TURN_ONLY


def test_c4_reward_components() -> None:
    r = c4_reward
    # plain forward progress far away: base only
    assert r(P, Action.FORWARD, 50.0, 0.0, 48.5, 0.0, False, False) == pytest.approx(-0.01)
    # away, far: -0.01 - 0.02
    assert r(P, Action.FORWARD, 50.0, 0.0, 50.5, 0.0, False, False) == pytest.approx(-0.03)
    # away inside near region with FORWARD: base, away, near-away, near large motion
    assert r(P, Action.FORWARD, 4.0, 0.0, 4.5, 0.0, False, False) == pytest.approx(-0.01 - 0.02 - 0.05 - 0.01)
    # exactly +1e-6 is not away (strict >)
    assert r(P, Action.FORWARD_SMALL, 50.0, 0.0, 50.0 + 1e-6, 0.0, False, False) == pytest.approx(-0.01)
    # corrective turn: |e| > alpha and |e'| < |e| - 1e-6 -> net -0.005
    assert r(P, Action.TURN_ONLY, 50.0, 40.0, 50.0, 10.0, False, False) == pytest.approx(-0.005)
    # turn-only while aligned is not corrective: -0.01 - 0.01
    assert r(P, Action.TURN_ONLY, 50.0, 5.0, 50.0, 0.0, False, False) == pytest.approx(-0.02)
    # near large motion applies to TURN_AND_FORWARD too, not to the _SMALL actions
    assert r(P, Action.TURN_AND_FORWARD, 4.0, 0.0, 3.0, 0.0, False, False) == pytest.approx(-0.02)
    assert r(P, Action.TURN_AND_FORWARD_SMALL, 4.0, 0.0, 3.0, 0.0, False, False) == pytest.approx(-0.01)
    # arriving with FORWARD from the near region: no near-large penalty, +1
    assert r(P, Action.FORWARD, 1.0, 0.0, 0.2, 0.0, True, False) == pytest.approx(0.99)
    # success and timeout together cancel, the rest stays
    assert r(P, Action.FORWARD, 1.0, 0.0, 0.2, 0.0, True, True) == pytest.approx(-0.01)
    assert r(P, Action.FORWARD_SMALL, 50.0, 0.0, 49.5, 0.0, False, True) == pytest.approx(-1.01)


def test_progress_reward() -> None:
    assert progress_reward(50.0, 48.5, False, False) == pytest.approx(-0.01 + 0.15)
    assert progress_reward(1.0, 0.5, True, False) == pytest.approx(-0.01 + 0.05 + 1.0)
    assert progress_reward(10.0, 11.0, False, True) == pytest.approx(-0.01 - 0.1 - 1.0)


def test_lower_bound_and_credit() -> None:
    d0 = math.hypot(39, 45)  # every paper start is 59.548 from the goal
    assert lower_bound_ticks(d0) == 20  # ceil(19.85)
    assert lower_bound_ticks(0.0) == 1 and lower_bound_ticks(3.0) == 1 and lower_bound_ticks(3.0001) == 2
    assert ucb_credit(True, 42, 20) == 0.47619  # round6(20/42 = 0.476190476)
    assert ucb_credit(True, 15, 20) == 1.0  # capped at 1
    assert ucb_credit(True, 0, 20) == 1.0  # max(T, 1)
    assert ucb_credit(False, 1000, 20) == 0.0
    assert ucb_credit(True, 3, 2) == 0.666667


def test_ucb_untried_first_then_formula() -> None:
    ucb = UcbState()
    chosen = []
    credits = [0.5, 0.25, 0.4, 0.1, 0.3]
    for reward in credits:
        arm = ucb.select()
        chosen.append(arm)
        ucb.credit(arm, reward)
    assert chosen == list(ARMS)  # untried arms first, in the fixed order
    # all n = 1, n_total = 5: score = R + 1.4 sqrt(ln 6) = R + 1.4 x 1.338566 = R + 1.873993
    assert ucb.scores() == {
        Arm.KEEP_CURRENT: pytest.approx(2.373993, abs=1e-6),
        Arm.ADOPT_BEST_SHARED: pytest.approx(2.123993, abs=1e-6),
        Arm.SMALL_MUTATION: pytest.approx(2.273993, abs=1e-6),
        Arm.EXPLORE_NEW: pytest.approx(1.973993, abs=1e-6),
        Arm.HYBRID_WITH_BEST: pytest.approx(2.173993, abs=1e-6),
    }
    assert ucb.select() is Arm.KEEP_CURRENT  # the highest, 0.5 + 1.873993
    ucb.credit(Arm.KEEP_CURRENT, 0.0)  # KEEP: n = 2, mean 0.25; n_total = 6
    # ln 7 = 1.945910: KEEP 0.25 + 1.4 sqrt(1.945910 / 2) = 0.25 + 1.4 x 0.986384 = 1.630939;
    # the others (n = 1) R + 1.4 sqrt(1.945910) = R + 1.4 x 1.394959 = R + 1.952942
    assert ucb.means[Arm.KEEP_CURRENT] == pytest.approx(0.25)
    assert ucb.scores() == {
        Arm.KEEP_CURRENT: pytest.approx(1.630939, abs=1e-6),
        Arm.ADOPT_BEST_SHARED: pytest.approx(2.202942, abs=1e-6),
        Arm.SMALL_MUTATION: pytest.approx(2.352942, abs=1e-6),
        Arm.EXPLORE_NEW: pytest.approx(2.052942, abs=1e-6),
        Arm.HYBRID_WITH_BEST: pytest.approx(2.252942, abs=1e-6),
    }
    assert ucb.select() is Arm.SMALL_MUTATION  # 0.4 + 1.952942


def test_ucb_ties_within_1e12_go_to_the_earlier_arm() -> None:
    ucb = UcbState()
    for arm in ARMS:
        ucb.credit(arm, 0.5)
    ucb.means[Arm.EXPLORE_NEW] = 0.5 + 5e-13  # within tolerance: still a tie
    assert ucb.select() is Arm.KEEP_CURRENT
    ucb.means[Arm.EXPLORE_NEW] = 0.5 + 1e-9
    assert ucb.select() is Arm.EXPLORE_NEW
    assert UcbState.from_dict(ucb.to_dict()) == ucb


def _summary(robot_id: str, best: m.BestRecordMsg | None) -> m.RoundSummaryMsg:
    return m.RoundSummaryMsg(
        slot=0,
        robot_id=robot_id, model="m", round=3, success=True, finish_tick=50, final_x=0.0, final_y=0.0,
        final_heading=0.0, final_distance=0.3, policy=P.as_dict(), policy_source="llm", mission="",
        rationale="", expected_dqn_improvement="", cross_llm_summary="", current_arm=None, next_arm=None,
        ucb_credit=None, episode_reward=None, epsilon=None, action_counts={}, mean_loss=None, best=best,
    )  # fmt: skip


def _best(robot_id: str, round_index: int, tick: int, step_size: float) -> m.BestRecordMsg:
    policy = {**P.as_dict(), "step_size": step_size}
    return m.BestRecordMsg(robot_id=robot_id, round=round_index, finish_tick=tick, policy=policy)


def test_a_summary_as_the_prompts_show_it_is_every_field_but_the_slot() -> None:
    """summary_dict: every field of the wire model (a field added later included) in declaration
    order, the slot and the schema_version left out, nested objects as plain dicts."""
    for best in (None, _best("r1", 2, 40, 1.0)):
        summary = _summary("r1", best).model_copy(update={"action_counts": {"FORWARD": 3}, "ucb_credit": 0.5})
        d = summary_dict(summary)
        assert list(d) == [f for f in m.RoundSummaryMsg.model_fields if f not in ("schema_version", "slot")]
        assert d["policy"] == P.as_dict() and d["action_counts"] == {"FORWARD": 3} and d["ucb_credit"] == 0.5
        if best is not None:
            assert d["best"] == {
                "robot_id": "r1",
                "round": 2,
                "finish_tick": 40,
                "policy": {**P.as_dict(), "step_size": 1.0},
            }
        else:
            assert d["best"] is None


def test_best_shared_policy_lowest_tick_ties_to_lowest_index() -> None:
    a, b, c = _best("r1", 2, 40, 1.0), _best("r2", 1, 38, 2.0), _best("r3", 3, 38, 3.0)
    assert best_shared_policy([a, b, c]) is b  # 38 beats 40; r2 beats r3 on the tie
    assert best_shared_policy([None, None]) is None
    board = build_board(3, [_summary("r1", a), _summary("r2", None), _summary("r3", c)])
    assert board.best_shared is c
    assert [e["robot_id"] for e in board.as_dict()["entries"]] == ["r1", "r2", "r3"]
    with pytest.raises(ValueError, match="rounds"):
        build_board(4, [_summary("r1", a)])
