"""Data preparation for the report (paper Figures 2-3, Tables II-IV, LLM accounting).

Pure functions, no I/O and no plotting: rows parsed from the run exports (SPEC section 9) go in,
plain values that a renderer draws or prints come out.

- The piecewise-linear vertical scale of the paper's Figure 2: 0-100 ticks occupy 70 % of the
  height, 100-300 ticks the remaining 30 %; values above the top are placed at the upper
  boundary and labelled with their actual value; a timeout is labelled "TO".
- Round traces per robot and the pooled round-wise median (a timeout counted as T_max, SPEC 7).
- Box statistics of the successful ticks (IQR, median, 5th-95th percentile whiskers) and a
  seeded jitter for the points of Figure 3.
- LLM accounting over `llm_calls.jsonl` rows: calls, stages, latency, tokens, parse validity,
  fallbacks, clamped / defaulted fields, errors, HTTP statuses and retries.
- The cross-check of a recomputed summary against a stored `summary.json` block.

Percentiles are numpy's default linear interpolation, as in `shared.metrics`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from contracts import messages as m
from shared.llm.advisor import writer_kind
from shared.metrics.summary import SUMMARY_KEYS, RoundOutcome, round_medians, tick_cost

PAPER_CONFIG_ORDER: tuple[str, ...] = ("C1", "C2", "C3", "C4")
TIMEOUT_LABEL = "TO"


def _fmt_value(value: float) -> str:
    """An integral value without decimals ("644"), otherwise one decimal ("87.5")."""
    return str(int(value)) if float(value).is_integer() else f"{value:.1f}"


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


# ---------------------------------------------------------------- configuration order and labels


def order_configs(names: Iterable[str]) -> list[str]:
    """C1..C4 first in the paper's order, then every other name alphabetically (duplicates kept)."""

    def key(name: str) -> tuple[int, int, str]:
        if name in PAPER_CONFIG_ORDER:
            return (0, PAPER_CONFIG_ORDER.index(name), name)
        return (1, 0, name)

    return sorted(names, key=key)


def describe_config(factors: Mapping[str, Any]) -> str:
    """A short description from the resolved factors of config.json (board, UCB, controller).

    C1 -> "LLM (no shared board) + DQN", C4 -> "LLM + shared board + UCB + Double DQN".
    """
    board = bool(factors.get("board"))
    ucb = bool(factors.get("ucb"))
    controller = str(factors.get("controller", ""))
    writer = writer_kind(factors)
    parts = [f"{writer} + shared board" if board else f"{writer} (no shared board)"]
    if ucb:
        parts.append("UCB")
    learner = {"dqn": "DQN", "double_dqn": "Double DQN"}.get(controller)
    text = " + ".join(parts)
    if learner is not None:
        return f"{text} + {learner}"
    if controller == "rule":
        return f"{text}, regional rule (no DQN)"
    return f"{text}, controller {controller or '?'}"


def robot_labels(roster: Sequence[tuple[str, str]]) -> dict[str, str]:
    """robot_id -> column / legend label: the model name, or "robot_id: model" where models repeat."""
    counts = Counter(model for _, model in roster)
    return {
        robot: (model if model and counts[model] == 1 else f"{robot}: {model}" if model else robot)
        for robot, model in roster
    }


# ---------------------------------------------------------------- records.csv rows


def outcomes_from_records(rows: Iterable[m.RecordRow]) -> list[RoundOutcome]:
    """The metrics' view of records.csv rows (as `shared.exports.read_rows` reads them)."""
    return [
        RoundOutcome(row.robot_id, row.round, row.success, row.finish_tick, row.lower_bound) for row in rows
    ]


def robot_order(roster_ids: Sequence[str], outcomes: Iterable[RoundOutcome]) -> list[str]:
    """Roster order, then any robot that only appears in the records (in order of appearance)."""
    return list(dict.fromkeys([*roster_ids, *(o.robot_id for o in outcomes)]))


# ---------------------------------------------------------------- the piecewise-linear scale


