"""A campaign's statistics of today's standard (issue #23 item 2), from its cells' records.

Pure: the caller reads the runs; this turns them into per-run score matrices and the JSON-ready
block of campaign.json (`campaign_statistics`), with `shared.metrics.stats`' rliable definitions.

[decision] Runs and tasks. A run is one cell (one seed of a configuration label). A task (a
stratum of the stratified bootstrap) is one robot's start slot: each robot drives its own
start -> goal, at its own distance, so its ticks live on their own scale, exactly what rliable's
per-task strata are for. The score matrix of a label is seeds x robots.

[decision] Scores per (run, robot), every one defined (no missing value to drop):
- `success_rate`: the fraction of the robot's episodes that reached the goal (higher is better);
- `median_ticks`, `p90_ticks`: the median / 90th percentile of its tick cost, a timeout counted as
  T_max (SPEC section 7's tick cost; lower is better). Unlike Table II's completion statistics they
  keep timeouts, so a run that fails is not scored on its few lucky successes.

[decision] Source. A label whose runs all have evaluation rollouts (evals.csv) is scored on the
evaluation episodes after its last evaluated round (the final greedy policy, rliable's "final
performance"); otherwise on its training records, all K rounds (what the paper's tables pool).
The block says which, per label.

Orientation: `stats` treats higher as better, so the tick metrics enter the probability of
improvement and the profiles negated: P(X better than Y) = P(X < Y) + P(X = Y) / 2, and a tick
profile gives the fraction of runs with ticks < tau.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.metrics import stats
from shared.metrics.summary import RoundOutcome, tick_cost

SCORE_METRICS: tuple[str, ...] = ("success_rate", "median_ticks", "p90_ticks")
LOWER_IS_BETTER: frozenset[str] = frozenset({"median_ticks", "p90_ticks"})
PROFILE_POINTS = 61
"""Thresholds per profile: success rate 0..1; ticks from a little below the campaign's lowest
score to a little above its highest (a 5 % margin of the range each side)."""


@dataclass(frozen=True)
class RunRecords:
    """One finished cell's episodes for the statistics."""

    label: str
    seed: int
    robots: tuple[str, ...]
    """Roster order: the strata."""
    max_ticks: int
    training: tuple[RoundOutcome, ...]
    evaluation: tuple[RoundOutcome, ...] = ()
    """evals.csv's episodes (round = the round each followed); empty without."""


def final_evaluation(run: RunRecords) -> tuple[int | None, list[RoundOutcome]]:
    """(the last evaluated round, its episodes); (None, []) without evaluations."""
    if not run.evaluation:
        return None, []
    last = max(o.round for o in run.evaluation)
    return last, [o for o in run.evaluation if o.round == last]


def robot_scores(outcomes: Sequence[RoundOutcome], max_ticks: int) -> dict[str, float]:
    """The three scores of one robot's episodes (ValueError without any)."""
    if not outcomes:
        raise ValueError("a robot without episodes has no score")
    costs = np.asarray([float(tick_cost(o, max_ticks)) for o in outcomes], dtype=np.float64)
    return {
        "success_rate": sum(1 for o in outcomes if o.success) / len(outcomes),
        "median_ticks": float(np.percentile(costs, 50.0)),
        "p90_ticks": float(np.percentile(costs, 90.0)),
    }


def score_matrices(
    runs: Sequence[RunRecords], source: str
) -> tuple[list[str], dict[str, list[list[float]]], list[int]]:
    """(strata, metric -> seeds x robots matrix, seeds) of one label's runs, from `source`
    ("evaluation" or "training"). The strata are the robots every run has, in roster order."""
    ordered = sorted(runs, key=lambda r: r.seed)
    common = [r for r in ordered[0].robots if all(r in run.robots for run in ordered)]
    matrices: dict[str, list[list[float]]] = {name: [] for name in SCORE_METRICS}
    for run in ordered:
        episodes = final_evaluation(run)[1] if source == "evaluation" else list(run.training)
        row = {name: [] for name in SCORE_METRICS}  # type: dict[str, list[float]]
        for robot in common:
            scores = robot_scores([o for o in episodes if o.robot_id == robot], run.max_ticks)
            for name in SCORE_METRICS:
                row[name].append(scores[name])
        for name in SCORE_METRICS:
            matrices[name].append(row[name])
    return common, matrices, [run.seed for run in ordered]


