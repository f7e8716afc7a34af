"""The paper's Tables II-IV as plain text or Markdown, from `metrics.summarize` dicts.

Input: configuration name -> summary (the per-configuration block of `summary.json`), rendered in
the order given. Tables II and III put configurations in columns like the paper's Table II; Table IV
puts configurations in rows and robots in columns like the paper's Table IV. With `reference=True`
each of our rows is followed by the paper's published value (`PAPER_RESULTS`), so a reproduction
and the paper read at a glance; with `difference=True` also by the difference, ours - paper (and
as a % of the paper's value, or in percentage points for the percentages SR and I_c). A missing
value is "–" (SPEC section 10); a configuration the paper does not have gets a blank reference cell.

Rounding is half-up on the shortest decimal form of the float, as the paper prints (an
interpolated quartile 49.25 shows as 49.3, where Python's format would give 49.2).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from decimal import ROUND_HALF_UP, Decimal
from types import MappingProxyType
from typing import Any, TypeGuard

MISSING = "–"
"""A metric with no data (SPEC section 10)."""


PAPER_MODELS: tuple[str, ...] = ("Llama-3.3-70B-Instruct", "Phi-4", "Llama-3.1-70B-Instruct")
"""The paper's LLM backends in roster order (robot i is paired with model i, SPEC section 1)."""


def _paper(
    *,
    successes: int,
    median: float,
    iqr: tuple[float, float],
    mean: float,
    p90: float,
    early: float,
    late: float,
    improvement: float,
    lbse: float,
    wdc: float,
    per_robot: tuple[float, float, float],
) -> Mapping[str, Any]:
    return MappingProxyType(
        {
            "success_rate": successes / 90,
            "successes": successes,
            "records": 90,
            "median": median,
            "iqr": iqr,
            "mean": mean,
            "p90": p90,
            "early_median": early,
            "late_median": late,
            "improvement_pct": improvement,
            "lbse": lbse,
            "wdc_10": wdc,
            "per_robot_median": MappingProxyType(dict(zip(PAPER_MODELS, per_robot, strict=True))),
        }
    )


# The paper's Tables II, III and IV (SPEC section 7): one run per configuration, N = 3, K = 30.
# Same keys as `metrics.summarize` (without the round-wise trace); per-robot medians by model.
PAPER_RESULTS: Mapping[str, Mapping[str, Any]] = MappingProxyType(
    {
        "C1": _paper(
            successes=90, median=69.0, iqr=(49.3, 87.8), mean=91.5, p90=105.8,
            early=98, late=60, improvement=38.8, lbse=0.310, wdc=330.0,
            per_robot=(57.5, 80.0, 46.5),
        ),
        "C2": _paper(
            successes=89, median=56.0, iqr=(48.0, 66.0), mean=72.7, p90=89.2,
            early=87, late=48, improvement=44.8, lbse=0.339, wdc=313.3,
            per_robot=(55.0, 57.0, 48.0),  # Llama-3.1: over its 29 successes
        ),
        "C3": _paper(
            successes=90, median=57.0, iqr=(51.3, 64.0), mean=64.0, p90=89.0,
            early=46, late=78, improvement=-69.6, lbse=0.339, wdc=127.3,
            per_robot=(56.5, 57.0, 56.0),
        ),
        "C4": _paper(
            successes=90, median=42.0, iqr=(40.0, 59.8), mean=56.3, p90=73.2,
            early=57, late=41, improvement=28.1, lbse=0.431, wdc=151.8,
            per_robot=(46.5, 35.0, 54.5),
        ),
    }
)  # fmt: skip


# ---------------------------------------------------------------- cell formatting


def _is_number(value: Any) -> TypeGuard[int | float]:
    return isinstance(value, int | float) and not isinstance(value, bool)


def fmt_number(value: Any, digits: int) -> str:
    """`digits` decimals, half-up; "–" for None or a non-number."""
    if not _is_number(value):
        return MISSING
    exact = Decimal(repr(float(value)))
    rounded = exact.quantize(Decimal(1).scaleb(-digits), rounding=ROUND_HALF_UP)
    if rounded == 0:
        rounded = abs(rounded)  # no "-0.0"
    return f"{rounded:f}"