@dataclass(frozen=True)
class Placement:
    """Where one value is drawn on the scaled axis."""

    value: float
    position: float
    clipped: bool
    """The value lies above the top of the scale and is drawn at the upper boundary."""
    label: str | None
    """Its actual value ("644") when clipped, "TO" for a timeout, else None."""


@dataclass(frozen=True)
class ScaleTick:
    value: float
    position: float
    label: str


@dataclass(frozen=True)
class PiecewiseScale:
    """Piecewise-linear map from ticks to a [0, 1] axis position; the paper's Figure 2 scale.

    `breakpoints[j]` maps to `positions[j]`, linearly in between; values above the last
    breakpoint are clipped to the top, values below the first to the bottom.
    """

    breakpoints: tuple[float, ...] = (0.0, 100.0, 300.0)
    positions: tuple[float, ...] = (0.0, 0.7, 1.0)
    tick_steps: tuple[float, ...] = (20.0, 100.0)
    """Major tick spacing within each segment (0, 20, ..., 100, 200, 300 for the paper's)."""

    def __post_init__(self) -> None:
        n = len(self.breakpoints)
        if n < 2 or len(self.positions) != n or len(self.tick_steps) != n - 1:
            raise ValueError("a piecewise scale needs n >= 2 breakpoints, n positions and n - 1 steps")
        if any(b >= a for a, b in zip(self.breakpoints[1:], self.breakpoints, strict=False)):
            raise ValueError(f"breakpoints {self.breakpoints} are not strictly increasing")
        if any(b >= a for a, b in zip(self.positions[1:], self.positions, strict=False)):
            raise ValueError(f"positions {self.positions} are not strictly increasing")
        if any(step <= 0 for step in self.tick_steps):
            raise ValueError(f"tick steps {self.tick_steps} must be positive")

    @property
    def top(self) -> float:
        return self.breakpoints[-1]

    @property
    def top_position(self) -> float:
        return self.positions[-1]

    @property
    def break_values(self) -> tuple[float, ...]:
        """The interior breakpoints, where the axis changes scale (100 for the paper's)."""
        return self.breakpoints[1:-1]

    def forward(self, value: float) -> float:
        """Axis position of `value`, clipped to [positions[0], positions[-1]]."""
        bp, pos = self.breakpoints, self.positions
        if value <= bp[0]:
            return pos[0]
        for j in range(1, len(bp)):
            if value <= bp[j]:
                return pos[j - 1] + (pos[j] - pos[j - 1]) * (value - bp[j - 1]) / (bp[j] - bp[j - 1])
        return pos[-1]

    def inverse(self, position: float) -> float:
        """Tick value at an axis position (within the scale's range)."""
        bp, pos = self.breakpoints, self.positions
        if position <= pos[0]:
            return bp[0]
        for j in range(1, len(pos)):
            if position <= pos[j]:
                return bp[j - 1] + (bp[j] - bp[j - 1]) * (position - pos[j - 1]) / (pos[j] - pos[j - 1])
        return bp[-1]

    def place(self, value: float, timeout: bool = False) -> Placement:
        """Position plus label: "TO" for a timeout, the actual value when above the top."""
        clipped = value > self.top
        position = self.top_position if timeout else self.forward(value)
        label = TIMEOUT_LABEL if timeout else (_fmt_value(value) if clipped else None)
        return Placement(float(value), position, clipped or timeout, label)

    def ticks(self) -> list[ScaleTick]:
        """Major ticks: every step within each segment, each breakpoint included once."""
        values: list[float] = []
        for j, step in enumerate(self.tick_steps):
            lo, hi = self.breakpoints[j], self.breakpoints[j + 1]
            below = math.ceil((hi - lo) / step - 1e-9)  # steps strictly below hi; hi comes once, after
            values += [lo + i * step for i in range(below)]
            values.append(hi)
        unique = sorted(set(values))
        return [ScaleTick(v, self.forward(v), _fmt_value(v)) for v in unique]


