"""Mutation-testing kills for shared/metrics (issue #13 item 3): the paper's reference values, the
table cells' half-up rounding and the exact table layouts.

Every expected string and number is a literal worked out by hand (the paper's Tables II-IV for the
reference values; the layout rules of `tables._render` for the grids).
"""

from __future__ import annotations

from typing import Any

import pytest

from contracts import messages as m
from contracts.rows import columns
from shared.exports import parse_csv
from shared.metrics.aggregate import aggregate_metric, bootstrap_ci
from shared.metrics.report_data import (
    PAPER_SCALE,
    PiecewiseScale,
    account_llm_calls,
    outcomes_from_records,
    summary_mismatches,
)
from shared.metrics.summary import RoundOutcome
from shared.metrics.tables import (
    PAPER_MODELS,
    PAPER_RESULTS,
    fmt_median_iqr,
    fmt_number,
    fmt_success,
    fmt_tick_median,
    table_ii,
    table_iii,
    table_iv,
)


def test_paper_reference_values_are_the_published_ones() -> None:
    assert PAPER_MODELS == ("Llama-3.3-70B-Instruct", "Phi-4", "Llama-3.1-70B-Instruct")
    assert list(PAPER_RESULTS) == ["C1", "C2", "C3", "C4"]
    c2 = dict(PAPER_RESULTS["C2"])
    assert c2.pop("success_rate") == 89 / 90
    assert dict(c2.pop("per_robot_median")) == {
        "Llama-3.3-70B-Instruct": 55.0,
        "Phi-4": 57.0,
        "Llama-3.1-70B-Instruct": 48.0,
    }
    assert c2 == {
        "successes": 89,
        "records": 90,
        "median": 56.0,
        "iqr": (48.0, 66.0),
        "mean": 72.7,
        "p90": 89.2,
        "early_median": 87,
        "late_median": 48,
        "improvement_pct": 44.8,
        "lbse": 0.339,
        "wdc_10": 313.3,
    }


def test_cells_round_half_up_and_show_missing_values() -> None:
    assert fmt_number(49.25, 1) == "49.3"  # Python's format would give 49.2
    assert fmt_number(2.25, 1) == "2.3"
    assert fmt_number(-0.04, 1) == "0.0"  # no "-0.0"
    assert fmt_number(2, 0) == "2"
    assert fmt_number(True, 1) == "–"
    assert fmt_number("3", 1) == "–"
    assert fmt_number(None, 3) == "–"
    assert fmt_tick_median(98.0) == "98"
    assert fmt_tick_median(49.25) == "49.3"
    assert fmt_tick_median(None) == "–"
    assert fmt_success({"success_rate": None, "successes": 0, "records": 0}) == "–"
    assert fmt_success({"success_rate": 0.5, "successes": 3, "records": 6}) == "3/6 (50.0)"
    assert fmt_median_iqr({"median": 50.0, "iqr": None}) == "50.0"
    assert fmt_median_iqr({"median": None, "iqr": (1.0, 2.0)}) == "–"


PAPER_TABLE_II = """\
| Metric | C1 | C2 | C3 | C4 |
|:---|---:|---:|---:|---:|
| Success (SR %) | 90/90 (100.0) | 89/90 (98.9) | 90/90 (100.0) | 90/90 (100.0) |
| Median [IQR] | 69.0 [49.3, 87.8] | 56.0 [48.0, 66.0] | 57.0 [51.3, 64.0] | 42.0 [40.0, 59.8] |
| Mean | 91.5 | 72.7 | 64.0 | 56.3 |
| P90 | 105.8 | 89.2 | 89.0 | 73.2 |
| Early | 98 | 87 | 46 | 57 |
| Late | 60 | 48 | 78 | 41 |
| I_c (%) | 38.8 | 44.8 | -69.6 | 28.1 |
"""

PAPER_TABLE_III = """\
| Metric | C1 | C2 | C3 | C4 |
|:---|---:|---:|---:|---:|
| LBSE ↑ | 0.310 | 0.339 | 0.339 | 0.431 |
| WDC_0.10 (ticks) ↓ | 330.0 | 313.3 | 127.3 | 151.8 |
"""

