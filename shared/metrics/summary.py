"""The paper's evaluation metrics (section V-E "Primary Metrics and Analysis", SPEC section 7).

Pure functions over the N*K robot-round records of one configuration. Completion statistics use
successful records only; the round-wise trace and the worst-decile cost keep a timeout as T_max.
A metric with no data is None (JSON null), never 0 and never an exception (SPEC section 10).
Percentiles are numpy's default linear interpolation.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

EARLY_LATE_WINDOW = 5
"""Rounds pooled by the early / late medians: rounds 1-5 and 26-30 in the paper (K = 30)."""


@dataclass(frozen=True)
class RoundOutcome:
    """One robot-round record y_i^k, T_i^k, L_i (the metrics' view of a `records.csv` row)."""

    robot_id: str
    round: int
    """1-based round index k."""
    success: bool
    """y_i^k: the robot reached the goal patch in this round."""
    finish_tick: int
    """T_i^k; T_max for a timeout."""
    lower_bound: int
    """L_i = max(1, ceil(d_i^0 / 3)), the optimistic movement lower bound."""


@dataclass(frozen=True)
class CompletionStats:
    """Distribution of the successful completion ticks (paper Table II)."""

    median: float
    p25: float
    p75: float
    mean: float
    p90: float


def _percentile(values: Sequence[float], q: float) -> float:
    # numpy's default method="linear": position (n - 1) q / 100 between the order statistics.
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def _median(values: Sequence[float]) -> float | None:
    return _percentile(values, 50.0) if values else None


def _successful_ticks(outcomes: Iterable[RoundOutcome]) -> list[float]:
    return [float(o.finish_tick) for o in outcomes if o.success]


def tick_cost(outcome: RoundOutcome, max_ticks: int) -> int:
    """T for a success, T_max for a timeout (paper: "including a timeout as T_max")."""
    return outcome.finish_tick if outcome.success else max_ticks


def success_rate(outcomes: Sequence[RoundOutcome]) -> float | None:
    """eq. (success_rate): SR = (1 / NK) sum_i sum_k y_i^k; None without records."""
    if not outcomes:
        return None
    return sum(1 for o in outcomes if o.success) / len(outcomes)


def completion_stats(outcomes: Sequence[RoundOutcome]) -> CompletionStats | None:
    """Median, IQR [P25, P75], mean and P90 of the successful ticks; None without a success."""
    ticks = _successful_ticks(outcomes)
    if not ticks:
        return None
    return CompletionStats(
        median=_percentile(ticks, 50.0),
        p25=_percentile(ticks, 25.0),
        p75=_percentile(ticks, 75.0),
        mean=math.fsum(ticks) / len(ticks),
        p90=_percentile(ticks, 90.0),
    )


def early_late_windows(rounds: int) -> tuple[range, range]:
    """The first and last min(5, K) rounds (1-based); they overlap when K < 10 (SPEC section 10)."""
    width = min(EARLY_LATE_WINDOW, max(rounds, 0))
    return range(1, width + 1), range(rounds - width + 1, rounds + 1)


def early_late_medians(outcomes: Sequence[RoundOutcome], rounds: int) -> tuple[float | None, float | None]:
    """(M_early, M_late): medians of the successful records pooled over the early / late windows."""
    early, late = early_late_windows(rounds)
    m_early = _median(_successful_ticks(o for o in outcomes if o.round in early))
    m_late = _median(_successful_ticks(o for o in outcomes if o.round in late))
    return m_early, m_late


def improvement_pct(early_median: float | None, late_median: float | None) -> float | None:
    """eq. (early_late_improvement): I_c = 100 (M_early - M_late) / M_early; > 0 = fewer ticks late.

    None when either median is missing or M_early = 0 (SPEC section 10).
    """
    if early_median is None or late_median is None or early_median == 0:
        return None
    return 100.0 * (early_median - late_median) / early_median


def lbse(outcomes: Sequence[RoundOutcome]) -> float | None:
    """eq. (lbse): (1 / NK) sum y min(1, L_i / max(T, 1)); None without records."""
    if not outcomes:
        return None
    terms = [min(1.0, o.lower_bound / max(o.finish_tick, 1)) for o in outcomes if o.success]
    return math.fsum(terms) / len(outcomes)


def worst_decile_size(records: int) -> int:
    """m = NK - floor(0.90 NK), with integer arithmetic so 0.9 * NK's rounding cannot bite."""
    return records - (9 * records) // 10


def worst_decile_cost(outcomes: Sequence[RoundOutcome], max_ticks: int) -> float | None:
    """eq. (worst_decile_cost): mean of the m largest tick costs, a timeout as T_max."""
    if not outcomes:
        return None
    m = worst_decile_size(len(outcomes))
    costs = sorted((tick_cost(o, max_ticks) for o in outcomes), reverse=True)
    return math.fsum(float(c) for c in costs[:m]) / m


def per_robot_medians(
    outcomes: Sequence[RoundOutcome], robot_order: Sequence[str]
) -> dict[str, float | None]:
    """Median successful ticks per robot (paper Table IV), in roster order; None without a success.

    A robot present in the records but not in the roster follows, in order of first appearance,
    so no record is silently dropped.
    """
    order = list(dict.fromkeys([*robot_order, *(o.robot_id for o in outcomes)]))
    return {robot: _median(_successful_ticks(o for o in outcomes if o.robot_id == robot)) for robot in order}


def round_medians(outcomes: Sequence[RoundOutcome], rounds: int, max_ticks: int) -> list[float | None]:
    """Round-wise trace: per round 1..K the median of the N values, a timeout kept at T_max."""
    return [
        _median([float(tick_cost(o, max_ticks)) for o in outcomes if o.round == k])
        for k in range(1, rounds + 1)
    ]


SUMMARY_KEYS: tuple[str, ...] = (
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
)
"""The keys of `summarize`, the per-configuration block of `summary.json` (SPEC section 9)."""


def summarize(
    outcomes: Sequence[RoundOutcome],
    rounds: int,
    max_ticks: int,
    robot_order: Sequence[str],
) -> dict[str, Any]:
    """Every section 7 metric of one configuration as a JSON-ready dict (plain floats, None)."""
    stats = completion_stats(outcomes)
    early, late = early_late_medians(outcomes, rounds)
    return {
        "success_rate": success_rate(outcomes),
        "successes": sum(1 for o in outcomes if o.success),
        "records": len(outcomes),
        "median": stats.median if stats else None,
        "iqr": [stats.p25, stats.p75] if stats else None,
        "mean": stats.mean if stats else None,
        "p90": stats.p90 if stats else None,
        "early_median": early,
        "late_median": late,
        "improvement_pct": improvement_pct(early, late),
        "lbse": lbse(outcomes),
        "wdc_10": worst_decile_cost(outcomes, max_ticks),
        "per_robot_median": per_robot_medians(outcomes, robot_order),
        "round_median": round_medians(outcomes, rounds, max_ticks),
    }
