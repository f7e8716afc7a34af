"""SPEC section 7 metrics (paper section V-E) on hand-computed records, and the tables."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from fractions import Fraction
from typing import Any

import orjson
import pytest

from shared.metrics.summary import (
    SUMMARY_KEYS,
    RoundOutcome,
    completion_stats,
    early_late_medians,
    early_late_windows,
    improvement_pct,
    lbse,
    per_robot_medians,
    round_medians,
    success_rate,
    summarize,
    worst_decile_cost,
    worst_decile_size,
)
from shared.metrics.tables import (
    MISSING,
    PAPER_MODELS,
    PAPER_RESULTS,
    fmt_number,
    fmt_tick_median,
    table_ii,
    table_iii,
    table_iv,
)

T_MAX = 1000


def ok(tick: int, rnd: int = 1, robot: str = "r0", lower: int = 20) -> RoundOutcome:
    return RoundOutcome(robot_id=robot, round=rnd, success=True, finish_tick=tick, lower_bound=lower)


def timeout(rnd: int = 1, robot: str = "r0", lower: int = 20) -> RoundOutcome:
    return RoundOutcome(robot_id=robot, round=rnd, success=False, finish_tick=T_MAX, lower_bound=lower)


def ticks(values: Sequence[int]) -> list[RoundOutcome]:
    return [ok(v) for v in values]


# ---------------------------------------------------------------- SR and completion statistics


def test_success_rate_counts_all_records_and_is_null_without_any() -> None:
    assert success_rate([ok(40), ok(50), timeout()]) == pytest.approx(2 / 3)
    assert success_rate([timeout()]) == 0.0
    assert success_rate([]) is None


def test_completion_stats_one_value() -> None:
    # n = 1: every percentile is the value itself.
    s = completion_stats(ticks([7]))
    assert s is not None
    assert (s.median, s.p25, s.p75, s.mean, s.p90) == (7.0, 7.0, 7.0, 7.0, 7.0)


def test_completion_stats_two_values() -> None:
    # sorted [10, 20]; linear position (n - 1) q = q: p25 at 0.25 -> 10 + 0.25 * 10 = 12.5,
    # median at 0.5 -> 15, p75 at 0.75 -> 17.5, p90 at 0.9 -> 19; mean 15.
    s = completion_stats(ticks([20, 10]))
    assert s is not None
    assert (s.median, s.p25, s.p75, s.mean, s.p90) == pytest.approx((15, 12.5, 17.5, 15, 19))


def test_completion_stats_three_values() -> None:
    # sorted [1, 2, 3]; positions 2q: p25 at 0.5 -> 1.5, median at 1 -> 2, p75 at 1.5 -> 2.5,
    # p90 at 1.8 -> 2 + 0.8 = 2.8; mean 2.
    s = completion_stats(ticks([3, 1, 2]))
    assert s is not None
    assert (s.median, s.p25, s.p75, s.mean, s.p90) == pytest.approx((2, 1.5, 2.5, 2, 2.8))


def test_completion_stats_iqr_interpolates() -> None:
    # sorted [40, 42, 60, 61]; positions 3q:
    # p25 at 0.75 -> 40 + 0.75 * (42 - 40) = 41.5; median at 1.5 -> (42 + 60) / 2 = 51;
    # p75 at 2.25 -> 60 + 0.25 * (61 - 60) = 60.25; p90 at 2.7 -> 60 + 0.7 = 60.7;
    # mean = 203 / 4 = 50.75.
    s = completion_stats(ticks([61, 40, 60, 42]))
    assert s is not None
    assert (s.median, s.p25, s.p75, s.mean, s.p90) == pytest.approx((51, 41.5, 60.25, 50.75, 60.7))


def test_completion_stats_use_successful_records_only() -> None:
    # The timeout's 1000 is a code, not a completion tick: stats over [30, 50] only.
    s = completion_stats([ok(30), timeout(), ok(50)])
    assert s is not None
    assert (s.median, s.mean) == (40.0, 40.0)
    assert completion_stats([timeout(), timeout()]) is None
    assert completion_stats([]) is None


# ---------------------------------------------------------------- early / late and I_c


def one_per_round(rounds: int) -> list[RoundOutcome]:
    """Round k finishes in 10 k ticks."""
    return [ok(10 * k, rnd=k) for k in range(1, rounds + 1)]


def test_early_late_k30_pools_rounds_1_5_and_26_30() -> None:
    # early = {10, 20, 30, 40, 50} -> 30; late = {260, ..., 300} -> 280.
    early, late = early_late_medians(one_per_round(30), 30)
    assert (early, late) == (30.0, 280.0)
    assert early_late_windows(30) == (range(1, 6), range(26, 31))


def test_early_late_k7_windows_overlap() -> None:
    # min(5, 7) = 5: early rounds 1-5 -> median 30; late rounds 3-7 -> {30..70} -> 50.
    assert early_late_windows(7) == (range(1, 6), range(3, 8))
    assert early_late_medians(one_per_round(7), 7) == (30.0, 50.0)


def test_early_late_k3_windows_coincide() -> None:
    # min(5, 3) = 3: both windows are rounds 1-3 -> {10, 20, 30} -> 20, so I_c = 0 (not null).
    early, late = early_late_medians(one_per_round(3), 3)
    assert (early, late) == (20.0, 20.0)
    assert improvement_pct(early, late) == 0.0


def test_early_late_ignores_timeouts_and_is_null_without_early_successes() -> None:
    # Early window has only timeouts: M_early = null; late = {260..300} -> 280.
    outcomes = [timeout(rnd=k) for k in range(1, 6)] + one_per_round(30)[5:]
    early, late = early_late_medians(outcomes, 30)
    assert early is None
    assert late == 280.0
    assert improvement_pct(early, late) is None
    assert early_late_medians([], 30) == (None, None)
    assert early_late_medians([], 0) == (None, None)


def test_improvement_sign_and_nulls() -> None:
    assert improvement_pct(100.0, 80.0) == pytest.approx(20.0)  # 100 (100 - 80) / 100: faster late
    assert improvement_pct(80.0, 100.0) == pytest.approx(-25.0)  # 100 (80 - 100) / 80: slower late
    assert improvement_pct(98.0, 60.0) == pytest.approx(38.775510)  # the paper's C1: 38.8
    assert improvement_pct(46.0, 78.0) == pytest.approx(-69.565217)  # the paper's C3: -69.6
    assert improvement_pct(0.0, 5.0) is None  # M_early = 0
    assert improvement_pct(None, 5.0) is None
    assert improvement_pct(5.0, None) is None


# ---------------------------------------------------------------- LBSE


def test_lbse_timeout_clamp_and_cap() -> None:
    # 20/40 = 0.5; 20/10 = 2 capped at 1; timeout: y = 0 -> 0; T = 0: 20 / max(0, 1) = 20 -> 1.
    # (0.5 + 1 + 0 + 1) / 4 = 0.625.
    outcomes = [ok(40), ok(10), timeout(), ok(0)]
    assert lbse(outcomes) == pytest.approx(0.625)


def test_lbse_zero_tick_does_not_divide_by_zero() -> None:
    assert lbse([ok(0, lower=1)]) == 1.0  # 1 / max(0, 1) = 1


def test_lbse_only_failures_is_zero_and_no_records_is_null() -> None:
    assert lbse([timeout(), timeout()]) == 0.0  # there are records; none succeeded
    assert lbse([]) is None


def test_lbse_uses_each_records_lower_bound() -> None:
    # (10/40 + 30/40) / 2 = (0.25 + 0.75) / 2 = 0.5
    assert lbse([ok(40, lower=10), ok(40, lower=30)]) == pytest.approx(0.5)


# ---------------------------------------------------------------- WDC_0.10


@pytest.mark.parametrize(
    ("records", "m"),
    [
        (90, 9),  # 90 - floor(81.0) = 9, the paper's m
        (10, 1),  # 10 - 9
        (3, 1),  # 3 - floor(2.7) = 3 - 2
        (30, 3),  # 30 - 27
        (100, 10),  # 100 - 90
        (1, 1),  # 1 - floor(0.9) = 1
        (0, 0),
    ],
)
def test_worst_decile_size(records: int, m: int) -> None:
    assert worst_decile_size(records) == m


def test_worst_decile_size_matches_exact_arithmetic() -> None:
    for n in range(2000):
        assert worst_decile_size(n) == n - math.floor(Fraction(9, 10) * n)


def test_worst_decile_cost_90_records() -> None:
    # ticks 1..90, m = 9: mean of 82..90 = (82 + 90) / 2 = 86.
    assert worst_decile_cost(ticks(list(range(1, 91))), T_MAX) == pytest.approx(86.0)


def test_worst_decile_cost_30_records() -> None:
    # ticks 1..30, m = 3: (28 + 29 + 30) / 3 = 29.
    assert worst_decile_cost(ticks(list(range(1, 31))), T_MAX) == pytest.approx(29.0)


def test_worst_decile_cost_counts_timeout_as_t_max() -> None:
    # 9 successes 10..90 and one timeout, m = 1: the timeout's cost T_max = 1000.
    outcomes = [*ticks([10 * k for k in range(1, 10)]), timeout()]
    assert worst_decile_cost(outcomes, T_MAX) == 1000.0
    # The cost is T_max even if a failed record carried another tick.
    odd = RoundOutcome(robot_id="r0", round=1, success=False, finish_tick=5, lower_bound=20)
    assert worst_decile_cost([odd], 700) == 700.0


def test_worst_decile_cost_three_records_and_empty() -> None:
    # m = 1 for NK = 3: the largest of [5, 9, 7] = 9.
    assert worst_decile_cost(ticks([5, 9, 7]), T_MAX) == 9.0
    assert worst_decile_cost([], T_MAX) is None


# ---------------------------------------------------------------- per-robot and round-wise medians


def test_per_robot_medians_in_roster_order_null_without_success() -> None:
    outcomes = [
        ok(30, robot="a"),
        ok(50, robot="a"),  # a: median (30 + 50) / 2 = 40
        timeout(robot="b"),
        timeout(rnd=2, robot="b"),  # b: no success -> null
        ok(20, robot="c"),  # c: 20
    ]
    medians = per_robot_medians(outcomes, ["c", "a", "b"])
    assert list(medians) == ["c", "a", "b"]
    assert medians == {"c": 20.0, "a": 40.0, "b": None}


def test_per_robot_medians_roster_robot_without_records_and_unlisted_robot() -> None:
    medians = per_robot_medians([ok(10, robot="x")], ["a"])
    assert medians == {"a": None, "x": 10.0}
    assert list(medians) == ["a", "x"]


def test_round_medians_count_timeout_as_t_max() -> None:
    # round 1: [30, 60, 1000 (timeout)] -> 60; round 2: [20, 40, 50] -> 40; round 3: no records.
    outcomes = [
        ok(30, rnd=1, robot="a"),
        ok(60, rnd=1, robot="b"),
        timeout(rnd=1, robot="c"),
        ok(50, rnd=2, robot="a"),
        ok(20, rnd=2, robot="b"),
        ok(40, rnd=2, robot="c"),
    ]
    assert round_medians(outcomes, 3, T_MAX) == [60.0, 40.0, None]


def test_round_medians_timeout_moves_an_even_median() -> None:
    # [40, 1000] -> 520: the timeout is kept in the trace, not dropped.
    assert round_medians([ok(40, robot="a"), timeout(robot="b")], 1, T_MAX) == [520.0]


# ---------------------------------------------------------------- summarize


def small_run() -> list[RoundOutcome]:
    """N = 2, K = 3, L = 20: r0 finishes 40, 30, 20; r1 times out in round 1, then 60, 50."""
    return [
        ok(40, rnd=1, robot="r0"),
        timeout(rnd=1, robot="r1"),
        ok(30, rnd=2, robot="r0"),
        ok(60, rnd=2, robot="r1"),
        ok(20, rnd=3, robot="r0"),
        ok(50, rnd=3, robot="r1"),
    ]


def test_summarize_small_run() -> None:
    s = summarize(small_run(), rounds=3, max_ticks=T_MAX, robot_order=["r0", "r1"])
    assert s["success_rate"] == pytest.approx(5 / 6)
    assert (s["successes"], s["records"]) == (5, 6)
    # successful ticks sorted [20, 30, 40, 50, 60], positions 4q:
    # median 40, p25 at 1 -> 30, p75 at 3 -> 50, p90 at 3.6 -> 50 + 0.6 * 10 = 56, mean 200/5 = 40.
    assert s["median"] == 40.0
    assert s["iqr"] == [30.0, 50.0]
    assert s["mean"] == 40.0
    assert s["p90"] == pytest.approx(56.0)
    # K = 3: both windows are rounds 1-3, so M_early = M_late = 40 and I_c = 0.
    assert (s["early_median"], s["late_median"], s["improvement_pct"]) == (40.0, 40.0, 0.0)
    # (20/40 + 20/30 + 20/20 + 0 + 20/60 + 20/50) / 6 = (0.5 + 2/3 + 1 + 1/3 + 0.4) / 6 = 2.9 / 6.
    assert s["lbse"] == pytest.approx(2.9 / 6)
    # NK = 6: m = 6 - 54 // 10 = 1 -> the timeout, 1000.
    assert s["wdc_10"] == 1000.0
    # r0: [40, 30, 20] -> 30; r1: [60, 50] -> 55.
    assert s["per_robot_median"] == {"r0": 30.0, "r1": 55.0}
    # round 1: [40, 1000] -> 520; round 2: [30, 60] -> 45; round 3: [20, 50] -> 35.
    assert s["round_median"] == [520.0, 45.0, 35.0]


def test_summarize_keys_exactly() -> None:
    s = summarize(small_run(), rounds=3, max_ticks=T_MAX, robot_order=["r0", "r1"])
    expected = [
        "success_rate",
        "successes",
        "records",
        "median",
        "iqr",
        "mean",
        "p90",
        "early_median",
        "late_median",
        "improvement_pct",
        "lbse",
        "wdc_10",
        "per_robot_median",
        "round_median",
    ]
    assert list(s) == expected
    assert list(SUMMARY_KEYS) == expected


def test_summarize_empty_is_all_null_without_exception() -> None:
    s = summarize([], rounds=30, max_ticks=T_MAX, robot_order=["r0", "r1"])
    assert (s["successes"], s["records"]) == (0, 0)
    for key in SUMMARY_KEYS:
        if key not in ("successes", "records", "per_robot_median", "round_median"):
            assert s[key] is None, key
    assert s["per_robot_median"] == {"r0": None, "r1": None}
    assert s["round_median"] == [None] * 30


def test_summarize_no_success_is_null_not_zero() -> None:
    s = summarize([timeout(rnd=1), timeout(rnd=2)], rounds=2, max_ticks=T_MAX, robot_order=["r0"])
    assert s["success_rate"] == 0.0  # defined over the records
    assert s["lbse"] == 0.0  # likewise
    assert s["wdc_10"] == 1000.0
    for key in ("median", "iqr", "mean", "p90", "early_median", "late_median", "improvement_pct"):
        assert s[key] is None, key


def _leaves(value: Any) -> list[Any]:
    if isinstance(value, dict):
        return [leaf for v in value.values() for leaf in _leaves(v)]
    if isinstance(value, list):
        return [leaf for v in value for leaf in _leaves(v)]
    return [value]


@pytest.mark.parametrize("rounds", [3, 30])
def test_summary_is_json_ready_with_plain_python_numbers(rounds: int) -> None:
    s = summarize(small_run(), rounds=rounds, max_ticks=T_MAX, robot_order=["r0", "r1"])
    for leaf in _leaves(s):
        assert leaf is None or type(leaf) in (float, int), (leaf, type(leaf))
    assert json.loads(json.dumps(s, allow_nan=False)) == s
    assert orjson.loads(orjson.dumps(s)) == s


# ---------------------------------------------------------------- tables


PAPER_C1_OURS: dict[str, Any] = {
    "success_rate": 1.0,
    "successes": 90,
    "records": 90,
    "median": 69.0,
    "iqr": [49.25, 87.75],  # quartiles interpolated half-way: printed half-up as the paper does
    "mean": 91.5,
    "p90": 105.8,
    "early_median": 98.0,
    "late_median": 60.0,
    "improvement_pct": 100 * (98 - 60) / 98,
    "lbse": 0.31,
    "wdc_10": 330.0,
    "per_robot_median": {"r0": 57.5, "r1": 80.0, "r2": 46.5},
    "round_median": [],
}


def test_table_ii_renders_known_summary_and_dash_for_null() -> None:
    empty = summarize([], rounds=30, max_ticks=T_MAX, robot_order=["r0", "r1", "r2"])
    text = table_ii({"C1": PAPER_C1_OURS, "X": empty})
    assert "90/90 (100.0)" in text
    assert "69.0 [49.3, 87.8]" in text
    assert "38.8" in text
    lines = {line.split("  ")[0]: line for line in text.splitlines()}
    assert lines["Early"].split()[1:] == ["98", MISSING]
    assert lines["Median [IQR]"].rstrip().endswith(MISSING)
    assert lines["Success (SR %)"].rstrip().endswith(MISSING)


def test_table_ii_reference_rows_fit_100_columns() -> None:
    summaries = {name: PAPER_C1_OURS for name in ("C1", "C2", "C3", "C4")}
    text = table_ii(summaries, reference=True)
    assert max(len(line) for line in text.splitlines()) <= 100
    assert "89/90 (98.9)" in text  # the paper's C2
    assert "-69.6" in text  # the paper's C3 I_c
    assert text.count("  paper") == 7  # one reference row per metric row


def test_table_iii_and_iv() -> None:
    text = table_iii({"C1": PAPER_C1_OURS}, reference=True)
    assert "0.310" in text
    assert "330.0" in text
    labels = dict(zip(["r0", "r1", "r2"], PAPER_MODELS, strict=True))
    iv = table_iv({"C1": PAPER_C1_OURS, "C9": {"per_robot_median": {"r0": None}}}, labels)
    assert iv.splitlines()[0].split() == ["Config.", *PAPER_MODELS]
    assert iv.splitlines()[2].split() == ["C1", "57.5", "80.0", "46.5"]
    assert iv.splitlines()[3].split() == ["C9", MISSING, MISSING, MISSING]


def test_markdown_variants() -> None:
    md = table_ii({"C1": PAPER_C1_OURS}, markdown=True, reference=True)
    assert md.splitlines()[0] == "| Metric | C1 |"
    assert md.splitlines()[1] == "|:---|---:|"
    assert "| Median [IQR] | 69.0 [49.3, 87.8] |" in md
    assert "| *paper* | 69.0 [49.3, 87.8] |" in md
    assert table_iii({"C1": PAPER_C1_OURS}, markdown=True).startswith("| Metric | C1 |")
    assert table_iv(PAPER_RESULTS, markdown=True).splitlines()[2].startswith("| C1 | 57.5 |")


def test_number_formatting() -> None:
    assert fmt_number(49.25, 1) == "49.3"  # half-up, where f"{49.25:.1f}" gives "49.2"
    assert fmt_number(-69.565, 1) == "-69.6"
    assert fmt_number(-0.04, 1) == "0.0"  # no negative zero
    assert fmt_number(0.31, 3) == "0.310"
    assert fmt_number(None, 1) == MISSING
    assert fmt_number(True, 1) == MISSING
    assert fmt_tick_median(98.0) == "98"
    assert fmt_tick_median(98.5) == "98.5"
    assert fmt_tick_median(None) == MISSING