PAPER_SCALE = PiecewiseScale()
"""0-100 ticks -> 0-0.7, 100-300 ticks -> 0.7-1.0, ticks at 0, 20, ..., 100, 200, 300."""


# ---------------------------------------------------------------- Figure 2: round traces


@dataclass(frozen=True)
class TracePoint:
    round: int
    ticks: float
    """Tick cost: the finish tick, T_max for a timeout."""
    success: bool
    placement: Placement


def robot_traces(
    outcomes: Sequence[RoundOutcome],
    order: Sequence[str],
    max_ticks: int,
    scale: PiecewiseScale = PAPER_SCALE,
) -> dict[str, list[TracePoint]]:
    """Per robot (in `order`, then any other robot in the records), its points sorted by round."""
    traces: dict[str, list[TracePoint]] = {robot: [] for robot in robot_order(order, outcomes)}
    for o in sorted(outcomes, key=lambda o: o.round):
        cost = float(tick_cost(o, max_ticks))
        traces[o.robot_id].append(
            TracePoint(o.round, cost, o.success, scale.place(cost, timeout=not o.success))
        )
    return traces


def pooled_trace(
    outcomes: Sequence[RoundOutcome],
    rounds: int,
    max_ticks: int,
    scale: PiecewiseScale = PAPER_SCALE,
) -> list[TracePoint]:
    """Round-wise median of the N values per round (a timeout as T_max, SPEC 7), rounds with data.

    A median of T_max or more (a majority of timeouts) is labelled "TO".
    """
    points = []
    for k, median in enumerate(round_medians(outcomes, rounds, max_ticks), start=1):
        if median is None:
            continue
        timeout = median >= max_ticks
        points.append(TracePoint(k, median, not timeout, scale.place(median, timeout=timeout)))
    return points


def stack_levels(points: Iterable[tuple[int, str]]) -> dict[tuple[int, str], int]:
    """For labels at the upper boundary: (round, key) -> 0, 1, 2, ... within each round.

    Keys are taken in the given order, so several clipped values in one round are stacked.
    """
    levels: dict[tuple[int, str], int] = {}
    used: Counter[int] = Counter()
    for rnd, key in points:
        if (rnd, key) not in levels:
            levels[(rnd, key)] = used[rnd]
            used[rnd] += 1
    return levels


# ---------------------------------------------------------------- Figure 3: completion boxes


@dataclass(frozen=True)
class BoxStats:
    """Successful completion ticks of one configuration: box = IQR, whiskers = P5-P95."""

    p5: float
    p25: float
    median: float
    p75: float
    p95: float
    values: tuple[float, ...]
    successes: int
    timeouts: int


def completion_box(outcomes: Sequence[RoundOutcome]) -> BoxStats | None:
    """Box statistics over the successful records (timeouts excluded and counted); None without any."""
    values = [float(o.finish_tick) for o in outcomes if o.success]
    timeouts = sum(1 for o in outcomes if not o.success)
    if not values:
        return None
    return BoxStats(
        p5=_percentile(values, 5.0),
        p25=_percentile(values, 25.0),
        median=_percentile(values, 50.0),
        p75=_percentile(values, 75.0),
        p95=_percentile(values, 95.0),
        values=tuple(values),
        successes=len(values),
        timeouts=timeouts,
    )


def jitter_offsets(count: int, seed: int, half_width: float) -> list[float]:
    """Reproducible horizontal jitter in [-half_width, half_width) for `count` points."""
    rng = np.random.default_rng(seed)
    return [float(x) for x in rng.uniform(-half_width, half_width, size=count)]


# ---------------------------------------------------------------- LLM accounting


