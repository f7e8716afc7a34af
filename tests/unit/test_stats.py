"""shared.metrics.stats and campaign_stats (issue #23 item 2): IQM, stratified bootstrap, profiles,
probability of improvement, and a campaign's score matrices.

Expected values are worked out by hand in the comments; the property tests compare with scipy's
own trim_mean and mannwhitneyu (rliable's definitions), never with the code under test.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.metrics import stats
from shared.metrics.campaign_stats import (
    RunRecords,
    campaign_statistics,
    final_evaluation,
    improvement_of,
    robot_scores,
)
from shared.metrics.summary import RoundOutcome

# ------------------------------------------------------------------------------------------ IQM


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([5.0, 1.0, 3.0], 3.0),  # n = 3: floor(0.75) = 0 cut, the plain mean
        ([4.0, 1.0, 3.0, 2.0], 2.5),  # n = 4: one cut each end, mean(2, 3)
        ([1.0, 2.0, 3.0, 4.0, 100.0], 3.0),  # n = 5: floor(1.25) = 1, mean(2, 3, 4)
        ([1.0, 2.0, 3.0, 4.0, 5.0, 100.0], 3.5),  # n = 6: floor(1.5) = 1, mean(2, 3, 4, 5)
        ([0.0, 1, 2, 3, 4, 5, 60], 3.0),  # n = 7: floor(1.75) = 1, mean(1..5)
        ([9.0, 0, 1, 2, 3, 4, 5, -9], 2.5),  # n = 8: two cut each end, mean(1, 2, 3, 4)
        ([[1.0, 10.0], [2.0, 20.0]], 6.0),  # runs x tasks flattened: 1 2 10 20 -> mean(2, 10)
    ],
)
def test_iqm_by_hand(values: list[float], expected: float) -> None:
    assert stats.iqm(values) == pytest.approx(expected)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=23))
def test_iqm_is_scipys_trim_mean(values: list[float]) -> None:
    assert stats.iqm(values) == pytest.approx(float(scipy.stats.trim_mean(values, 0.25)), rel=1e-9, abs=1e-6)


@pytest.mark.parametrize("bad", [[], [[]], [1.0, float("nan")], [[[1.0]]], ["x"]])
def test_bad_scores_are_refused_with_what(bad: object) -> None:
    with pytest.raises(ValueError, match="scores"):
        stats.iqm(bad)  # type: ignore[arg-type]


# ------------------------------------------------------------------------ stratified bootstrap


def test_stratified_bootstrap_keeps_each_task_column() -> None:
    # Task 0 is always 0 and task 1 always 10: every stratified resample holds two of each, so
    # the mean is 5 in every resample (an unstratified resample of the four cells would vary).
    point, low, high = stats.interval_estimate([[0.0, 10.0], [0.0, 10.0]], "mean", resamples=500)
    assert (point, low, high) == (5.0, 5.0, 5.0)


def test_stratified_bootstrap_draws_each_task_independently() -> None:
    # Runs [0, 0] and [10, 10]: resampling whole rows gives means 0, 5, 10 only; drawing each
    # task's runs independently also gives 2.5 and 7.5.
    boot = stats._stratified_resamples(np.array([[0.0, 0.0], [10.0, 10.0]]), 400, np.random.default_rng(1))
    means = set(np.round(boot.reshape(400, -1).mean(axis=1), 6))
    assert means == {0.0, 2.5, 5.0, 7.5, 10.0}


def test_interval_is_the_percentile_of_the_documented_resamples() -> None:
    scores = np.array([[1.0, 40.0], [2.0, 50.0], [4.0, 70.0], [8.0, 90.0], [16.0, 20.0]])
    rng = np.random.default_rng(7)
    idx = rng.integers(0, 5, size=(300, 5, 2))
    resampled = np.stack([scores[idx[..., 0], 0], scores[idx[..., 1], 1]], axis=-1).reshape(300, -1)
    expected = np.percentile(scipy.stats.trim_mean(resampled, 0.25, axis=1), [2.5, 97.5])
    point, low, high = stats.interval_estimate(scores, "iqm", resamples=300, seed=7)
    # flattened 1 2 4 8 16 20 40 50 70 90, cut 2 each end: mean(4 8 16 20 40 50) = 23
    assert point == pytest.approx(23.0)
    assert (low, high) == pytest.approx(tuple(expected))


def test_interval_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="aggregate 'median'"):
        stats.interval_estimate([1.0, 2.0], "median")
    with pytest.raises(ValueError, match="resamples"):
        stats.interval_estimate([1.0, 2.0], resamples=0)
    with pytest.raises(ValueError, match="level"):
        stats.interval_estimate([1.0, 2.0], level=1.0)


# ------------------------------------------------------------------------ performance profiles


def test_profile_by_hand() -> None:
    # strictly greater: > 0 all four, > 0.5 only 1.0, > 0.9 only 1.0, > 1 none
    assert stats.profile([0.2, 0.5, 0.5, 1.0], [0.0, 0.5, 0.9, 1.0]) == [1.0, 0.25, 0.25, 0.0]
    # two tasks: at 0.5 task 0 has 1 of 2 runs above, task 1 none -> (0.5 + 0) / 2
    assert stats.profile([[1.0, 0.0], [0.0, 0.0]], [0.5]) == [0.25]


def test_profile_interval_brackets_the_profile() -> None:
    frac, low, high = stats.performance_profile([0.1, 0.4, 0.6, 0.9], [0.0, 0.5, 1.0], resamples=400)
    assert frac == [1.0, 0.5, 0.0]
    assert low[0] == high[0] == 1.0 and low[2] == high[2] == 0.0  # no resample can change those
    assert 0.0 <= low[1] <= 0.5 <= high[1] <= 1.0 and low[1] < high[1]


# -------------------------------------------------------------------- probability of improvement


def test_probability_of_improvement_by_hand() -> None:
    # x = [2, 3] vs y = [1, 2]: 2>1, 2=2 (1/2), 3>1, 3>2 -> 3.5 / 4
    assert stats.probability_of_improvement([2.0, 3.0], [1.0, 2.0]) == 0.875
    # a second task where x always loses: (0.875 + 0) / 2
    assert stats.probability_of_improvement([[2.0, 0.0], [3.0, 0.0]], [[1.0, 1.0], [2.0, 1.0]]) == 0.4375
    assert stats.probability_of_improvement([1.0, 1.0], [1.0, 1.0]) == 0.5  # all ties
    with pytest.raises(ValueError, match="share the tasks"):
        stats.probability_of_improvement([[1.0, 2.0]], [[1.0]])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.integers(0, 6), min_size=1, max_size=9),
    st.lists(st.integers(0, 6), min_size=1, max_size=9),
)
def test_probability_of_improvement_is_mann_whitney_u(x: list[int], y: list[int]) -> None:
    u = scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
    p = stats.probability_of_improvement(x, y)
    assert p == pytest.approx(u / (len(x) * len(y)))
    assert p + stats.probability_of_improvement(y, x) == pytest.approx(1.0)


def test_improvement_interval() -> None:
    p, low, high = stats.improvement_estimate([5.0, 6.0, 7.0], [1.0, 2.0, 3.0], resamples=300)
    assert (p, low, high) == (1.0, 1.0, 1.0)  # every resample of x beats every resample of y
    p, low, high = stats.improvement_estimate([1.0, 4.0, 6.0], [2.0, 3.0, 5.0], resamples=300)
    assert p == pytest.approx(5 / 9)  # 1: none; 4: 2, 3; 6: all three
    assert low < p < high


# ------------------------------------------------------------------------- campaign statistics


def _o(robot: str, k: int, ok: bool, tick: int) -> RoundOutcome:
    return RoundOutcome(robot, k, ok, tick, 1)


def test_robot_scores_count_a_timeout_as_t_max() -> None:
    # ticks 10, 20, timeout (T_max 100), 30: SR 3/4; costs 10 20 30 100, median 25,
    # P90 at position 2.7 -> 30 + 0.7 * 70 = 79
    s = robot_scores([_o("a", 1, True, 10), _o("a", 2, True, 20), _o("a", 3, False, 100),
                      _o("a", 4, True, 30)], 100)  # fmt: skip
    assert s == pytest.approx({"success_rate": 0.75, "median_ticks": 25.0, "p90_ticks": 79.0})


def _run(
    label: str, seed: int, ticks: dict[str, list[int]], evals: dict[str, list[int]] | None = None
) -> RunRecords:
    training = tuple(_o(r, k, t < 100, t) for r, ts in ticks.items() for k, t in enumerate(ts, start=1))
    evaluation = ()
    if evals:
        evaluation = tuple(_o(r, k, t < 100, t) for r, ts in evals.items() for k, t in enumerate(ts, start=1))
    return RunRecords(label, seed, tuple(ticks), 100, training, evaluation)


def test_campaign_statistics_by_hand() -> None:
    runs = [
        _run("A", 1, {"r0": [10, 30], "r1": [20, 40]}),  # medians r0 20, r1 30
        _run("A", 0, {"r0": [10, 10], "r1": [100, 100]}),  # r1 timed out twice: SR 0, cost 100
        _run("B", 0, {"r0": [50, 50], "r1": [60, 60]}),
        _run("B", 1, {"r0": [50, 70], "r1": [60, 80]}),
    ]
    block = campaign_statistics(runs, resamples=200)
    a = block["labels"]["A"]
    assert a["source"] == "training" and a["seeds"] == [0, 1] and a["strata"] == ["r0", "r1"]
    assert a["scores"]["median_ticks"] == [[10.0, 100.0], [20.0, 30.0]]  # seed order
    assert a["scores"]["success_rate"] == [[1.0, 0.0], [1.0, 1.0]]
    assert a["metrics"]["median_ticks"]["mean"]["value"] == pytest.approx(40.0)
    assert a["metrics"]["median_ticks"]["iqm"]["value"] == pytest.approx(25.0)  # 10 20 30 100 -> 20, 30
    # fewer ticks is better: per robot, A's r0 (10, 20) beats B's (50, 60) in all 4 pairs; A's r1
    # (100, 30) vs B's (60, 70): 30 beats both, 100 neither -> 2/4; mean (1 + 0.5) / 2
    pair = improvement_of(block, "median_ticks", "A", "B")
    assert pair is not None and pair["value"] == pytest.approx(0.75)
    back = improvement_of(block, "median_ticks", "B", "A")
    assert back is not None and back["value"] == pytest.approx(0.25)
    assert back["ci"] == pytest.approx([1 - pair["ci"][1], 1 - pair["ci"][0]])
    # success rate, higher is better: r0 ties everywhere (1/2); r1 A (0, 1) vs B (1, 1): 0 loses
    # twice, 1 ties twice -> 1/4; mean 0.375
    sr = improvement_of(block, "success_rate", "A", "B")
    assert sr is not None and sr["value"] == pytest.approx(0.375)
    ticks_profile = block["profiles"]["median_ticks"]
    # scores 10..100 across both labels: thresholds from 10 - 4.5 to 100 + 4.5 (5 % margins)
    assert ticks_profile["taus"][0] == 5.5 and ticks_profile["taus"][-1] == 104.5
    curve = dict(zip(ticks_profile["taus"], ticks_profile["labels"]["A"]["fraction"], strict=True))
    assert curve[5.5] == 0.0 and curve[104.5] == 1.0  # none below the lowest, all below the top
    # at tau = 5.5 + 44 * 99 / 60 = 78.1: A's r0 (10, 20) both below, r1 (100, 30) one -> (1 + 0.5) / 2
    assert ticks_profile["labels"]["A"]["fraction"][44] == pytest.approx(0.75)
    assert ticks_profile["taus"][44] == pytest.approx(78.1)


def test_evaluation_rollouts_are_used_when_every_run_has_them() -> None:
    with_evals = _run("A", 0, {"r0": [10]}, {"r0": [90, 15]})  # evaluations after rounds 1 and 2
    assert final_evaluation(with_evals) == (2, [_o("r0", 2, True, 15)])
    block = campaign_statistics([with_evals, _run("A", 1, {"r0": [20]}, {"r0": [40, 25]})], resamples=50)
    a = block["labels"]["A"]
    assert a["source"] == "evaluation" and "after round 2" in a["source_text"]
    assert a["scores"]["median_ticks"] == [[15.0], [25.0]]
    mixed = campaign_statistics([with_evals, _run("A", 1, {"r0": [20]})], resamples=50)
    assert mixed["labels"]["A"]["source"] == "training"  # one run without evals: the training records
    assert mixed["labels"]["A"]["scores"]["median_ticks"] == [[10.0], [20.0]]
