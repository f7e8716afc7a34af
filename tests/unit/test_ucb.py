"""Mutation-testing kills for shared/robot/ucb.py (issue #13 item 3): the credit at T = 0 and 1,
untried arms in `scores`, the tie tolerance at its exact edge, and `from_dict` keeping c.

Expected values are literals worked out by hand from SPEC section 4 / 10.
"""

from __future__ import annotations

import math

from shared.robot.ucb import ARMS, Arm, UcbState, lower_bound_ticks, ucb_credit


def test_credit_divides_by_max_t_1() -> None:
    assert ucb_credit(True, 1, 1) == 1.0  # min(1, 1 / max(1, 1))
    assert ucb_credit(True, 0, 1) == 1.0  # T = 0 counts as 1
    assert ucb_credit(True, 3, 2) == 0.666667  # round6(2 / 3)
    assert ucb_credit(False, 1, 1) == 0.0
    assert lower_bound_ticks(0.0) == 1  # max(1, ceil(0 / 3))
    assert lower_bound_ticks(6.01) == 3  # ceil(6.01 / 3) = ceil(2.003)


def test_an_untried_arm_scores_infinity_and_the_others_their_ucb() -> None:
    ucb = UcbState(c=1.0)
    ucb.credit(Arm.KEEP_CURRENT, 0.5)
    scores = ucb.scores()
    # n = 1: 0.5 + 1 * sqrt(ln(2) / 1) = 0.5 + 0.8325546
    assert math.isclose(scores[Arm.KEEP_CURRENT], 1.3325546, abs_tol=1e-6)
    assert [scores[a] for a in ARMS[1:]] == [math.inf] * 4


def test_a_score_exactly_tolerance_below_the_top_still_ties_and_the_earlier_arm_wins() -> None:
    ucb = UcbState(c=0.0)  # c = 0: the scores are the means
    for arm in ARMS:
        ucb.credit(arm, 0.0)
    ucb.means[Arm.ADOPT_BEST_SHARED] = 1.0 - 1e-12  # top - TIE_TOLERANCE, the same float
    ucb.means[Arm.EXPLORE_NEW] = 1.0
    assert ucb.select() is Arm.ADOPT_BEST_SHARED
    ucb.means[Arm.ADOPT_BEST_SHARED] = 1.0 - 2e-12  # beyond the tolerance
    assert ucb.select() is Arm.EXPLORE_NEW


def test_from_dict_keeps_c_counts_and_means() -> None:
    raw = {"c": "0.5", "counts": {"KEEP_CURRENT": "2"}, "means": {"KEEP_CURRENT": "0.25"}}
    ucb = UcbState.from_dict(raw)
    assert ucb.c == 0.5
    assert ucb.counts == {Arm.KEEP_CURRENT: 2}
    assert ucb.means == {Arm.KEEP_CURRENT: 0.25}
    assert ucb.to_dict() == {"c": 0.5, "counts": {"KEEP_CURRENT": 2}, "means": {"KEEP_CURRENT": 0.25}}
