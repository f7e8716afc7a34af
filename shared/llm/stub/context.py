"""Read the machine-readable `<context>` block the prompt builder embeds in the last user message.

Everything is read defensively: a missing or malformed key falls back to a neutral value, and a
prompt without a context block behaves as an initialisation call with the defaults.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from shared.policy.prompts import history_entries
from shared.policy.schema import (
    ACTIONS,
    NUMERIC_FIELDS,
    POLICY_FIELDS,
    POLICY_RANGES,
    Action,
    Policy,
    sanitize_policy,
)


@dataclass(frozen=True)
class PastRound:
    """One completed round of the robot's own history H_i^k."""

    round: int
    policy: Policy | None
    success: bool
    finish_tick: int


@dataclass(frozen=True)
class BestPolicy:
    """A best-so-far policy: the robot's own (`round` set) or the board's (`robot_id` set)."""

    policy: Policy
    finish_tick: int
    round: int | None = None
    robot_id: str | None = None


@dataclass(frozen=True)
class StubContext:
    """What the stub needs from a prompt; defaults describe an initialisation call."""

    stage: str = "init"
    robot_id: str = "robot"
    policy_round: int = 1
    rounds_total: int = 30
    mode: str | None = None
    goal: tuple[float, float] = (10.0, -5.0)
    start_distance: float | None = None
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=lambda: dict(POLICY_RANGES))
    actions: tuple[Action, ...] = ACTIONS
    current_policy: Policy | None = None
    history: tuple[PastRound, ...] = ()
    best_own: BestPolicy | None = None
    best_shared: BestPolicy | None = None
    board_on: bool = False

    @property
    def progress(self) -> float:
        """0 at the first policy round, 1 at the last: lets the writer anneal its step sizes."""
        span = max(self.rounds_total - 1, 1)
        return min(1.0, max(0.0, (self.policy_round - 1) / span))


def _last_user_text(messages: Sequence[Mapping[str, str]]) -> str:
    for message in reversed(messages):
        if message.get("role") == "user":
            return str(message.get("content") or "")
    return str(messages[-1].get("content") or "") if messages else ""


def _context_blocks(text: str) -> list[str]:
    """Every `<context>...</context>` block of `text`, in order, by plain string search (a lazy
    regex over a 48 kB prompt of 24 robots took ~2.6 ms): each block runs to the first closing
    tag after its opening one, surrounding whitespace stripped."""
    blocks, pos = [], 0
    while (start := text.find(_OPEN, pos)) >= 0:
        end = text.find(_CLOSE, start + len(_OPEN))
        if end < 0:
            break
        blocks.append(text[start + len(_OPEN) : end].strip())
        pos = end + len(_CLOSE)
    return blocks


_OPEN, _CLOSE = "<context>", "</context>"


def find_context(messages: Sequence[Mapping[str, str]]) -> dict[str, Any] | None:
    """The JSON object of the last parseable `<context>` block of the last user message."""
    for block in reversed(_context_blocks(_last_user_text(messages))):
        try:
            value = json.loads(block)
        except ValueError:
            continue
        if isinstance(value, dict):
            return value
    return None