def _source_of(runs: Sequence[RunRecords]) -> tuple[str, str]:
    if all(run.evaluation for run in runs):
        rounds = sorted({final_evaluation(run)[0] or 0 for run in runs})
        episodes = {len(final_evaluation(run)[1]) // max(len(run.robots), 1) for run in runs}
        return "evaluation", (
            f"evaluation rollouts (evals.csv) after round {', '.join(map(str, rounds))}, "
            f"{', '.join(map(str, sorted(episodes)))} greedy episode(s) per robot"
        )
    k = sorted({max((o.round for o in run.training), default=0) for run in runs})
    return "training", f"training records (records.csv), all {', '.join(map(str, k))} rounds"


def _triple(values: tuple[float, float, float]) -> dict[str, Any]:
    return {"value": values[0], "ci": [values[1], values[2]]}


def campaign_statistics(
    runs: Sequence[RunRecords],
    resamples: int = stats.RESAMPLES,
    level: float = stats.LEVEL,
    seed: int = stats.SEED,
) -> dict[str, Any]:
    """The `statistics` block of campaign.json: per label its source, strata, score matrices, IQM
    and mean with stratified-bootstrap CIs; per metric the performance profiles; per metric and
    pair of labels (x before y; P(y better than x) = 1 - P(x better than y)) the probability of
    improvement with its CI. Labels in first-seen order;
    an empty block (`labels` = []) without finished runs."""
    by_label: dict[str, list[RunRecords]] = {}
    for run in runs:
        by_label.setdefault(run.label, []).append(run)
    labels: dict[str, Any] = {}
    strata_of: dict[str, list[str]] = {}
    for label, mine in by_label.items():
        source, text = _source_of(mine)
        strata, matrices, seeds = score_matrices(mine, source)
        strata_of[label] = strata
        block: dict[str, Any] = {"source": source, "source_text": text, "seeds": seeds, "strata": strata,
                                 "scores": matrices, "metrics": {}}  # fmt: skip
        for name in SCORE_METRICS:
            if not strata:
                block["metrics"][name] = None
                continue
            block["metrics"][name] = {
                agg: _triple(stats.interval_estimate(matrices[name], agg, resamples, level, seed))
                for agg in ("iqm", "mean")
            }
        labels[label] = block
    profiles: dict[str, Any] = {}
    improvement: dict[str, list[dict[str, Any]]] = {}
    scored = [label for label in labels if strata_of[label]]
    for name in SCORE_METRICS:
        sign = -1.0 if name in LOWER_IS_BETTER else 1.0
        every = [v for label in scored for row in labels[label]["scores"][name] for v in row]
        if not every:
            continue
        low, high = min(every), max(every)
        pad = (high - low) / 20 or 1.0  # a margin each side: the curves start at 0 and reach 1
        taus = [float(t) for t in np.linspace(low - pad, high + pad, PROFILE_POINTS)]
        if name == "success_rate":
            taus = [float(t) for t in np.linspace(0.0, 1.0, PROFILE_POINTS)]
        curves = {}
        for label in scored:
            data = sign * np.asarray(labels[label]["scores"][name], dtype=np.float64)
            frac, low, high = stats.performance_profile(
                data, [sign * t for t in taus], resamples, level, seed
            )
            curves[label] = {"fraction": frac, "low": low, "high": high}
        rule = "ticks < tau" if sign < 0 else "score > tau"
        profiles[name] = {"taus": taus, "rule": f"fraction of runs x robots with {rule}", "labels": curves}
        pairs = []
        for i, x in enumerate(scored):
            for y in scored[i + 1 :]:
                if strata_of[x] != strata_of[y]:
                    continue
                a = sign * np.asarray(labels[x]["scores"][name], dtype=np.float64)
                b = sign * np.asarray(labels[y]["scores"][name], dtype=np.float64)
                p = stats.improvement_estimate(a, b, resamples, level, seed)
                pairs.append({"x": x, "y": y, **_triple(p)})
        improvement[name] = pairs
    return {
        "definitions": {
            "run": "one cell (a seed of a configuration label)",
            "strata": "robots (start slots): the stratified bootstrap resamples seeds within each robot",
            "scores": {
                "success_rate": "fraction of the robot's episodes that reached the goal (higher is better)",
                "median_ticks": "median tick cost of the robot's episodes, a timeout as T_max "
                "(lower is better)",
                "p90_ticks": "90th percentile of that tick cost (lower is better)",
            },
            "iqm": "mean of the middle 50 % of runs x robots (scipy.stats.trim_mean(x, 0.25))",
            "improvement": "P(X better than Y): Mann-Whitney U / (n m) per robot, ties 1/2, averaged over "
            "robots; for ticks 'better' is fewer",
        },
        "resamples": resamples,
        "level": level,
        "seed": seed,
        "labels": labels,
        "profiles": profiles,
        "improvement": improvement,
    }


def improvement_of(block: Mapping[str, Any], metric: str, x: str, y: str) -> dict[str, Any] | None:
    """P(x better than y) with its CI from a `campaign_statistics` block (the stored pair, or
    1 - the reversed one), or None when the block has neither."""
    for pair in block.get("improvement", {}).get(metric, []):
        if pair["x"] == x and pair["y"] == y:
            return dict(pair)
        if pair["x"] == y and pair["y"] == x:
            low, high = pair["ci"]
            return {"x": x, "y": y, "value": 1.0 - pair["value"], "ci": [1.0 - high, 1.0 - low]}
    return None
