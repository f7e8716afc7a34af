"""Today's statistics for runs x tasks score matrices (Agarwal et al. 2021, "Deep RL at the Edge
of the Statistical Precipice"; the rliable library): IQM, stratified bootstrap intervals,
performance profiles and the probability of improvement.

Pure numpy, seeded, no I/O. A score matrix has one row per run (a seed) and one column per task
(a stratum); `rliable`'s definitions, which this module follows exactly (its repository is
archived, so these few dozen lines live here):

- IQM: `scipy.stats.trim_mean(x, 0.25)` over all runs x tasks: sort, drop floor(0.25 n) values
  at each end, mean of the rest (n = 3 keeps all three, n = 5 the middle three, n = 6 four).
- Stratified bootstrap: each resample draws the runs again, with replacement, within each task
  independently (a task's column keeps its size); the interval is the percentile interval.
- Performance profile: for a threshold tau, the fraction of runs x tasks with score > tau
  (strictly), averaged over tasks; its interval from the stratified bootstrap.
- Probability of improvement P(X > Y): per task the Mann-Whitney U statistic of X against Y over
  n x m (a tie counts 1/2), averaged over tasks; its interval from resampling X and Y
  independently, each within its tasks.

[decision] Orientation: every function here treats higher as better. A metric where lower is
better (completion ticks) is passed negated by the caller: P(X better than Y) is then
P(X < Y) + P(X = Y) / 2, and the profile of -ticks at -tau is the fraction of runs with ticks
< tau (`campaign_stats` does this and says so in its output).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

RESAMPLES = 2_000
"""Bootstrap resamples (rliable's performance-profile default; its intervals use 50,000)."""
LEVEL = 0.95
SEED = 20240917

Matrix = NDArray[np.float64]


def as_matrix(scores: ArrayLike, what: str = "scores") -> Matrix:
    """A (runs x tasks) float matrix; a 1-D sequence is one task. ValueError naming `what` for an
    empty, ragged, >2-D or non-finite input."""
    try:
        data = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: not a runs x tasks matrix of numbers ({exc})") from None
    if data.ndim == 1:
        data = data[:, None]
    if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] == 0:
        raise ValueError(f"{what}: expected a non-empty runs x tasks matrix, got shape {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{what}: every score must be finite, got {data.tolist()}")
    return data


def _trim_mean_last_axis(data: NDArray[np.float64], proportion: float) -> NDArray[np.float64]:
    """scipy.stats.trim_mean along the last axis: floor(proportion * n) cut from each end."""
    n = data.shape[-1]
    cut = int(proportion * n)
    ordered = np.sort(data, axis=-1)
    return np.asarray(ordered[..., cut : n - cut].mean(axis=-1), dtype=np.float64)


def iqm(scores: ArrayLike) -> float:
    """Interquartile mean over all runs x tasks (rliable's `aggregate_iqm`)."""
    data = as_matrix(scores)
    return float(_trim_mean_last_axis(data.reshape(-1), 0.25))


def mean(scores: ArrayLike) -> float:
    """Mean over all runs x tasks (rliable's `aggregate_mean` with equal runs per task)."""
    return float(as_matrix(scores).mean())