PAPER_TABLE_IV = """\
| Config. | Llama-3.3-70B-Instruct | Phi-4 | Llama-3.1-70B-Instruct |
|:---|---:|---:|---:|
| C1 | 57.5 | 80.0 | 46.5 |
| C2 | 55.0 | 57.0 | 48.0 |
| C3 | 56.5 | 57.0 | 56.0 |
| C4 | 46.5 | 35.0 | 54.5 |
"""


def test_the_paper_tables_in_markdown() -> None:
    assert table_ii(PAPER_RESULTS, markdown=True) == PAPER_TABLE_II
    assert table_iii(PAPER_RESULTS, markdown=True) == PAPER_TABLE_III
    assert table_iv(PAPER_RESULTS, markdown=True) == PAPER_TABLE_IV


def test_plain_table_widths_reference_rows_and_blank_cells() -> None:
    summaries: dict[str, Any] = {"C3": PAPER_RESULTS["C3"], "X": {"lbse": None, "wdc_10": 2.25}}
    # widths: 18 ("WDC_0.10 (ticks) ↓"), 5, 3; first column left, the rest right; lines rstripped
    assert table_iii(summaries, reference=True) == (
        "Metric" + " " * 17 + "C3" + " " * 4 + "X\n"
        + "-" * 18 + "  " + "-" * 5 + "  ---\n"
        + "LBSE ↑" + " " * 14 + "0.339" + " " * 4 + "–\n"
        + "  paper" + " " * 13 + "0.339\n"
        + "WDC_0.10 (ticks) ↓  127.3  2.3\n"
        + "  paper" + " " * 13 + "127.3\n"
    )  # fmt: skip
    assert table_iii(summaries, reference=True, markdown=True) == (
        "| Metric | C3 | X |\n|:---|---:|---:|\n| LBSE ↑ | 0.339 | – |\n| *paper* | 0.339 |  |\n"
        "| WDC_0.10 (ticks) ↓ | 127.3 | 2.3 |\n| *paper* | 127.3 |  |\n"
    )


def test_table_iv_roster_order_labels_and_the_paper_row_by_position() -> None:
    summaries: dict[str, Any] = {
        "C4": {"per_robot_median": {"r0": 40.25, "r1": None}},
        "Y": {"per_robot_median": {"r2": 3, "r3": 1.05}},
        "Z": {"per_robot_median": None},
    }
    assert table_iv(summaries, {"r0": "A"}, reference=True, markdown=True) == (
        "| Config. | A | r1 | r2 | r3 |\n|:---|---:|---:|---:|---:|\n"
        "| C4 | 40.3 | – | – | – |\n| *paper* | 46.5 | 35.0 | 54.5 |  |\n"
        "| Y | – | – | 3.0 | 1.1 |\n| Z | – | – | – | – |\n"
    )
    assert table_iv({"C1": {"per_robot_median": {"r0": 1.0}}}, reference=False) == (
        "Config.   r0\n-------  ---\nC1       1.0\n"  # "r0" right-aligned in 3
    )


def test_piecewise_scale_validation_names_each_rule() -> None:
    rule = r"^a piecewise scale needs n >= 2 breakpoints, n positions and n - 1 steps$"
    with pytest.raises(ValueError, match=rule):
        PiecewiseScale((0.0,), (0.0,), ())  # n = 1
    with pytest.raises(ValueError, match=rule):
        PiecewiseScale((0.0, 10.0, 20.0), (0.0, 1.0), (5.0, 5.0))  # positions short, steps right
    with pytest.raises(ValueError, match=rule):
        PiecewiseScale((0.0, 10.0), (0.0, 1.0), (5.0, 5.0))  # one step too many
    two = PiecewiseScale((0.0, 10.0), (0.0, 1.0), (0.5,))  # n = 2 and a step below 1 are fine
    assert two.forward(5.0) == 0.5
    with pytest.raises(ValueError, match=r"^breakpoints \(0\.0, 0\.0\) are not strictly increasing$"):
        PiecewiseScale((0.0, 0.0), (0.0, 1.0), (5.0,))
    with pytest.raises(ValueError, match=r"^positions \(0\.0, 0\.7, 0\.7\) are not strictly increasing$"):
        PiecewiseScale((0.0, 100.0, 300.0), (0.0, 0.7, 0.7), (20.0, 100.0))
    with pytest.raises(ValueError, match=r"^tick steps \(20\.0, 0\.0\) must be positive$"):
        PiecewiseScale((0.0, 100.0, 300.0), (0.0, 0.7, 1.0), (20.0, 0.0))