def fmt_tick_median(value: Any) -> str:
    """Early / late medians: an integer when integral (the paper's "98"), else 1 decimal."""
    if _is_number(value) and float(value).is_integer():
        return str(int(value))
    return fmt_number(value, 1)


def fmt_success(summary: Mapping[str, Any]) -> str:
    """Cell 'successes/records (SR %)', e.g. "89/90 (98.9)"."""
    rate = summary.get("success_rate")
    if not _is_number(rate):
        return MISSING
    return f"{summary.get('successes')}/{summary.get('records')} ({fmt_number(100 * rate, 1)})"


def fmt_median_iqr(summary: Mapping[str, Any]) -> str:
    """Cell 'median [P25, P75]', e.g. "69.0 [49.3, 87.8]"."""
    median = fmt_number(summary.get("median"), 1)
    iqr = summary.get("iqr")
    if median == MISSING or iqr is None:
        return median
    return f"{median} [{fmt_number(iqr[0], 1)}, {fmt_number(iqr[1], 1)}]"


# ---------------------------------------------------------------- grid rendering


def _render(header: Sequence[str], rows: Sequence[Sequence[str]], markdown: bool) -> str:
    """First column left-aligned, the rest right-aligned; a GitHub pipe table when `markdown`."""
    if markdown:
        lines = [
            "| " + " | ".join(header) + " |",
            "|" + "|".join([":---", *(["---:"] * (len(header) - 1))]) + "|",
        ]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
        return "\n".join(lines) + "\n"
    widths = [max(len(r[j]) for r in [header, *rows]) for j in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        first = cells[0].ljust(widths[0])
        rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
        return "  ".join([first, *rest]).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), rule, *(line(r) for r in rows)]) + "\n"


def _paper_label(markdown: bool) -> str:
    # Markdown collapses leading spaces, so the reference row is set off by italics there.
    return "*paper*" if markdown else "  paper"


_Cell = Callable[[Mapping[str, Any]], str]
"""Renders one table cell from one summary."""

_Value = Callable[[Mapping[str, Any]], Any]
"""The number a Δ row compares (None: the row has no difference)."""


def fmt_difference(ours: Any, paper: Any, digits: int, kind: str = "relative") -> str:
    """Δ = ours - paper, signed, `digits` decimals; `relative` adds Δ as a % of the paper's value
    (none when that is 0), `points` marks a difference of two percentages (pp), any other kind
    gives the difference alone; "–" when either value is missing."""
    if not (_is_number(ours) and _is_number(paper)):
        return MISSING
    delta = float(ours) - float(paper)
    text = fmt_number(delta, digits)
    text = text if text.startswith("-") or float(text) == 0 else "+" + text
    if kind == "points":
        return f"{text} pp"
    if kind == "relative" and float(paper) != 0:
        pct = fmt_number(100.0 * delta / abs(float(paper)), 0)
        pct = pct if pct.startswith("-") or float(pct) == 0 else "+" + pct
        return f"{text} ({pct} %)"
    return text


def _difference_label(markdown: bool) -> str:
    return "*Δ ours − paper*" if markdown else "  Δ"


def _metric_table(
    summaries: Mapping[str, Mapping[str, Any]],
    metrics: Sequence[tuple[str, _Cell]],
    reference: bool,
    markdown: bool,
    differences: Sequence[tuple[_Value, int, str] | None] | None = None,
) -> str:
    """Rows = metrics, columns = configurations; a "paper" row under each row when `reference`,
    and a Δ row under that when `differences` gives the row's (value, digits, kind)."""
    names = list(summaries)
    rows: list[list[str]] = []
    for i, (label, cell) in enumerate(metrics):
        rows.append([label, *(cell(summaries[n]) for n in names)])
        if reference:
            rows.append(
                [
                    _paper_label(markdown),
                    *(cell(PAPER_RESULTS[n]) if n in PAPER_RESULTS else "" for n in names),
                ]
            )
            spec = differences[i] if differences is not None else None
            if spec is not None:
                value, digits, kind = spec
                rows.append(
                    [
                        _difference_label(markdown),
                        *(
                            fmt_difference(value(summaries[n]), value(PAPER_RESULTS[n]), digits, kind)
                            if n in PAPER_RESULTS
                            else ""
                            for n in names
                        ),
                    ]
                )
    return _render(["Metric", *names], rows, markdown)


