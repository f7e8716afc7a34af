"""The data a policy prompt is built from (SPEC section 3): the `<context>` block's content.

The LLM reads it rendered (shared/policy/prompts.py writes it into the prompt as JSON, after the
prose); a writer that reads data instead of text, the rule-based advisor (shared/llm/rule.py),
gets the very same dict alongside the messages (`LlmRequest.context`), so both read one thing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from contracts import messages as m
from shared.policy.schema import ACTIONS, POLICY_RANGES, PlatformCaps
from shared.robot.board import Board, best_dict, summary_dict
from shared.robot.ucb import Arm


def effective_ranges(platform: Mapping[str, Any] | None) -> dict[str, tuple[float, float]]:
    """The numeric ranges this robot may run: the schema's, capped by its platform if it has one."""
    if platform is None:
        return dict(POLICY_RANGES)
    return PlatformCaps(float(platform["max_step"]), float(platform["max_turn_deg"])).ranges()


def init_context(
    *,
    robot_id: str,
    model: str,
    rounds_total: int,
    goal: tuple[int, int],
    world: Mapping[str, Any],
    start: Mapping[str, float],
    platform: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The data of the initialisation prompt (its `<context>` block): what the LLM reads, as
    data, for a writer that reads data (the rule-based advisor, shared/llm/rule.py)."""
    return {
        "stage": "init",
        "robot_id": robot_id,
        "model": model,
        "policy_round": 1,
        "rounds_total": rounds_total,
        "mode": None,
        "goal": list(goal),
        "start": dict(start),
        "world": dict(world),
        "ranges": {k: list(v) for k, v in effective_ranges(platform).items()},
        "actions": [a.value for a in ACTIONS],
        "current_policy": None,
        "history": [],
        "best_own": None,
        "best_shared": None,
        "board": None,
        **({"platform": dict(platform)} if platform is not None else {}),
    }


def refine_context(
    *,
    robot_id: str,
    model: str,
    policy_round: int,
    rounds_total: int,
    goal: tuple[int, int],
    world: Mapping[str, Any],
    start: Mapping[str, float],
    current_policy: Mapping[str, Any],
    history: Sequence[Mapping[str, Any]],
    best_own: m.BestRecordMsg | None,
    board: Board | None,
    mode: Arm | None,
    platform: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The data of a refinement prompt (its `<context>` block, in the `full` form): H^k, theta^k,
    B^k and z^{k+1} as data, for a writer that reads data (the rule-based advisor)."""
    entries = [summary_dict(e) for e in board.entries] if board is not None else None
    return {
        "stage": "refine",
        "robot_id": robot_id,
        "model": model,
        "policy_round": policy_round,
        "rounds_total": rounds_total,
        "mode": mode.value if mode else None,
        "goal": list(goal),
        "start": dict(start),
        "world": dict(world),
        "ranges": {k: list(v) for k, v in effective_ranges(platform).items()},
        "actions": [a.value for a in ACTIONS],
        "current_policy": dict(current_policy),
        "history": [dict(h) for h in history],
        "best_own": best_dict(best_own),
        "best_shared": best_dict(board.best_shared) if board else None,
        "board": entries,
        **({"platform": dict(platform)} if platform is not None else {}),
    }
