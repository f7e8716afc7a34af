"""Section 7 metrics re-derived from SPEC 7 and 10 and the paper's section V-E (not from
shared/metrics): the summary.json block, the cells of the report's Tables II-IV, and the exact
bootstrap distribution of a mean (to judge the campaign's Monte-Carlo interval against).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal
from typing import Any

WINDOW = 5
MISSING = "–"


@dataclass(frozen=True)
class Record:
    """One robot-round: y, T (T_max on a timeout) and L."""

    robot_id: str
    round: int
    success: bool
    finish_tick: int
    lower_bound: int


def percentile(values: Sequence[float], q: float) -> float:
    """Linear interpolation between order statistics at rank (n - 1) q / 100 (numpy's default)."""
    if not values:
        raise ValueError("percentile of no values")
    ordered = sorted(values)
    rank = (len(ordered) - 1) * q / 100.0
    lo = math.floor(rank)
    hi = min(lo + 1, len(ordered) - 1)
    frac = rank - lo
    return ordered[lo] + frac * (ordered[hi] - ordered[lo])


def _median(values: Sequence[float]) -> float | None:
    return percentile(values, 50.0) if values else None


def cost(r: Record, max_ticks: int) -> int:
    return r.finish_tick if r.success else max_ticks


def summary(records: Sequence[Record], rounds: int, max_ticks: int, roster: Sequence[str]) -> dict[str, Any]:
    """Every SPEC 7 metric of one configuration, keyed as summary.json's block (SPEC 9)."""
    n = len(records)
    wins = [float(r.finish_tick) for r in records if r.success]
    width = min(WINDOW, rounds)
    early = [float(r.finish_tick) for r in records if r.success and r.round <= width]
    late = [float(r.finish_tick) for r in records if r.success and r.round > rounds - width]
    m_early, m_late = _median(early), _median(late)
    improvement = (
        None if m_early is None or m_late is None or m_early == 0 else 100.0 * (m_early - m_late) / m_early
    )
    m = n - (9 * n) // 10  # NK - floor(0.9 NK), exactly
    worst = sorted((cost(r, max_ticks) for r in records), reverse=True)[:m]
    robots = list(dict.fromkeys([*roster, *(r.robot_id for r in records)]))
    return {
        "success_rate": len(wins) / n if n else None,
        "successes": len(wins),
        "records": n,
        "median": _median(wins),
        "iqr": [percentile(wins, 25.0), percentile(wins, 75.0)] if wins else None,
        "mean": math.fsum(wins) / len(wins) if wins else None,
        "p90": percentile(wins, 90.0) if wins else None,
        "early_median": m_early,
        "late_median": m_late,
        "improvement_pct": improvement,
        "lbse": (
            math.fsum(min(1.0, r.lower_bound / max(r.finish_tick, 1)) for r in records if r.success) / n
            if n
            else None
        ),
        "wdc_10": math.fsum(worst) / m if n else None,
        "per_robot_median": {
            robot: _median([float(r.finish_tick) for r in records if r.robot_id == robot and r.success])
            for robot in robots
        },
        "round_median": [
            _median([float(cost(r, max_ticks)) for r in records if r.round == k])
            for k in range(1, rounds + 1)
        ],
    }


def close(a: Any, b: Any, rel: float = 1e-9) -> bool:
    """Equal as JSON values, numbers within `rel` (relative) or 1e-9 (absolute)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(float(a), float(b), rel_tol=rel, abs_tol=1e-9)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(close(x, y, rel) for x, y in zip(a, b, strict=True))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return set(a) == set(b) and all(close(a[k], b[k], rel) for k in a)  # JSON: order is no meaning
    return bool(a == b)


def summary_problems(expected: Mapping[str, Any], stored: Mapping[str, Any], where: str) -> list[str]:
    """Every key where a stored summary block differs from the oracle's (keys must match too)."""
    out = []
    if set(stored) != set(expected):
        out.append(f"{where}: keys {sorted(stored)} != {sorted(expected)}")
    for key, value in expected.items():
        if key in stored and not close(value, stored[key]):
            out.append(f"{where}: {key} = {stored[key]!r}, oracle {value!r}")
    return out


# ------------------------------------------------------------------------------ Tables II-IV


def cell(value: Any, digits: int) -> str:
    """A number with `digits` decimals rounded half-up from its shortest decimal form (the paper
    prints 49.25 as 49.3); "–" for a metric without data."""
    if value is None:
        return MISSING
    quantum = Decimal(1).scaleb(-digits)
    text = f"{Decimal(repr(float(value))).quantize(quantum, rounding=ROUND_HALF_UP):f}"
    return text[1:] if text.startswith("-") and set(text[1:]) <= {"0", "."} else text


def tick_median_cell(value: Any) -> str:
    """Early / late medians: an integer when integral ("98"), else one decimal."""
    if value is not None and float(value).is_integer():
        return str(int(value))
    return cell(value, 1)


def table_cells(s: Mapping[str, Any]) -> dict[str, str]:
    """Row label -> this configuration's cell in the report's Tables II and III."""
    rate = s["success_rate"]
    iqr = s["iqr"]
    median = cell(s["median"], 1)
    success = MISSING if rate is None else f"{s['successes']}/{s['records']} ({cell(100 * rate, 1)})"
    return {
        "Success (SR %)": success,
        "Median [IQR]": median if iqr is None else f"{median} [{cell(iqr[0], 1)}, {cell(iqr[1], 1)}]",
        "Mean": cell(s["mean"], 1),
        "P90": cell(s["p90"], 1),
        "Early": tick_median_cell(s["early_median"]),
        "Late": tick_median_cell(s["late_median"]),
        "I_c (%)": cell(s["improvement_pct"], 1),
        "LBSE ↑": cell(s["lbse"], 3),
        "WDC_0.10 (ticks) ↓": cell(s["wdc_10"], 1),
    }  # fmt: skip


def table_iv_cells(s: Mapping[str, Any]) -> list[str]:
    """Table IV's row of one configuration: per-robot medians in roster order."""
    return [cell(v, 1) for v in s["per_robot_median"].values()]


# ------------------------------------------------------------------------------ bootstrap


def exact_bootstrap(values: Sequence[float]) -> list[tuple[float, float]]:
    """The exact distribution of the mean of n draws with replacement: (mean, probability) sorted
    by mean, enumerating multisets with their multinomial weight (small n only)."""
    n = len(values)
    if not 1 <= n <= 8:
        raise ValueError(f"exact bootstrap enumerates n <= 8 values, got {n}")
    out: Counter[float] = Counter()
    for combo in itertools.combinations_with_replacement(range(n), n):
        weight = math.factorial(n)
        for count in Counter(combo).values():
            weight //= math.factorial(count)
        out[math.fsum(values[i] for i in combo) / n] += weight / n**n
    return sorted(out.items())


def exact_quantile(dist: Sequence[tuple[float, float]], p: float) -> float:
    """The smallest mean whose cumulative probability reaches p."""
    acc = 0.0
    for value, prob in dist:
        acc += prob
        if acc >= p - 1e-15:
            return value
    return dist[-1][0]
