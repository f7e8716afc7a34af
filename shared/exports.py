"""The export rows and their text form (SPEC sections 9 and 10); the names are the contract.

Rows are built here from core objects and rendered to text here; writing files is the caller's.
Floats are written with full round-trip precision (repr), booleans as 0/1, missing values as ''.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import orjson

from shared.policy.schema import POLICY_FIELDS

if TYPE_CHECKING:
    from shared.config import ExperimentConfig
    from shared.control.types import Choice, LearnOutcome
    from shared.robot.agent import PolicyInstall, RobotAgent
    from shared.robot.board import RoundSummary
    from shared.world.rollout import Transition

RECORD_COLUMNS: tuple[str, ...] = (
    "run_id", "config", "seed", "robot_id", "model", "round", "success", "finish_tick",
    "start_distance", "lower_bound", "ucb_arm", "ucb_credit", "next_arm", *POLICY_FIELDS,
    "policy_source", "episode_reward", "epsilon_end", "mean_loss",
)  # fmt: skip
TICK_COLUMNS: tuple[str, ...] = (
    "run_id", "robot_id", "round", "tick", "x", "y", "heading", "action", "turn_deg", "forward",
    "x_next", "y_next", "heading_next", "distance", "angle_error", "distance_next",
    "angle_error_next", "on_goal_next", "timeout_next", "reward", "epsilon", "llm_action",
)  # fmt: skip
LLM_CALL_FIELDS: tuple[str, ...] = (
    "robot_id", "model", "round", "stage", "mode", "latency_ms", "prompt_tokens",
    "completion_tokens", "http_status", "retries", "parsed", "fallback", "error",
)  # fmt: skip


def record_row(cfg: ExperimentConfig, run_id: str, robot: RobotAgent, s: RoundSummary) -> dict[str, Any]:
    """One robot-round of records.csv."""
    return {
        "run_id": run_id,
        "config": cfg.config,
        "seed": cfg.seed,
        "robot_id": s.robot_id,
        "model": s.model,
        "round": s.round,
        "success": s.success,
        "finish_tick": s.finish_tick,
        "start_distance": robot.start_distance,
        "lower_bound": robot.lower_bound,
        "ucb_arm": s.current_arm,
        "ucb_credit": s.ucb_credit,
        "next_arm": s.next_arm,
        **{name: s.policy[name] for name in POLICY_FIELDS},
        "policy_source": s.policy_source,
        "episode_reward": s.episode_reward,
        "epsilon_end": s.epsilon,
        "mean_loss": s.mean_loss,
    }


def tick_row(run_id: str, t: Transition, choice: Choice, learned: LearnOutcome) -> dict[str, Any]:
    """One executed robot action of ticks.csv; `epsilon` is the value used to select it."""
    b = t.before
    return {
        "run_id": run_id,
        "robot_id": b.robot_id,
        "round": b.round,
        "tick": b.tick,
        "x": b.pose.x,
        "y": b.pose.y,
        "heading": b.pose.heading,
        "action": t.action.value,
        "turn_deg": t.turn_deg,
        "forward": t.forward,
        "x_next": t.after.x,
        "y_next": t.after.y,
        "heading_next": t.after.heading,
        "distance": b.distance,
        "angle_error": b.angle_error,
        "distance_next": t.distance_next,
        "angle_error_next": t.angle_error_next,
        "on_goal_next": t.on_goal_next,
        "timeout_next": t.timeout_next,
        "reward": learned.reward,
        "epsilon": choice.epsilon,
        "llm_action": choice.llm_action.value,
    }


def llm_call_row(install: PolicyInstall) -> dict[str, Any]:
    """One line of llm_calls.jsonl (plus what the sanitizer did)."""
    req, resp, report = install.request, install.response, install.report
    return {
        "robot_id": req.robot_id,
        "model": req.model,
        "round": req.policy_round,
        "stage": req.stage,
        "mode": req.mode or "",
        "latency_ms": resp.latency_ms,
        "prompt_tokens": resp.prompt_tokens,
        "completion_tokens": resp.completion_tokens,
        "http_status": resp.http_status,
        "retries": resp.retries,
        "parsed": install.parsed,
        "fallback": install.fallback,
        "error": resp.error,
        "policy_source": install.source,
        "clamped": list(report.clamped) if report else [],
        "defaulted": list(report.defaulted) if report else [],
    }


TRANSCRIPT_KEYS: tuple[str, ...] = ("robot_id", "round", "stage", "tick")
"""What identifies a call in llm_transcripts.jsonl (`tick` only for tick-level calls)."""


def split_transcript(row: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """An llm-call row carrying `messages` and `reply` -> (its llm_calls.jsonl line, its
    llm_transcripts.jsonl line). The call keeps every other key in order; the transcript holds the
    call's identity (TRANSCRIPT_KEYS present in the row), then the messages and the reply."""
    call = {k: v for k, v in row.items() if k not in ("messages", "reply")}
    transcript = {k: row[k] for k in TRANSCRIPT_KEYS if k in row}
    transcript["messages"] = row["messages"]
    transcript["reply"] = row["reply"]
    return call, transcript


def csv_cell(value: Any) -> str:
    """SPEC 10: repr for floats (round-trip), 0/1 for booleans, '' where nothing applies."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def render_csv(columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([csv_cell(row[c]) for c in columns])
    return buffer.getvalue()


def render_jsonl(rows: Iterable[Mapping[str, Any]]) -> bytes:
    return b"".join(orjson.dumps(row) + b"\n" for row in rows)


def render_json(value: Any) -> bytes:
    return orjson.dumps(value, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n"