@dataclass(frozen=True)
class LlmAccount:
    """Accounting of one group of LLM calls (one robot, or every robot of a configuration)."""

    calls: int
    stages: dict[str, int]
    latency_p50_ms: float | None
    latency_p90_ms: float | None
    prompt_tokens: int
    prompt_tokens_mean: float | None
    completion_tokens: int
    completion_tokens_mean: float | None
    parsed: int
    parsed_pct: float | None
    fallback_default: int
    fallback_previous: int
    clamped_fields: int
    clamped_calls: int
    defaulted_fields: int
    defaulted_calls: int
    errors: int
    top_errors: list[tuple[str, int]]
    http_statuses: dict[str, int]
    """Status code (as text) -> count, over calls that report one (HTTP backends only)."""
    retries: int
    retried_calls: int
    clamped_by_field: dict[str, int] = field(default_factory=dict)
    defaulted_by_field: dict[str, int] = field(default_factory=dict)
    truncated: int = 0
    """Replies the server cut at max_tokens (`truncated` true; rows from before the column: 0)."""

    @property
    def has_http(self) -> bool:
        return bool(self.http_statuses) or self.retries > 0


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _fields(value: Any) -> list[str]:
    if isinstance(value, list | tuple):
        return [str(v) for v in value]
    return []


def account_llm_calls(rows: Sequence[Mapping[str, Any]], top: int = 3) -> LlmAccount:
    """Aggregate llm_calls.jsonl rows; missing or non-numeric cells are left out of the statistic.

    Latency p50 / p90 are numpy linear percentiles; token means are over calls that report them;
    parse validity is the share of calls with `parsed` true.
    """
    latencies = [v for v in (_number(r.get("latency_ms")) for r in rows) if v is not None]
    prompt = [v for v in (_number(r.get("prompt_tokens")) for r in rows) if v is not None]
    completion = [v for v in (_number(r.get("completion_tokens")) for r in rows) if v is not None]
    parsed = sum(1 for r in rows if r.get("parsed") is True)
    fallbacks = Counter(str(r.get("fallback") or "none") for r in rows)
    clamped = [_fields(r.get("clamped")) for r in rows]
    defaulted = [_fields(r.get("defaulted")) for r in rows]
    errors = [str(r["error"]) for r in rows if r.get("error") not in (None, "")]
    statuses = Counter(str(r["http_status"]) for r in rows if r.get("http_status") is not None)
    retries = [int(v) for v in (_number(r.get("retries")) for r in rows) if v is not None]
    return LlmAccount(
        calls=len(rows),
        stages=dict(sorted(Counter(str(r.get("stage") or "?") for r in rows).items())),
        latency_p50_ms=_percentile(latencies, 50.0) if latencies else None,
        latency_p90_ms=_percentile(latencies, 90.0) if latencies else None,
        prompt_tokens=int(sum(prompt)),
        prompt_tokens_mean=math.fsum(prompt) / len(prompt) if prompt else None,
        completion_tokens=int(sum(completion)),
        completion_tokens_mean=math.fsum(completion) / len(completion) if completion else None,
        parsed=parsed,
        parsed_pct=100.0 * parsed / len(rows) if rows else None,
        fallback_default=fallbacks["default"],
        fallback_previous=fallbacks["previous"],
        clamped_fields=sum(len(c) for c in clamped),
        clamped_calls=sum(1 for c in clamped if c),
        defaulted_fields=sum(len(d) for d in defaulted),
        defaulted_calls=sum(1 for d in defaulted if d),
        errors=len(errors),
        top_errors=Counter(errors).most_common(top),
        http_statuses=dict(sorted(statuses.items())),
        retries=sum(retries),
        retried_calls=sum(1 for r in retries if r > 0),
        clamped_by_field=dict(Counter(f for c in clamped for f in c).most_common()),
        defaulted_by_field=dict(Counter(f for d in defaulted for f in d).most_common()),
        truncated=sum(1 for r in rows if r.get("truncated") is True),
    )


def llm_accounting(rows: Sequence[Mapping[str, Any]], order: Sequence[str] = ()) -> dict[str, LlmAccount]:
    """Per robot (roster order, then others in order of appearance) of one configuration's calls."""
    robots = list(dict.fromkeys([*order, *(str(r.get("robot_id")) for r in rows)]))
    return {
        robot: account_llm_calls([r for r in rows if str(r.get("robot_id")) == robot]) for robot in robots
    }


# ---------------------------------------------------------------- summary.json cross-check


