"""Reading one run directory's exports (SPEC section 9) as plain text cells and JSON values."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RECORD_COLUMNS = (
    "run_id", "config", "seed", "robot_id", "model", "round", "success", "finish_tick",
    "start_distance", "lower_bound", "ucb_arm", "ucb_credit", "next_arm", "step_size",
    "near_step_size", "max_turn_deg", "align_threshold_deg", "near_distance", "far_misaligned",
    "far_aligned", "near_misaligned", "near_aligned", "policy_source", "episode_reward",
    "epsilon_end", "mean_loss",
)  # fmt: skip
"""SPEC 9, records.csv, in order."""
TICK_COLUMNS = (
    "run_id", "robot_id", "round", "tick", "x", "y", "heading", "action", "turn_deg", "forward",
    "x_next", "y_next", "heading_next", "distance", "angle_error", "distance_next",
    "angle_error_next", "on_goal_next", "timeout_next", "reward", "epsilon", "llm_action",
)  # fmt: skip
"""SPEC 9, ticks.csv, in order."""
LLM_CALL_FIELDS = (
    "robot_id", "model", "round", "stage", "mode", "latency_ms", "prompt_tokens",
    "completion_tokens", "http_status", "retries", "parsed", "fallback", "error",
)  # fmt: skip
"""SPEC 9, llm_calls.jsonl: the fields every line carries (it may carry more)."""


class OracleInputError(ValueError):
    """A run directory the oracle cannot read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class RunFiles:
    """One run directory's exports, as read (cells are text, as csv gives them)."""

    path: Path
    config: dict[str, Any]
    records: list[dict[str, str]]
    ticks: list[dict[str, str]]
    llm_calls: list[dict[str, Any]]
    summary: dict[str, Any]


def _csv(path: Path, columns: tuple[str, ...]) -> list[dict[str, str]]:
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = tuple(reader.fieldnames or ())
            rows = list(reader)
    except OSError as exc:
        raise OracleInputError(f"{path}: cannot read ({exc.strerror})") from exc
    except csv.Error as exc:
        raise OracleInputError(f"{path}: not CSV ({exc})") from exc
    if header != columns:
        raise OracleInputError(f"{path}: columns {list(header)} are not SPEC 9's {list(columns)}")
    for i, row in enumerate(rows, start=2):
        if None in row or any(v is None for v in row.values()):
            raise OracleInputError(f"{path}, line {i}: wrong number of cells")
    return rows


def _json(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise OracleInputError(f"{path}: cannot read ({exc.strerror})") from exc
    except ValueError as exc:
        raise OracleInputError(f"{path}: not JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise OracleInputError(f"{path}: the top level is not an object")
    return value


def _jsonl(path: Path) -> list[dict[str, Any]]:
    rows = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise OracleInputError(f"{path}: cannot read ({exc.strerror})") from exc
    for i, line in enumerate(lines, start=1):
        try:
            row = json.loads(line)
        except ValueError as exc:
            raise OracleInputError(f"{path}, line {i}: not JSON ({exc})") from exc
        if not isinstance(row, dict):
            raise OracleInputError(f"{path}, line {i}: not an object")
        missing = [f for f in LLM_CALL_FIELDS if f not in row]
        if missing:
            raise OracleInputError(f"{path}, line {i}: missing SPEC 9 fields {missing}")
        rows.append(row)
    return rows


def read_run(path: Path) -> RunFiles:
    """records.csv, ticks.csv, llm_calls.jsonl, summary.json and config.json of one run."""
    if not path.is_dir():
        raise OracleInputError(f"{path}: not a run directory")
    return RunFiles(
        path=path,
        config=_json(path / "config.json"),
        records=_csv(path / "records.csv", RECORD_COLUMNS),
        ticks=_csv(path / "ticks.csv", TICK_COLUMNS),
        llm_calls=_jsonl(path / "llm_calls.jsonl"),
        summary=_json(path / "summary.json"),
    )