def test_paper_scale_inverse_clips_to_the_ends() -> None:
    assert PAPER_SCALE.inverse(1.5) == 300.0  # above the top: the last breakpoint
    assert PAPER_SCALE.inverse(-0.5) == 0.0
    assert PAPER_SCALE.inverse(0.35) == pytest.approx(50.0)  # 0 + 100 * 0.35 / 0.7
    assert PAPER_SCALE.inverse(0.85) == pytest.approx(200.0)  # 100 + 200 * 0.15 / 0.3


def test_records_rows_as_outcomes() -> None:
    header = ",".join(columns(m.RecordRow))
    policy = "9.0,3.0,45.0,10.0,8.0,TURN_ONLY,FORWARD,TURN_AND_FORWARD_SMALL,FORWARD_SMALL"
    lines = [
        f"run,C4,1,r0,m,3,1,41,59.5,7,,,,{policy},llm,,,",
        f"run,C4,1,r1,m,4,true,{2**60 + 1},59.5,1,,,,{policy},llm,,,",
        f"run,C4,1,r2,m,5,0,1000,59.5,2,,,,{policy},llm,,,",
    ]
    rows = parse_csv(m.RecordRow, "\n".join([header, *lines]) + "\n")
    assert outcomes_from_records(rows) == [
        RoundOutcome("r0", 3, True, 41, 7),
        RoundOutcome("r1", 4, True, 2**60 + 1, 1),  # an int stays exact (no float round trip)
        RoundOutcome("r2", 5, False, 1000, 2),
    ]


def test_llm_accounting_leaves_empty_errors_out() -> None:
    rows: list[dict[str, Any]] = [{"error": ""}, {"error": None}, {"error": "boom"}, {"error": "boom"}, {}]
    account = account_llm_calls(rows)
    assert (account.calls, account.errors, account.top_errors) == (5, 2, [("boom", 2)])


def test_summary_mismatch_lines_point_at_the_first_difference() -> None:
    # round_median is counted from 1; a list against a scalar is compared whole
    stored = {"round_median": [1.0, 2.0, 3.0], "per_robot_median": {"a": 1.0, "b": 2.0}, "lbse": [0.5]}
    recomputed = {"round_median": [1.0, 5.0, 6.0], "per_robot_median": {"a": 1.0, "b": 4.0}, "lbse": 0.5}
    assert summary_mismatches(recomputed, stored) == [  # in SUMMARY_KEYS order
        "lbse: [0.5] vs 0.5",
        "per_robot_median['b']: 2.0 vs 4.0",
        "round_median[2]: 2.0 vs 5.0 (+1 more)",
    ]
    long = "x" * 100  # repr is 102 chars: cut to 79 + "…"
    assert summary_mismatches({"lbse": long}, {"lbse": 0.5}) == ["lbse: 0.5 vs '" + "x" * 78 + "…"]


def test_bootstrap_and_aggregate_refusals_and_the_all_none_metric() -> None:
    with pytest.raises(ValueError) as info:
        bootstrap_ci([1.0, 2.0], resamples=0)
    assert str(info.value) == "resamples must be >= 1, got 0"
    agg = aggregate_metric([None, None, None])
    assert (agg.mean, agg.ci_low, agg.ci_high, agg.n, agg.n_total, agg.values) == (
        None, None, None, 0, 3, (None, None, None),
    )  # fmt: skip
