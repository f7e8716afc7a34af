"""Across-seed aggregation of the section 7 metrics (campaigns: configurations x seeds).

Pure functions, no I/O. Per configuration (and factor variant) and per scalar metric: the mean over
seeds and a 95 % percentile bootstrap confidence interval of that mean (B resamples of the seeds
with replacement, a seeded numpy Generator, so the same inputs always give the same interval).
A seed whose metric is None (no data, SPEC section 10) is left out and the count of seeds used is
reported; with one seed the interval collapses to [x, x] and is flagged `single_seed`; with none
the mean and interval are None.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

SCALAR_METRICS: tuple[str, ...] = (
    "success_rate",
    "median",
    "mean",
    "p90",
    "early_median",
    "late_median",
    "improvement_pct",
    "lbse",
    "wdc_10",
)
"""The `summarize` keys aggregated across seeds (every scalar section 7 metric)."""

BOOTSTRAP_RESAMPLES = 10_000
CONFIDENCE_LEVEL = 0.95
BOOTSTRAP_SEED = 20240917
"""Fixed seed of the bootstrap Generator: campaign reports are reproducible byte for byte."""


@dataclass(frozen=True)
class MetricAggregate:
    """One metric of one configuration across seeds."""

    mean: float | None
    """Mean over the seeds with a value; None when no seed has one."""
    ci_low: float | None
    ci_high: float | None
    """Percentile bootstrap interval of the mean; [x, x] with one seed, None with none."""
    n: int
    """Seeds that contributed (metric not None)."""
    n_total: int
    """Seeds aggregated, including those whose metric was None."""
    values: tuple[float | None, ...]
    """The per-seed values, in seed order (None kept), for tables and plots."""

    @property
    def single_seed(self) -> bool:
        """A one-seed interval is degenerate: it says nothing about seed-to-seed spread."""
        return self.n == 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "ci": None if self.ci_low is None else [self.ci_low, self.ci_high],
            "n": self.n,
            "n_total": self.n_total,
            "single_seed": self.single_seed,
            "values": list(self.values),
        }


def bootstrap_ci(
    values: Sequence[float],
    resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = CONFIDENCE_LEVEL,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of `values` (resampled with replacement).

    Draws a (resamples x n) index matrix from `np.random.default_rng(seed)`, takes each row's
    mean and returns the (1 - level) / 2 and (1 + level) / 2 percentiles (numpy's linear
    interpolation). Equal values (and a single value) give exactly [v, v]; the bounds are clipped
    to [min, max] of the values, where every resampled mean lies but for float rounding.
    """
    if not values:
        raise ValueError("bootstrap_ci needs at least one value")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    data = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(data)):
        raise ValueError(f"bootstrap_ci needs finite values, got {list(values)}")
    lo_v, hi_v = float(data.min()), float(data.max())
    if lo_v == hi_v:
        return lo_v, hi_v
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, data.size, size=(resamples, data.size))
    means = data[idx].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    low, high = np.percentile(means, [100.0 * alpha, 100.0 * (1.0 - alpha)])
    return min(max(float(low), lo_v), hi_v), min(max(float(high), lo_v), hi_v)


def aggregate_metric(
    values: Sequence[float | int | None],
    resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = CONFIDENCE_LEVEL,
    seed: int = BOOTSTRAP_SEED,
) -> MetricAggregate:
    """Mean and bootstrap interval of one metric's per-seed values; None values are excluded."""
    kept = [float(v) for v in values if v is not None]
    as_floats = tuple(None if v is None else float(v) for v in values)
    if not kept:
        return MetricAggregate(None, None, None, 0, len(values), as_floats)
    mean = math.fsum(kept) / len(kept)
    if len(set(kept)) == 1:
        mean = kept[0]  # fsum / n can miss v by an ulp; equal seeds mean exactly v
    low, high = bootstrap_ci(kept, resamples, level, seed)
    return MetricAggregate(mean, low, high, len(kept), len(values), as_floats)


def aggregate_summaries(
    summaries: Sequence[Mapping[str, Any]],
    metrics: Sequence[str] = SCALAR_METRICS,
    resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = CONFIDENCE_LEVEL,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, MetricAggregate]:
    """Each metric across the per-seed `summarize` dicts of one configuration (a missing key = None)."""
    return {
        name: aggregate_metric([s.get(name) for s in summaries], resamples, level, seed) for name in metrics
    }


def aggregate_groups(
    groups: Mapping[str, Sequence[tuple[int, Mapping[str, Any]]]],
    metrics: Sequence[str] = SCALAR_METRICS,
    resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = CONFIDENCE_LEVEL,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, dict[str, Any]]:
    """JSON-ready aggregate per group label: {label: {"seeds": [...], "metrics": {name: {...}}}}.

    `groups` maps a configuration label (e.g. `C4` or `C4-c2.8`) to its (seed, summary) pairs;
    seeds are sorted so the result does not depend on the order cells finished in.
    """
    out: dict[str, dict[str, Any]] = {}
    for label, pairs in groups.items():
        ordered = sorted(pairs, key=lambda pair: pair[0])
        aggs = aggregate_summaries([s for _, s in ordered], metrics, resamples, level, seed)
        out[label] = {
            "seeds": [cell_seed for cell_seed, _ in ordered],
            "resamples": resamples,
            "level": level,
            "metrics": {name: agg.to_dict() for name, agg in aggs.items()},
        }
    return out
