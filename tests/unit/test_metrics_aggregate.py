"""Kills for the survivors of the first full mutation run of shared/metrics (issue #13 item 3).

The run (all 1,548 metrics mutants, 2026-12-24) left 127 survivors and 49 "no tests". The ones a
behaviour can tell apart are killed here; the rest are equivalent and listed in the closing note
(e.g. `zip(..., strict=None)` after a length check, `dtype=None` on float inputs).

Expected values are literals worked out by hand; the bootstrap intervals are re-derived with numpy's
own Generator and percentile (the definition the docstring states), not with the code under test.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from shared.metrics.aggregate import (
    aggregate_groups,
    aggregate_metric,
    aggregate_summaries,
    bootstrap_ci,
)
from shared.metrics.report_data import (
    PAPER_SCALE,
    PiecewiseScale,
    account_llm_calls,
    describe_config,
    eval_points,
    pooled_trace,
    robot_labels,
    summary_mismatches,
)
from shared.metrics.summary import RoundOutcome, early_late_windows
from shared.metrics.tables import PAPER_MODELS, _paper


def _interval(values: list[float], resamples: int, level: float, seed: int) -> tuple[float, float]:
    """The percentile bootstrap as documented, written out again."""
    data = np.array(values, dtype=np.float64)
    idx = np.random.default_rng(seed).integers(0, len(values), size=(resamples, len(values)))
    means = data[idx].mean(axis=1)
    a = (1.0 - level) / 2.0
    low, high = np.percentile(means, [100.0 * a, 100.0 * (1.0 - a)])
    return float(low), float(high)


# ---------------------------------------------------------------- tables._paper


def test_a_paper_row_is_built_from_its_numbers() -> None:
    """PAPER_RESULTS is built at import, before a mutant is switched on: the builder is tested itself."""
    row = _paper(
        successes=45, median=69.0, iqr=(49.3, 87.8), mean=91.5, p90=105.8, early=98, late=60,
        improvement=38.8, lbse=0.31, wdc=330.0, per_robot=(57.5, 80.0, 46.5),
    )  # fmt: skip
    assert dict(row) == {
        "success_rate": 0.5,  # 45 / 90 records (N = 3 robots x K = 30 rounds)
        "successes": 45,
        "records": 90,
        "median": 69.0,
        "iqr": (49.3, 87.8),
        "mean": 91.5,
        "p90": 105.8,
        "early_median": 98,
        "late_median": 60,
        "improvement_pct": 38.8,
        "lbse": 0.31,
        "wdc_10": 330.0,
        "per_robot_median": dict(zip(PAPER_MODELS, (57.5, 80.0, 46.5), strict=True)),
    }
    assert dict(row["per_robot_median"]) == {
        "Llama-3.3-70B-Instruct": 57.5,
        "Phi-4": 80.0,
        "Llama-3.1-70B-Instruct": 46.5,
    }
    with pytest.raises(TypeError):  # read-only, like the published numbers
        row["median"] = 1.0  # type: ignore[index]
    with pytest.raises(ValueError, match="shorter than argument 1"):  # one median per paper model
        _paper(
            successes=45, median=69.0, iqr=(49.3, 87.8), mean=91.5, p90=105.8, early=98, late=60,
            improvement=38.8, lbse=0.31, wdc=330.0, per_robot=(57.5, 80.0),  # type: ignore[arg-type]
        )  # fmt: skip


# ---------------------------------------------------------------- aggregate


def test_bootstrap_refuses_bad_arguments_with_what_it_got() -> None:
    with pytest.raises(ValueError, match=r"^bootstrap_ci needs at least one value$"):
        bootstrap_ci([])
    with pytest.raises(ValueError, match=r"^resamples must be >= 1, got 0$"):
        bootstrap_ci([1.0, 2.0], resamples=0)
    for level in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match=rf"^level must lie in \(0, 1\), got {level}$"):
            bootstrap_ci([1.0, 2.0], level=level)
    with pytest.raises(ValueError, match=r"^bootstrap_ci needs finite values, got \[1.0, inf\]$"):
        bootstrap_ci([1.0, math.inf])


def test_one_resample_is_allowed_and_gives_its_mean_twice() -> None:
    """resamples = 1: the one resampled mean is both percentiles."""
    (row,) = np.random.default_rng(5).integers(0, 3, size=(1, 3))
    mean = float(np.mean(np.array([0.0, 3.0, 6.0])[row]))
    assert bootstrap_ci([0.0, 3.0, 6.0], resamples=1, seed=5) == (mean, mean)


def test_bootstrap_takes_huge_integers_as_floats() -> None:
    """2**70 is no int64: the values are converted to float64, not kept as Python objects."""
    low, high = bootstrap_ci([0, 2**70], resamples=50, seed=1)
    assert 0.0 <= low <= high <= 2.0**70


@pytest.mark.parametrize(("level", "seed"), [(0.8, 3), (0.5, 11)])
def test_bootstrap_interval_is_the_percentiles_of_the_seeded_resample_means(level: float, seed: int) -> None:
    values = [0.0, 1.0, 3.0, 7.0, 15.0, 31.0, 63.0]  # powers of two minus one: few tied means
    expected = _interval(values, 200, level, seed)
    assert bootstrap_ci(values, resamples=200, level=level, seed=seed) == expected
    assert expected[0] > 0.0 and expected[1] < 63.0  # not the clipped bounds: the percentiles count
    assert bootstrap_ci(values, resamples=200, level=level, seed=seed + 1) != expected  # the seed counts


def test_the_seed_reaches_the_bootstrap_through_every_layer() -> None:
    values = [1.0, 4.0, 9.0, 16.0]
    expected = _interval(values, 32, 0.9, 7)
    metric = aggregate_metric(values, resamples=32, level=0.9, seed=7)
    assert (metric.mean, metric.ci_low, metric.ci_high) == (7.5, *expected)
    summaries = [{"median": v} for v in values]
    aggs = aggregate_summaries(summaries, ("median",), resamples=32, level=0.9, seed=7)
    assert (aggs["median"].ci_low, aggs["median"].ci_high) == expected
    groups = aggregate_groups(
        {"C4": [(3, {"median": 9.0}), (1, {"median": 1.0}), (4, {"median": 16.0}), (2, {"median": 4.0})]},
        ("median",), resamples=32, level=0.9, seed=7,
    )  # fmt: skip
    c4 = groups["C4"]
    assert c4["seeds"] == [1, 2, 3, 4]  # sorted by seed, whatever order the cells finished in
    assert c4["level"] == 0.9 and c4["resamples"] == 32
    assert c4["metrics"]["median"]["values"] == [1.0, 4.0, 9.0, 16.0]
    assert c4["metrics"]["median"]["ci"] == list(expected)


def test_groups_sort_by_seed_not_by_summary() -> None:
    """Sorting the (seed, summary) pairs by the summary (a dict) would fail; by seed it is plain."""
    groups = aggregate_groups({"x": [(2, {"median": 1.0}), (1, {"median": 5.0})]}, ("median",), resamples=8)
    assert groups["x"]["seeds"] == [1, 2]
    assert groups["x"]["metrics"]["median"]["values"] == [5.0, 1.0]


# ---------------------------------------------------------------- summary.json cross-check


def test_mismatch_lines_for_mappings_numbers_strings_and_lists() -> None:
    # a stored mapping where the recomputation has a number: plain "A vs B", not a key lookup
    assert summary_mismatches({"median": 5.0}, {"median": {"a": 1}}) == ["median: {'a': 1} vs 5.0"]
    assert summary_mismatches({"median": {"a": 1}}, {"median": 5.0}) == ["median: 5.0 vs {'a': 1}"]
    # equal strings are the same value; different ones are reported
    assert summary_mismatches({"median": "n/a"}, {"median": "n/a"}) == []
    assert summary_mismatches({"median": "n/a"}, {"median": "x"}) == ["median: 'x' vs 'n/a'"]
    # list positions count from 0 except for round_median (rounds count from 1)
    assert summary_mismatches({"iqr": [1.0, 2.0]}, {"iqr": [1.0, 3.0]}) == ["iqr[1]: 3.0 vs 2.0"]
    assert summary_mismatches({"round_median": [1.0, 2.0]}, {"round_median": [1.0, 3.0]}) == [
        "round_median[2]: 3.0 vs 2.0"
    ]


def test_mismatch_tolerances_relative_and_absolute() -> None:
    assert summary_mismatches({"mean": 100.0}, {"mean": 100.0001}, rel_tol=1e-5) == []
    assert summary_mismatches({"mean": 100.0}, {"mean": 100.0001}, rel_tol=1e-9) == [
        "mean: 100.0001 vs 100.0"
    ]
    assert summary_mismatches({"lbse": 0.0}, {"lbse": 1e-13}) == []  # |diff| <= 1e-12 counts as equal
    assert summary_mismatches({"lbse": 0.0}, {"lbse": 1e-11}) == ["lbse: 1e-11 vs 0.0"]


def test_a_long_value_is_cut_at_80_characters_and_one_of_80_is_kept() -> None:
    eighty = "x" * 78  # repr adds the two quotes: 80 characters
    assert summary_mismatches({"median": 1.0}, {"median": eighty}) == [f"median: '{eighty}' vs 1.0"]
    longer = "y" * 79  # repr 81 characters: 79 kept, then the ellipsis
    cut = ("'" + longer + "'")[:79] + "…"
    assert summary_mismatches({"median": 1.0}, {"median": longer}) == [f"median: {cut} vs 1.0"]


# ---------------------------------------------------------------- LLM accounting


def test_llm_accounting_labels_counts_and_top_errors() -> None:
    rows: list[dict[str, Any]] = [
        {"stage": "refine", "latency_ms": 10.0, "error": "a", "defaulted": ["mission"]},
        {"stage": None, "latency_ms": math.inf, "error": "b", "defaulted": ["mission", "rationale"]},
        {"latency_ms": 30.0, "error": "c"},
        {"stage": "init", "latency_ms": math.nan, "error": "d"},
    ]
    acc = account_llm_calls(rows)
    assert acc.stages == {"?": 2, "init": 1, "refine": 1}
    assert (acc.latency_p50_ms, acc.latency_p90_ms) == (20.0, 28.0)  # of 10 and 30 only
    assert acc.top_errors == [("a", 1), ("b", 1), ("c", 1)]  # three by default
    assert account_llm_calls(rows, top=4).top_errors == [("a", 1), ("b", 1), ("c", 1), ("d", 1)]
    assert acc.defaulted_by_field == {"mission": 2, "rationale": 1}
    assert (acc.defaulted_fields, acc.defaulted_calls) == (3, 2)


# ---------------------------------------------------------------- labels and descriptions


def test_descriptions_of_a_controller_that_is_not_a_learner() -> None:
    assert describe_config({"board": True, "ucb": False}) == "LLM + shared board, controller ?"
    assert describe_config({"board": False, "controller": "llm_tick"}) == (
        "LLM (no shared board), controller llm_tick"
    )


def test_a_robot_without_a_model_is_labelled_by_its_id() -> None:
    assert robot_labels([("r1", ""), ("r2", "m"), ("r3", "m"), ("r4", "solo")]) == {
        "r1": "r1",
        "r2": "r2: m",
        "r3": "r3: m",
        "r4": "solo",
    }


# ---------------------------------------------------------------- traces, windows, the scale


def test_a_round_without_data_is_skipped_and_later_rounds_are_kept() -> None:
    outcomes = [RoundOutcome("r1", 1, True, 40, 10), RoundOutcome("r1", 3, False, 100, 10)]
    points = pooled_trace(outcomes, rounds=3, max_ticks=100)
    assert [(p.round, p.ticks, p.success) for p in points] == [(1, 40.0, True), (3, 100.0, False)]
    assert points[1].placement.label == "TO" and points[0].placement.label is None


def test_no_rounds_no_windows() -> None:
    assert early_late_windows(0) == (range(1, 1), range(1, 1))
    assert list(early_late_windows(0)[0]) == [] and list(early_late_windows(0)[1]) == []


def test_a_placement_keeps_the_value_and_a_clipped_label_keeps_its_decimal() -> None:
    p = PAPER_SCALE.place(50.0)
    assert (p.value, p.position, p.clipped, p.label) == (50.0, 0.35, False, None)  # 0.7 * 50 / 100
    assert PAPER_SCALE.place(644.5).label == "644.5"
    assert PAPER_SCALE.place(644.0).label == "644"


def test_scale_ticks_keep_their_values_and_each_breakpoint_once() -> None:
    assert [(t.value, t.label) for t in PAPER_SCALE.ticks()] == [
        (0.0, "0"), (20.0, "20"), (40.0, "40"), (60.0, "60"), (80.0, "80"),
        (100.0, "100"), (200.0, "200"), (300.0, "300"),
    ]  # fmt: skip
    # 0.3 / 0.1 is 2.9999999999999996 in floats: the steps 0, 0.1, 0.2, then the breakpoint 0.3 once
    scale = PiecewiseScale(breakpoints=(0.0, 0.3), positions=(0.0, 1.0), tick_steps=(0.1,))
    assert [t.label for t in scale.ticks()] == ["0", "0.1", "0.2", "0.3"]


# ---------------------------------------------------------------- evaluation points (issue #11)


def test_eval_points_per_robot_and_round() -> None:
    """r1 after round 5: ticks 30, 50 and a timeout (T_max 100) -> median 50, 2 of 3; r2 after round
    5: two timeouts -> median 100 >= T_max, drawn at the top as "TO"; r1 after round 10: one 20."""
    outcomes = [
        RoundOutcome("r1", 10, True, 20, 8),
        RoundOutcome("r1", 5, True, 50, 8),
        RoundOutcome("r2", 5, False, 100, 9),
        RoundOutcome("r1", 5, True, 30, 8),
        RoundOutcome("r1", 5, False, 100, 8),
        RoundOutcome("r2", 5, False, 100, 9),
    ]
    points = eval_points(outcomes, ["r2", "r1", "r3"], max_ticks=100)
    assert list(points) == ["r2", "r1", "r3"]
    assert points["r3"] == []
    r1 = [(p.round, p.median, p.low, p.high, p.successes, p.episodes) for p in points["r1"]]
    assert r1 == [(5, 50.0, 30.0, 100.0, 2, 3), (10, 20.0, 20.0, 20.0, 1, 1)]
    assert [(p.placement.position, p.placement.label) for p in points["r1"]] == [(0.35, None), (0.14, None)]
    (r2,) = points["r2"]
    assert (r2.round, r2.median, r2.successes, r2.episodes) == (5, 100.0, 0, 2)
    assert (r2.placement.position, r2.placement.clipped, r2.placement.label) == (1.0, True, "TO")


def test_eval_points_median_below_t_max_is_not_a_timeout_and_a_scale_can_be_given() -> None:
    """Episodes 80 and 100 (a timeout at T_max 100): median 90 < 100 is drawn at its place."""
    outcomes = [RoundOutcome("r1", 2, True, 80, 5), RoundOutcome("r1", 2, False, 100, 5)]
    (p,) = eval_points(outcomes, ["r1"], max_ticks=100)["r1"]
    assert (p.median, p.placement.label, p.placement.position) == (90.0, None, pytest.approx(0.63))
    scale = PiecewiseScale(breakpoints=(0.0, 200.0), positions=(0.0, 1.0), tick_steps=(50.0,))
    (q,) = eval_points(outcomes, ["r1"], max_ticks=100, scale=scale)["r1"]
    assert q.placement.position == 0.45  # 90 / 200
    # a robot only in the episodes comes after the order given
    extra = eval_points([RoundOutcome("r9", 1, True, 10, 5)], ["r1"], max_ticks=100)
    assert list(extra) == ["r1", "r9"] and extra["r1"] == []
