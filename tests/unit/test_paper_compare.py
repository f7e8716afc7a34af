"""Ours against the paper (issue #23 item 7): the Δ rows of Tables II-IV, the paragraph on the
orderings, and the campaign's progress lines with an ETA from measured cell times (item 8).

The paper's values used as expectations are the literals of its Tables II-IV."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pytest

from crossllm.campaign.cells import CellOutcome, CellResult
from crossllm.campaign.executors import Progress
from crossllm.campaign.spec import Cell
from shared.metrics.paper_compare import comparison_paragraph, order_text, pair_agreement
from shared.metrics.tables import fmt_difference, table_ii, table_iii, table_iv


def test_fmt_difference_by_hand() -> None:
    assert fmt_difference(54.0, 69.0, 1) == "-15.0 (-22 %)"  # -15 / 69 = -21.7 %
    assert fmt_difference(0.443, 0.431, 3) == "+0.012 (+3 %)"
    assert fmt_difference(98.9, 100.0, 1, "points") == "-1.1 pp"
    assert fmt_difference(5.0, 0.0, 1) == "+5.0"  # no % of a zero
    assert fmt_difference(42.0, 42.0, 1) == "0.0 (0 %)"
    assert fmt_difference(None, 42.0, 1) == "–"


def test_tables_get_a_difference_row_under_each_paper_row() -> None:
    robots = {"r1": 41.5, "r2": 60.5, "r3": 56.0}
    ours = {"C1": {"success_rate": 1.0, "successes": 90, "records": 90, "median": 54.0, "iqr": [46.25, 64.0],
                   "mean": 58.2, "p90": 85.4, "early_median": 69, "late_median": 45, "improvement_pct": 34.8,
                   "lbse": 0.381, "wdc_10": 105.3, "per_robot_median": robots}}  # fmt: skip
    md = table_ii(ours, reference=True, markdown=True, difference=True)
    rows = [line for line in md.splitlines() if line.startswith("| *Δ")]
    # SR 100 - 100 pp; median 54 - 69; mean 58.2 - 91.5 = -33.3 (-36 %); P90 85.4 - 105.8 = -20.4
    # (-19 %); early 69 - 98 = -29 (-30 %); late 45 - 60 = -15 (-25 %); I_c 34.8 - 38.8 = -4 pp
    assert rows == [
        "| *Δ ours − paper* | 0.0 pp |",
        "| *Δ ours − paper* | -15.0 (-22 %) |",
        "| *Δ ours − paper* | -33.3 (-36 %) |",
        "| *Δ ours − paper* | -20.4 (-19 %) |",
        "| *Δ ours − paper* | -29.0 (-30 %) |",
        "| *Δ ours − paper* | -15.0 (-25 %) |",
        "| *Δ ours − paper* | -4.0 pp |",
    ]
    assert "*Δ" not in table_ii(ours, reference=True, markdown=True), "off unless asked"
    t3 = table_iii(ours, reference=True, markdown=True, difference=True)
    assert "| *Δ ours − paper* | +0.071 (+23 %) |" in t3  # 0.381 - 0.310; 0.071 / 0.310 = 22.9 %
    assert "| *Δ ours − paper* | -224.7 (-68 %) |" in t3  # 105.3 - 330.0
    t4 = table_iv(ours, reference=True, markdown=True, difference=True)
    assert "| *Δ ours − paper* | -16.0 (-28 %) | -19.5 (-24 %) | +9.5 (+20 %) |" in t4  # vs 57.5 80 46.5


def test_orderings_and_pairs() -> None:
    ours = {"C1": 54.0, "C2": 47.0, "C3": 24.0, "C4": 52.0}  # the stub's seed-0 medians
    paper = {"C1": 69.0, "C2": 56.0, "C3": 57.0, "C4": 42.0}
    assert order_text(ours, True) == "C3 (24.0) < C2 (47.0) < C4 (52.0) < C1 (54.0)"
    assert order_text({"A": 1.0, "B": 1.0}, False) == "A (1.0) = B (1.0)"
    # the paper's pairs, best first: C4<C2 C4<C3 C4<C1 C2<C3 C2<C1 C3<C1; ours holds C2<C1, C3<C1, C4<C1
    assert pair_agreement(ours, paper, True) == [
        ("C4", "C2", False), ("C4", "C3", False), ("C4", "C1", True),
        ("C2", "C3", False), ("C2", "C1", True), ("C3", "C1", True),
    ]  # fmt: skip


def test_the_paragraph_says_where_the_ordering_differs_and_what_the_campaign_resolves() -> None:
    medians = {"C3": 24.0, "C4": 52.0, "X": 1.0}  # X: not one of the paper's, left out
    rates = {"C3": 1.0, "C4": 0.9}

    def improvement(x: str, y: str) -> dict[str, Any] | None:
        return {"value": 0.2, "ci": [0.05, 0.4]} if (x, y) == ("C4", "C3") else None

    text = " ".join(
        comparison_paragraph(medians, rates, improvement, source="this campaign", improvement_basis="B")
    )
    assert "this campaign orders C3 (24.0) < C4 (52.0); the paper orders C4 (42.0) < C3 (57.0)." in text
    assert "The fastest differs: C3 here, C4 in the paper." in text
    assert "Of the paper's 1 pairwise ordering, 0 hold here; reversed or tied here: C4 < C3." in text
    assert "P(C4 faster than C3) = 0.20 [0.05, 0.40] (resolved)" in text and " on B," in text
    assert "C3 (100.0) > C4 (90.0) % here" in text
    assert "easy" not in text, "C4's 90 % is under the 95 % that calls the task easy"
    easy = " ".join(comparison_paragraph({"C4": 40.0}, {"C4": 1.0}))
    assert "Both find C4 fastest." in easy and "the open task is easy" in easy
    assert comparison_paragraph({"X": 1.0}, {"X": 1.0}) == []


def _result(key: str, label: str, wall: float, status: str = "done") -> CellResult:
    config, _, seed = key.partition("/s")
    cell = Cell(config=config, seed=int(seed), variant=None)
    summary = {"successes": 9, "records": 9, "median": 30.0} if status == "done" else None
    assert cell.label == label
    return CellResult(cell, key, Path("/nowhere"), CellOutcome(status, summary, None, wall))  # type: ignore[arg-type]


class _Clock:
    now = 0.0

    def __call__(self) -> float:
        return self.now


def test_campaign_progress_lines_and_eta_from_measured_cell_times() -> None:
    out, clock = io.StringIO(), _Clock()
    labels = ["C3", "C3", "C3", "C4", "C4"]
    bar = Progress(5, "camp", True, workers=2, labels=labels, stream=out, clock=clock)
    assert bar.mode == "lines" and bar.eta_s() is None
    clock.now = 4.0
    bar.finished(_result("C3/s0", "C3", 0.0, "skipped (done)"))  # skipped: no time measured
    assert bar.eta_s() is None
    bar.finished(_result("C3/s1", "C3", 4.0))
    # left: C3, C4, C4 at 4 s each (C4 not measured yet: the overall median) over 2 workers
    assert bar.eta_s() == pytest.approx(6.0)
    clock.now = 30.0
    bar.finished(_result("C4/s0", "C4", 20.0))
    assert bar.eta_s() == pytest.approx((4.0 + 20.0) / 2)  # one C3 and one C4 left
    lines = out.getvalue().splitlines()
    assert lines[0] == "  camp   1/5 cells: C3/s0: skipped (done)  [4 s elapsed, ETA ?]"
    assert (
        lines[1]
        == "  camp   2/5 cells: C3/s1: done in 4.0 s, 9/9 successes, median 30.0  [4 s elapsed, ETA 6 s]"
    )
    assert lines[2].endswith("[30 s elapsed, ETA 12 s]") and "\r" not in out.getvalue()
    quiet = io.StringIO()
    silent = Progress(1, "camp", False, labels=["C3"], stream=quiet)
    silent.finished(_result("C3/s0", "C3", 1.0))
    assert quiet.getvalue() == "" and silent.eta_s() == 0.0