# ---------------------------------------------------------------- the paper's tables


def table_ii(
    summaries: Mapping[str, Mapping[str, Any]],
    *,
    reference: bool = False,
    markdown: bool = False,
    difference: bool = False,
) -> str:
    """Table II, overall performance: SR, median [IQR], mean, P90, early / late medians, I_c.
    `difference` (with `reference`): a Δ row (ours - paper, and as a % of the paper's value;
    SR and I_c in percentage points) under each paper row."""
    metrics: list[tuple[str, _Cell]] = [
        ("Success (SR %)", fmt_success),
        ("Median [IQR]", fmt_median_iqr),
        ("Mean", lambda s: fmt_number(s.get("mean"), 1)),
        ("P90", lambda s: fmt_number(s.get("p90"), 1)),
        ("Early", lambda s: fmt_tick_median(s.get("early_median"))),
        ("Late", lambda s: fmt_tick_median(s.get("late_median"))),
        ("I_c (%)", lambda s: fmt_number(s.get("improvement_pct"), 1)),
    ]
    deltas: list[tuple[_Value, int, str] | None] = [
        (lambda s: _percent(s.get("success_rate")), 1, "points"),
        (lambda s: s.get("median"), 1, "relative"),
        (lambda s: s.get("mean"), 1, "relative"),
        (lambda s: s.get("p90"), 1, "relative"),
        (lambda s: s.get("early_median"), 1, "relative"),
        (lambda s: s.get("late_median"), 1, "relative"),
        (lambda s: s.get("improvement_pct"), 1, "points"),
    ]
    return _metric_table(summaries, metrics, reference, markdown, deltas if difference else None)


def _percent(rate: Any) -> Any:
    return 100.0 * rate if _is_number(rate) else None


def table_iii(
    summaries: Mapping[str, Mapping[str, Any]],
    *,
    reference: bool = False,
    markdown: bool = False,
    difference: bool = False,
) -> str:
    """Table III, complementary summaries: LBSE (higher is better), WDC_0.10 (lower is better);
    `difference` as in `table_ii`."""
    metrics: list[tuple[str, _Cell]] = [
        ("LBSE ↑", lambda s: fmt_number(s.get("lbse"), 3)),
        ("WDC_0.10 (ticks) ↓", lambda s: fmt_number(s.get("wdc_10"), 1)),
    ]
    deltas: list[tuple[_Value, int, str] | None] = [
        (lambda s: s.get("lbse"), 3, "relative"),
        (lambda s: s.get("wdc_10"), 1, "relative"),
    ]
    return _metric_table(summaries, metrics, reference, markdown, deltas if difference else None)


def table_iv(
    summaries: Mapping[str, Mapping[str, Any]],
    labels: Mapping[str, str] | None = None,
    *,
    reference: bool = False,
    markdown: bool = False,
    difference: bool = False,
) -> str:
    """Table IV, per-robot successful medians: rows = configurations, columns = robots.

    Robots appear in roster order (first appearance over the summaries), labelled by
    `labels[robot_id]` (e.g. the model name) when given. With `reference`, the paper's row follows
    each configuration's, matched by roster position (robot i of the paper used PAPER_MODELS[i]).
    """
    labels = labels or {}
    robots: list[str] = []
    for summary in summaries.values():
        for robot in summary.get("per_robot_median") or {}:
            if robot not in robots:
                robots.append(robot)
    rows: list[list[str]] = []
    for name, summary in summaries.items():
        medians = summary.get("per_robot_median") or {}
        rows.append([name, *(fmt_number(medians.get(r), 1) for r in robots)])
        if reference and name in PAPER_RESULTS:
            paper = list(PAPER_RESULTS[name]["per_robot_median"].values())
            rows.append(
                [
                    _paper_label(markdown),
                    *(fmt_number(paper[j], 1) if j < len(paper) else "" for j in range(len(robots))),
                ]
            )
            if difference:
                rows.append(
                    [
                        _difference_label(markdown),
                        *(
                            fmt_difference(medians.get(r), paper[j], 1) if j < len(paper) else ""
                            for j, r in enumerate(robots)
                        ),
                    ]
                )
    return _render(["Config.", *(labels.get(r, r) for r in robots)], rows, markdown)
