"""The oracle's section 7 metrics on hand-computed records, its table cells, and the campaign's
bootstrap interval judged against the exact bootstrap distribution (not against a copy of its code).
"""

from __future__ import annotations

import pytest

from shared.metrics.aggregate import bootstrap_ci
from tests.oracle import metrics as om
from tests.oracle.metrics import Record


def _r(robot: str, k: int, t: int | None) -> Record:
    return Record(robot, k, t is not None, t if t is not None else 100, 20)


def test_summary_by_hand() -> None:
    # a: 40, 60, timeout; b: 50, 30, 80 (K = 3, T_max = 100, L = 20)
    recs = [_r("a", 1, 40), _r("a", 2, 60), _r("a", 3, None), _r("b", 1, 50), _r("b", 2, 30), _r("b", 3, 80)]
    s = om.summary(recs, 3, 100, ["b", "a"])
    # successes 30 40 50 60 80: median 50; P25 at rank 1 = 40; P75 at rank 3 = 60;
    # P90 at rank 3.6 = 60 + 0.6 * 20 = 72; mean 260 / 5 = 52
    assert (s["successes"], s["records"], s["success_rate"]) == (5, 6, pytest.approx(5 / 6))
    assert (s["median"], s["iqr"], s["mean"], s["p90"]) == (50.0, [40.0, 60.0], 52.0, pytest.approx(72.0))
    # K = 3 < 10: both windows are rounds 1-3, so early = late = 50 and I_c = 0
    assert (s["early_median"], s["late_median"], s["improvement_pct"]) == (50.0, 50.0, 0.0)
    # LBSE = (20/40 + 20/60 + 20/50 + 20/30 + 20/80) / 6 = 2.15 / 6
    assert s["lbse"] == pytest.approx(2.15 / 6, abs=1e-12)
    assert s["wdc_10"] == 100.0  # m = 6 - floor(5.4) = 1: the timeout, counted as T_max
    assert s["per_robot_median"] == {"b": 50.0, "a": 50.0} and list(s["per_robot_median"]) == ["b", "a"]
    assert s["round_median"] == [45.0, 45.0, 90.0]  # (40, 50), (60, 30), (100 for the timeout, 80)


def test_early_late_and_worst_decile_over_ten_rounds() -> None:
    recs = [_r("a", k, 10 * k) for k in range(1, 11)]
    s = om.summary(recs, 10, 1000, ["a"])
    assert (s["early_median"], s["late_median"]) == (30.0, 80.0)  # rounds 1-5 and 6-10
    assert s["improvement_pct"] == pytest.approx(100 * (30 - 80) / 30)  # -166.67: slower late
    assert s["wdc_10"] == 100.0  # m = 10 - 9 = 1
    thirty = [_r(r, k, 10 * k + i) for i, r in enumerate("xyz") for k in range(1, 31)]
    # NK = 90: m = 90 - 81 = 9, the 9 largest of 10k + i: 300..302, 290..292, 280..282, sum 2619
    assert om.summary(thirty, 30, 1000, ["x", "y", "z"])["wdc_10"] == pytest.approx(2619 / 9)


def test_no_data_is_none_never_zero() -> None:
    s = om.summary([_r("a", 1, None), _r("a", 2, None)], 2, 100, ["a"])
    assert s["success_rate"] == 0.0 and s["lbse"] == 0.0 and s["wdc_10"] == 100.0
    none_keys = ("median", "iqr", "mean", "p90", "early_median", "late_median", "improvement_pct")
    assert all(s[k] is None for k in none_keys)
    assert s["per_robot_median"] == {"a": None} and s["round_median"] == [100.0, 100.0]
    empty = om.summary([], 2, 100, [])
    assert empty["success_rate"] is None and empty["lbse"] is None and empty["wdc_10"] is None


def test_percentile_is_linear_between_order_statistics() -> None:
    assert om.percentile([1.0, 2.0, 3.0, 4.0], 25.0) == 1.75  # rank 0.75
    assert om.percentile([7.0], 90.0) == 7.0
    with pytest.raises(ValueError):
        om.percentile([], 50.0)


def test_close_and_summary_problems() -> None:
    assert om.close({"a": [1.0, None]}, {"a": [1.0 + 1e-12, None]})
    assert not om.close({"a": 1}, {"b": 1}) and not om.close([1.0], [1.0, 2.0]) and not om.close(1.0, 1.001)
    assert om.summary_problems({"x": 1.0, "y": 2}, {"x": 1.5, "y": 2}, "s") == ["s: x = 1.5, oracle 1.0"]
    assert om.summary_problems({"x": 1.0}, {"x": 1.0, "z": 0}, "s") == ["s: keys ['x', 'z'] != ['x']"]


def test_table_cells_round_half_up_like_the_paper() -> None:
    assert [om.cell(v, 1) for v in (49.25, 87.75, 0.05, -0.04, None)] == ["49.3", "87.8", "0.1", "0.0", "–"]
    assert om.cell(0.3105, 3) == "0.311" and om.cell(100.0, 1) == "100.0"
    assert [om.tick_median_cell(v) for v in (98.0, 87.5, None)] == ["98", "87.5", "–"]
    s = om.summary([_r("a", 1, 40), _r("a", 2, 45), _r("b", 1, None), _r("b", 2, 50)], 2, 100, ["a", "b"])
    cells = om.table_cells(s)
    assert cells["Success (SR %)"] == "3/4 (75.0)" and cells["Median [IQR]"] == "45.0 [42.5, 47.5]"
    assert cells["Early"] == "45" and cells["WDC_0.10 (ticks) ↓"] == "100.0" and cells["LBSE ↑"] == "0.336"
    assert om.table_iv_cells(s) == ["42.5", "50.0"]


def test_exact_bootstrap_by_hand() -> None:
    dist = om.exact_bootstrap([1.0, 2.0, 3.0])
    # 27 equally likely resamples; means 1 (1/27), 4/3 (3/27), 5/3 (6/27), 2 (7/27), ...
    assert [m for m, _ in dist] == pytest.approx([1, 4 / 3, 5 / 3, 2, 7 / 3, 8 / 3, 3])
    assert [round(p * 27) for _, p in dist] == [1, 3, 6, 7, 6, 3, 1]
    assert om.exact_quantile(dist, 0.025) == 1.0 and om.exact_quantile(dist, 0.975) == 3.0
    with pytest.raises(ValueError):
        om.exact_bootstrap([1.0] * 9)


@pytest.mark.parametrize(
    "values",
    [[1.0, 2.0, 3.0], [0.3, 1.7, 2.2, 3.9, 4.1, 5.6], [42.0, 40.0, 59.75, 41.0, 73.2, 56.3, 39.5]],
)
def test_the_campaign_bootstrap_interval_matches_the_exact_bootstrap(values: list[float]) -> None:
    """The 10,000-resample percentile interval lies between the exact bootstrap quantiles at
    1.5 % and 3.5 % (low) and 96.5 % and 98.5 % (high): the Monte-Carlo error of a 2.5 %
    quantile from 10,000 draws is sqrt(0.025 * 0.975 / 10,000) = 0.16 %, so this is > 6 sigma."""
    dist = om.exact_bootstrap(values)
    low, high = bootstrap_ci(values)
    assert om.exact_quantile(dist, 0.015) <= low <= om.exact_quantile(dist, 0.035)
    assert om.exact_quantile(dist, 0.965) <= high <= om.exact_quantile(dist, 0.985)
