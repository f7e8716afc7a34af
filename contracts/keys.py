"""Key expressions of the bus, all under one experiment prefix `crossllm/<run_id>/...`.

Services build keys only through these functions, so several experiments can share one Zenoh
network without crosstalk and the topic map (README) is generated from one place.
"""

from __future__ import annotations

import functools
import re

ROOT = "crossllm"
_CHUNK = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_chunk(value: str, what: str) -> str:
    """A run id or robot id must be one key chunk: no '/', '*', '$', '?', '#' or spaces."""
    # fullmatch, not match with `$`: `$` also matches before a trailing newline
    if not _CHUNK.fullmatch(value):
        raise ValueError(f"{what} {value!r} must be 1-64 characters of letters, digits, '_', '-', '.'")
    return value


def prefix(run_id: str) -> str:
    return f"{ROOT}/{check_chunk(run_id, 'run id')}"


# -- world ---------------------------------------------------------------------------------
def world_config(run_id: str) -> str:
    """Queryable: the fully resolved experiment configuration."""
    return f"{prefix(run_id)}/world/config"


def world_claim(run_id: str) -> str:
    """Queryable: a robot instance claims a roster slot."""
    return f"{prefix(run_id)}/world/claim"


def world_status(run_id: str) -> str:
    return f"{prefix(run_id)}/world/status"


def world_boundary(run_id: str) -> str:
    return f"{prefix(run_id)}/world/boundary"


def world_round_end(run_id: str) -> str:
    return f"{prefix(run_id)}/world/round_end"


# -- per robot -----------------------------------------------------------------------------
def robot_step(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/step"


def robot_action(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/action"


def robot_policy(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/policy"


# -- board ---------------------------------------------------------------------------------
def board_summary(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/board/summary/{check_chunk(robot_id, 'robot id')}"


def board_round(run_id: str) -> str:
    return f"{prefix(run_id)}/board/round"


def board_history(run_id: str) -> str:
    """Queryable: B^k by round (`?round=k`), or every board so far."""
    return f"{prefix(run_id)}/board/history"


# -- telemetry -----------------------------------------------------------------------------
def telemetry_ticks(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/ticks/{check_chunk(robot_id, 'robot id')}"


def telemetry_record(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/record/{check_chunk(robot_id, 'robot id')}"


def telemetry_llm(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/llm/{check_chunk(robot_id, 'robot id')}"


def telemetry_progress(run_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/progress"


def metrics_done(run_id: str) -> str:
    return f"{prefix(run_id)}/metrics/done"


# -- presence ------------------------------------------------------------------------------
def alive(run_id: str, role: str, name: str | None = None) -> str:
    """Liveliness token of one service instance (robots use their robot id as name)."""
    tail = f"/{check_chunk(name, 'name')}" if name else ""
    return f"{prefix(run_id)}/alive/{check_chunk(role, 'role')}{tail}"


def alive_all(run_id: str) -> str:
    return f"{prefix(run_id)}/alive/**"


def everything(run_id: str | None = None) -> str:
    """Subscribe to all of one experiment, or of every experiment on the network."""
    return f"{prefix(run_id)}/**" if run_id else f"{ROOT}/**"


@functools.lru_cache(maxsize=4096)
def matches(pattern: str, key: str) -> bool:
    """Zenoh-style matching: `*` is one chunk, `**` any number of chunks (including none)."""
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_match(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    # a key chunk is never empty, so `*` does not match one (as in Zenoh)
    return (p[0] == k[0] or (p[0] == "*" and k[0] != "")) and _match(p[1:], k[1:])
