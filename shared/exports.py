"""The export rows and their text form (SPEC sections 9 and 10); the names are the contract.

A row is one typed model of contracts/messages.py (TickRow, RecordRow, LlmCallRow, EvalRow), built
here from core objects once; the same object is sent on the bus, stored, loaded and written, and
its export's columns are its fields (`contracts.rows.columns`). Writing files is the caller's.
Floats are written with full round-trip precision (repr), booleans as 0/1, missing values as '';
`read_rows` / `parse_csv` read an export back as the same rows (`render_csv` of them is the text).
"""

from __future__ import annotations

import csv
import io
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import orjson

from contracts import messages as m
from contracts.rows import columns
from shared.policy.schema import POLICY_FIELDS

if TYPE_CHECKING:
    from shared.config import ExperimentConfig
    from shared.control.types import Choice, LearnOutcome
    from shared.robot.agent import PolicyInstall, RobotAgent
    from shared.world.rollout import Transition

RECORD_COLUMNS = columns(m.RecordRow)
TICK_COLUMNS = columns(m.TickRow)
LLM_CALL_COLUMNS = tuple(name for name in columns(m.LlmCallRow) if name not in ("messages", "reply"))
"""The keys of an llm_calls.jsonl line, in order (`tick` only on a tick call's)."""


def record_row(cfg: ExperimentConfig, run_id: str, robot: RobotAgent, s: m.RoundSummaryMsg) -> m.RecordRow:
    """One robot-round of records.csv."""
    return m.RecordRow(
        run_id=run_id,
        config=cfg.config,
        seed=cfg.seed,
        robot_id=s.robot_id,
        model=s.model,
        round=s.round,
        success=s.success,
        finish_tick=s.finish_tick,
        start_distance=robot.start_distance,
        lower_bound=robot.lower_bound,
        ucb_arm=s.current_arm,
        ucb_credit=s.ucb_credit,
        next_arm=s.next_arm,
        **{name: getattr(s.policy, name) for name in POLICY_FIELDS},
        policy_source=s.policy_source,
        episode_reward=s.episode_reward,
        epsilon_end=s.epsilon,
        mean_loss=s.mean_loss,
    )


def tick_row(run_id: str, t: Transition, choice: Choice, learned: LearnOutcome) -> m.TickRow:
    """One executed robot action of ticks.csv; `epsilon` is the value used to select it. Validated
    (pydantic-core validates the 22 fields faster than `model_construct` sets them, ~10 us a row)."""
    b = t.before
    return m.TickRow(
        run_id=run_id,
        robot_id=b.robot_id,
        round=b.round,
        tick=b.tick,
        x=b.pose.x,
        y=b.pose.y,
        heading=b.pose.heading,
        action=t.action.value,
        turn_deg=t.turn_deg,
        forward=t.forward,
        x_next=t.after.x,
        y_next=t.after.y,
        heading_next=t.after.heading,
        distance=b.distance,
        angle_error=b.angle_error,
        distance_next=t.distance_next,
        angle_error_next=t.angle_error_next,
        on_goal_next=t.on_goal_next,
        timeout_next=t.timeout_next,
        reward=learned.reward,
        epsilon=choice.epsilon,
        llm_action=choice.llm_action.value,
    )


def llm_call_row(
    install: PolicyInstall, messages: Sequence[Mapping[str, str]], reply: str | None, error: str | None
) -> m.LlmCallRow:
    """One boundary call: its llm_calls.jsonl line (plus what the sanitizer did) and its transcript."""
    req, resp, report = install.request, install.response, install.report
    return m.LlmCallRow(
        robot_id=req.robot_id,
        model=req.model,
        round=req.policy_round,
        stage=req.stage,
        mode=req.mode or "",
        latency_ms=resp.latency_ms,
        prompt_tokens=resp.prompt_tokens,
        completion_tokens=resp.completion_tokens,
        http_status=resp.http_status,
        retries=resp.retries,
        parsed=install.parsed,
        fallback=install.fallback,
        error=error,
        policy_source=install.source,
        clamped=list(report.clamped) if report else [],
        defaulted=list(report.defaulted) if report else [],
        messages=[dict(message) for message in messages],
        reply=reply,
        truncated=resp.truncated,
    )


TRANSCRIPT_KEYS: tuple[str, ...] = ("robot_id", "round", "stage", "tick")
"""What identifies a call in llm_transcripts.jsonl (`tick` only for tick-level calls)."""


def llm_call_line(row: m.LlmCallRow) -> dict[str, Any]:
    """The call's llm_calls.jsonl line: every field but the transcript, `tick` only on a tick call."""
    line = {name: getattr(row, name) for name in LLM_CALL_COLUMNS}
    if row.tick is None:
        del line["tick"]
    return line


def transcript_line(row: m.LlmCallRow) -> dict[str, Any]:
    """The call's llm_transcripts.jsonl line: its identity (TRANSCRIPT_KEYS, `tick` only on a
    tick call), then the messages and the reply."""
    line: dict[str, Any] = {name: getattr(row, name) for name in TRANSCRIPT_KEYS}
    if row.tick is None:
        del line["tick"]
    line["messages"] = row.messages
    line["reply"] = row.reply
    return line


def csv_cell(value: Any) -> str:
    """SPEC 10: repr for floats (round-trip), 0/1 for booleans, '' where nothing applies."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def render_csv(model: type[m.Message], rows: Iterable[m.Message]) -> str:
    """A CSV export: the header is the row model's fields, one line a row (SPEC 10 cells)."""
    names = columns(model)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(names)
    for row in rows:
        writer.writerow([csv_cell(getattr(row, c)) for c in names])
    return buffer.getvalue()


R = TypeVar("R", bound=m.Message)


def _admits_none(annotation: Any) -> bool:
    return annotation is None or (
        typing.get_origin(annotation) in (typing.Union, types.UnionType)
        and type(None) in typing.get_args(annotation)
    )


def parse_csv(model: type[R], text: str) -> list[R]:
    """The rows of a CSV export's text, the inverse of `render_csv`: `render_csv(model,
    parse_csv(model, text)) == text` for any text render_csv wrote. The header must be the model's
    columns; an empty cell is None where the field admits None (else the empty string), the rest
    are validated by the model (0/1 or true/false booleans, repr floats parsed exactly).
    Raises ValueError (a pydantic ValidationError is one) on a header or cell that does not fit."""
    names = columns(model)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
    except csv.Error as exc:
        raise ValueError(f"line 1: {exc}") from exc
    if header is None or tuple(header) != names:
        raise ValueError(f"columns {header}, not {list(names)}")
    nullable = [_admits_none(model.model_fields[name].annotation) for name in names]
    rows = []
    try:
        for cells in reader:
            if len(cells) != len(names):
                raise ValueError(f"line {reader.line_num}: {len(cells)} cells, not {len(names)}")
            rows.append(
                model.model_validate(
                    {
                        name: (None if cell == "" and none else cell)
                        for name, cell, none in zip(names, cells, nullable, strict=True)
                    }
                )
            )
    except csv.Error as exc:
        raise ValueError(f"line {reader.line_num}: {exc}") from exc
    return rows


def read_rows(model: type[R], path: Path) -> list[R]:
    """The rows of the CSV export at `path` (`parse_csv` of its text); OSError if unreadable."""
    return parse_csv(model, path.read_text(encoding="utf-8"))


def render_jsonl(rows: Iterable[Mapping[str, Any]]) -> bytes:
    return b"".join(orjson.dumps(row) + b"\n" for row in rows)


def render_json(value: Any) -> bytes:
    return orjson.dumps(value, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n"