def _int(value: Any, default: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return default
    return int(value)


def _float(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def _policy(raw: Any) -> Policy | None:
    """A policy from the context; None unless it is a dict carrying at least one policy field."""
    if not isinstance(raw, Mapping) or not any(name in raw for name in POLICY_FIELDS):
        return None
    return sanitize_policy(raw)[0]


def _ranges(raw: Any) -> dict[str, tuple[float, float]]:
    """The prompt's ranges, intersected with the schema's so an honest reply is never clamped."""
    ranges = dict(POLICY_RANGES)
    if not isinstance(raw, Mapping):
        return ranges
    for name in NUMERIC_FIELDS:
        pair = raw.get(name)
        if not isinstance(pair, Sequence) or isinstance(pair, str) or len(pair) != 2:
            continue
        lo, hi = _float(pair[0]), _float(pair[1])
        if lo is None or hi is None:
            continue
        lo, hi = max(lo, POLICY_RANGES[name][0]), min(hi, POLICY_RANGES[name][1])
        if lo < hi:
            ranges[name] = (lo, hi)
    return ranges


def _actions(raw: Any) -> tuple[Action, ...]:
    if not isinstance(raw, Sequence) or isinstance(raw, str):
        return ACTIONS
    names = {str(item) for item in raw}
    allowed = tuple(action for action in ACTIONS if action.value in names)
    return allowed or ACTIONS


def _history(raw: Any) -> tuple[PastRound, ...]:
    """H_i^k in either form of `llm.prompt_history`: a list of entries (`full`) or the columnar
    table of `history_table` (`table`), which reads back to the same entries."""
    if isinstance(raw, Mapping):
        raw = history_entries(raw)
    if not isinstance(raw, Sequence) or isinstance(raw, str):
        return ()
    rounds = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, Mapping):
            continue
        rounds.append(
            PastRound(
                round=_int(entry.get("round"), i + 1),
                policy=_policy(entry.get("policy")),
                success=entry.get("success") is True,
                finish_tick=_int(entry.get("finish_tick"), 0),
            )
        )
    return tuple(rounds)


def _best(raw: Any) -> BestPolicy | None:
    if not isinstance(raw, Mapping):
        return None
    policy = _policy(raw.get("policy"))
    if policy is None:
        return None
    robot_id = raw.get("robot_id")
    return BestPolicy(
        policy=policy,
        finish_tick=_int(raw.get("finish_tick"), 0),
        round=_int(raw.get("round"), 0) if "round" in raw else None,
        robot_id=str(robot_id) if robot_id is not None else None,
    )


def _best_from_history(history: tuple[PastRound, ...]) -> BestPolicy | None:
    """best_own when the prompt omitted it: the fastest successful round (earliest on ties)."""
    wins = [r for r in history if r.success and r.policy is not None]
    if not wins:
        return None
    best = min(wins, key=lambda r: (r.finish_tick, r.round))
    assert best.policy is not None
    return BestPolicy(policy=best.policy, finish_tick=best.finish_tick, round=best.round)


def read_context(messages: Sequence[Mapping[str, str]]) -> StubContext:
    """The prompt's context block as a StubContext (defaults when absent or malformed)."""
    return context_from(find_context(messages))


def context_from(raw: Mapping[str, Any] | None) -> StubContext:
    """A context block's object (`find_context`) as a StubContext (defaults when absent)."""
    if raw is None:
        return StubContext()
    current = _policy(raw.get("current_policy"))
    stage = raw.get("stage")
    if stage not in ("init", "refine"):
        stage = "refine" if current is not None else "init"
    mode = raw.get("mode")
    goal = raw.get("goal")
    gx, gy = (
        (_float(goal[0]), _float(goal[1]))
        if isinstance(goal, Sequence) and not isinstance(goal, str) and len(goal) == 2
        else (None, None)
    )
    start = raw.get("start")
    history = _history(raw.get("history"))
    return StubContext(
        stage=str(stage),
        robot_id=str(raw.get("robot_id") or "robot"),
        policy_round=max(1, _int(raw.get("policy_round"), 1)),
        rounds_total=max(1, _int(raw.get("rounds_total"), 30)),
        mode=str(mode) if mode is not None else None,
        goal=(gx if gx is not None else 10.0, gy if gy is not None else -5.0),
        start_distance=_float(start.get("distance")) if isinstance(start, Mapping) else None,
        ranges=_ranges(raw.get("ranges")),
        actions=_actions(raw.get("actions")),
        current_policy=current,
        history=history,
        best_own=_best(raw.get("best_own")) or _best_from_history(history),
        best_shared=_best(raw.get("best_shared")),
        board_on=raw.get("board") is not None,
    )
