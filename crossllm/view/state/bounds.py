"""The view's bounds (robots, rounds, trail points, remembered rows, text) and the helpers that keep
remote values within them: `text`, `decimate`, and `heading_of` a move."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

MAX_ROBOTS = 64  # as `crossllm run --robots`
MAX_ROUNDS = 2000  # rounds kept for the table and the chart (the oldest go first)
MAX_ROUND_INDEX = 1_000_000  # before the configuration is known: anything past it is not a round
TRAIL_POINTS = 1200  # per robot and round; past it every other point is dropped
RECENT_CALLS = 40
SEEN_ROWS = 20_000  # row ids remembered to count a re-sent row once
MAX_SERVICES = 64
MAX_PRESENCE = 256
TEXT_CAP = 240
LATENCIES = 2000  # latencies kept for the median
SECTIONS = ("run", "robots", "rounds", "llm")

Phase = Literal[
    "idle", "joining", "boundary", "running", "committing", "finishing", "done", "failed", "stopped"
]
TERMINAL = ("done", "failed", "stopped")
Reject = Callable[[str, str, str], None]


def text(value: object, cap: int = TEXT_CAP) -> str:
    """Remote text made safe to show: printable characters only, at most `cap` of them."""
    s = "".join(c if c.isprintable() else "?" for c in str(value)[: cap + 1])
    return s if len(s) <= cap else f"{s[: cap - 1]}…"


def heading_of(world_size: float, torus: bool, x0: float, y0: float, x1: float, y1: float) -> float | None:
    """The heading (0 = north, clockwise, degrees) of a move from (x0, y0) to (x1, y1); None when
    it did not move. On a torus a move across the edge is the short way round."""
    dx, dy = x1 - x0, y1 - y0
    if torus:
        dx = (dx + world_size / 2) % world_size - world_size / 2
        dy = (dy + world_size / 2) % world_size - world_size / 2
    if abs(dx) < 1e-9 and abs(dy) < 1e-9:
        return None
    return math.degrees(math.atan2(dx, dy)) % 360.0


def decimate(points: list[tuple[float, float]], limit: int) -> list[tuple[float, float]]:
    """At most `limit` points of a path, evenly spread, first and last kept."""
    if len(points) <= limit:
        return points
    step = (len(points) - 1) / (limit - 1)
    return [points[round(i * step)] for i in range(limit)]