def _same(a: Any, b: Any, rel_tol: float) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same(a[k], b[k], rel_tol) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y, rel_tol) for x, y in zip(a, b, strict=True))
    x, y = _number(a), _number(b)
    if x is not None and y is not None:
        return math.isclose(x, y, rel_tol=rel_tol, abs_tol=1e-12)
    return bool(a == b)


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _difference(stored: Any, recomputed: Any, rel_tol: float, first_index: int = 0) -> str:
    """Where two values differ: "[i]: A vs B" for the first differing element of equal-length lists
    (positions counted from `first_index`) or mappings, else "A vs B"."""
    where: str | None = None
    keys: list[Any] = []
    if isinstance(stored, list | tuple) and isinstance(recomputed, list | tuple):
        if len(stored) == len(recomputed):
            keys = [j for j in range(len(stored)) if not _same(stored[j], recomputed[j], rel_tol)]
            where = f"[{keys[0] + first_index}]" if keys else None
    elif (
        isinstance(stored, Mapping) and isinstance(recomputed, Mapping) and stored.keys() == recomputed.keys()
    ):
        keys = [k for k in stored if not _same(stored[k], recomputed[k], rel_tol)]
        where = f"[{keys[0]!r}]" if keys else None
    if where is None:
        return f": {_short(stored)} vs {_short(recomputed)}"
    more = f" (+{len(keys) - 1} more)" if len(keys) > 1 else ""
    return f"{where}: {_short(stored[keys[0]])} vs {_short(recomputed[keys[0]])}{more}"


def summary_mismatches(
    recomputed: Mapping[str, Any], stored: Mapping[str, Any], rel_tol: float = 1e-9
) -> list[str]:
    """Every summary key where a stored summary.json block disagrees with the recomputation.

    One line per key, "key: STORED vs RECOMPUTED"; for a list or mapping its first differing
    element, e.g. "round_median[3]: 85.0 vs 644.0" (rounds counted from 1); a key missing from the
    stored block is reported as such.
    """
    lines = []
    for key in SUMMARY_KEYS:
        if key not in recomputed:
            continue
        if key not in stored:
            lines.append(f"{key}: missing (recomputed {_short(recomputed[key])})")
        elif not _same(recomputed[key], stored[key], rel_tol):
            first = 1 if key == "round_median" else 0
            lines.append(key + _difference(stored[key], recomputed[key], rel_tol, first))
    return lines


# ---------------------------------------------------------------- evaluation episodes (issue #11)


@dataclass(frozen=True)
class EvalPoint:
    """One robot's evaluation episodes after one round, as the evaluation figure draws them."""

    round: int
    """The round the evaluation followed (evals.csv `after_round`)."""
    median: float
    """Median tick cost over the episodes (a timeout counted as T_max, as SPEC 7's trace)."""
    low: float
    high: float
    successes: int
    episodes: int
    placement: Placement


def eval_points(
    outcomes: Sequence[RoundOutcome],
    order: Sequence[str],
    max_ticks: int,
    scale: PiecewiseScale = PAPER_SCALE,
) -> dict[str, list[EvalPoint]]:
    """Per robot (in `order`, then any other), its evaluation points sorted by round; `outcomes`
    are the evaluation episodes with `round` = the round each followed."""
    grouped: dict[str, dict[int, list[RoundOutcome]]] = {robot: {} for robot in robot_order(order, outcomes)}
    for o in outcomes:
        grouped[o.robot_id].setdefault(o.round, []).append(o)
    points: dict[str, list[EvalPoint]] = {}
    for robot, by_round in grouped.items():
        points[robot] = []
        for k in sorted(by_round):
            costs = [float(tick_cost(o, max_ticks)) for o in by_round[k]]
            median = float(np.median(costs))
            successes = sum(1 for o in by_round[k] if o.success)
            timeout = median >= max_ticks
            place = scale.place(median, timeout)
            points[robot].append(EvalPoint(k, median, min(costs), max(costs), successes, len(costs), place))
    return points