def _stratified_resamples(data: Matrix, resamples: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """(resamples, runs, tasks): the runs drawn with replacement within each task independently."""
    runs, tasks = data.shape
    idx = rng.integers(0, runs, size=(resamples, runs, tasks))
    return data[idx, np.arange(tasks)[None, None, :]]


def _check(resamples: int, level: float) -> None:
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")


def _percentile_interval(stats: NDArray[np.float64], level: float) -> tuple[NDArray[np.float64], ...]:
    alpha = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(stats, [alpha, 100.0 - alpha], axis=0)
    return low, high


AGGREGATES: dict[str, Callable[[NDArray[np.float64]], NDArray[np.float64]]] = {
    "iqm": lambda flat: _trim_mean_last_axis(flat, 0.25),
    "mean": lambda flat: np.asarray(flat.mean(axis=-1), dtype=np.float64),
}
"""Aggregate of the flattened runs x tasks (last axis)."""


def interval_estimate(
    scores: ArrayLike,
    aggregate: str = "iqm",
    resamples: int = RESAMPLES,
    level: float = LEVEL,
    seed: int = SEED,
) -> tuple[float, float, float]:
    """(point, low, high): the aggregate and its stratified-bootstrap percentile interval."""
    _check(resamples, level)
    if aggregate not in AGGREGATES:
        raise ValueError(f"aggregate {aggregate!r}: expected one of {', '.join(AGGREGATES)}")
    data = as_matrix(scores)
    func = AGGREGATES[aggregate]
    point = float(func(data.reshape(-1)))
    boot = _stratified_resamples(data, resamples, np.random.default_rng(seed))
    stats = func(boot.reshape(resamples, -1))
    low, high = _percentile_interval(stats, level)
    return point, float(low), float(high)


def profile(scores: ArrayLike, taus: Sequence[float]) -> list[float]:
    """Performance profile: per tau, the fraction of runs with score > tau, averaged over tasks."""
    data = as_matrix(scores)
    tau = np.asarray(taus, dtype=np.float64)
    return [float(v) for v in (data[None, :, :] > tau[:, None, None]).mean(axis=1).mean(axis=1)]


def performance_profile(
    scores: ArrayLike,
    taus: Sequence[float],
    resamples: int = RESAMPLES,
    level: float = LEVEL,
    seed: int = SEED,
) -> tuple[list[float], list[float], list[float]]:
    """(fractions, lows, highs) per tau: the profile and its stratified-bootstrap interval."""
    _check(resamples, level)
    data = as_matrix(scores)
    tau = np.asarray(taus, dtype=np.float64)
    boot = _stratified_resamples(data, resamples, np.random.default_rng(seed))  # (B, runs, tasks)
    stats = (boot[:, None, :, :] > tau[None, :, None, None]).mean(axis=2).mean(axis=2)  # (B, taus)
    low, high = _percentile_interval(stats, level)
    return profile(data, taus), [float(v) for v in low], [float(v) for v in high]


def _poi(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """U / (n m) per task averaged over tasks, for (..., n, tasks) and (..., m, tasks) arrays."""
    gt = (x[..., :, None, :] > y[..., None, :, :]).astype(np.float64)
    eq = (x[..., :, None, :] == y[..., None, :, :]).astype(np.float64)
    per_task = (gt + 0.5 * eq).mean(axis=(-3, -2))  # over the n x m pairs
    return np.asarray(per_task.mean(axis=-1), dtype=np.float64)


def probability_of_improvement(x: ArrayLike, y: ArrayLike) -> float:
    """P(X > Y): per task U / (n m), ties 1/2, averaged over tasks (rliable's definition; its
    special case of identical columns, 0.5, is what the formula gives anyway)."""
    a, b = as_matrix(x, "scores of X"), as_matrix(y, "scores of Y")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"X has {a.shape[1]} tasks and Y {b.shape[1]}: they must share the tasks")
    return float(_poi(a, b))


def improvement_estimate(
    x: ArrayLike, y: ArrayLike, resamples: int = RESAMPLES, level: float = LEVEL, seed: int = SEED
) -> tuple[float, float, float]:
    """(P(X > Y), low, high): X's and Y's runs resampled independently, each within its tasks."""
    _check(resamples, level)
    point = probability_of_improvement(x, y)
    a, b = as_matrix(x, "scores of X"), as_matrix(y, "scores of Y")
    rng = np.random.default_rng(seed)
    boot_a = _stratified_resamples(a, resamples, rng)
    boot_b = _stratified_resamples(b, resamples, rng)
    low, high = _percentile_interval(_poi(boot_a, boot_b), level)
    return point, float(low), float(high)
