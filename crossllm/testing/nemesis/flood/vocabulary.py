"""What the flood sends: its payload kinds, and the concrete keys of the topic map it sends on."""

from __future__ import annotations

import functools

from contracts import keys
from contracts import messages as m
from contracts.registry import Topic

# payload kinds of a published message
GARBAGE, NON_UTF8, NAN_INF, DEEP, HUGE = "garbage", "non_utf8", "nan_inf", "deep_nesting", "huge"
WRONG_TYPE, MISSING, EXTRA, FUTURE = "wrong_type", "missing_field", "extra_field", "future_schema"
REPLAY, MUTATED, OTHER_RUN, VALID_QUERY = "replay", "mutated", "other_run", "valid_query"
INVALID_KINDS = (GARBAGE, NON_UTF8, NAN_INF, DEEP, HUGE, WRONG_TYPE, MISSING, EXTRA, FUTURE)
"""Kinds whose payload is never a valid message of the key's model (decode raises InvalidMessage)."""
PUB_KINDS = (*INVALID_KINDS, REPLAY, MUTATED, OTHER_RUN)
QUERY_KINDS = (*INVALID_KINDS, VALID_QUERY, OTHER_RUN)
KINDS = (*INVALID_KINDS, REPLAY, MUTATED, OTHER_RUN, VALID_QUERY)
WEIGHTS = {REPLAY: 3, MUTATED: 4}  # copies of a kind in one schedule cycle (default 1)

DEPTH = 10_000
MB = 1024 * 1024
UNKNOWN_ROBOTS = ("r0", "r99", "ghost", "r1x")
FOREVER = ("done", "failed", "stopped")  # terminal phases: never forged
NEVER_VALID: tuple[type[m.Message], ...] = (m.StopRequest, m.ExportsWritten)
POOL = 64  # captured messages kept per key pattern
DIGESTS = 500_000  # at most this many digests of our own valid-shaped messages are remembered


def pattern_name(topic: Topic) -> str:
    """`crossllm/@v1/*/robot/*/step` -> `robot/*/step` (how the rejection counters name a pattern)."""
    return topic.short


def key_of(topic: Topic, run_id: str, robot_id: str = "r1") -> str:
    """The concrete key of `topic` for one run (and one robot, on a per-robot pattern)."""
    tail = topic.short.split("/")
    return "/".join([keys.prefix(run_id), *(robot_id if p == "*" else p for p in tail)])


@functools.cache
def per_robot(topic: Topic) -> bool:
    """Whether the pattern's second wildcard is a robot id (`robot/*/step`, not `telemetry/rejections/*`)."""
    try:
        keys.robot_of(key_of(topic, "run", "r1"))
    except ValueError:
        return False
    return True
