"""One registry from key expression to message model, and the wire codec (orjson).

The bus adapters decode every sample through `decode`, so bytes become a validated model once,
at the edge; the topic map in the README and the AsyncAPI document are generated from TOPICS.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal, TypeVar

import orjson
from pydantic import ValidationError

from crossllm.contracts import messages as m
from crossllm.contracts.keys import ROOT, matches

M = TypeVar("M", bound=m.Message)


@dataclass(frozen=True)
class Topic:
    """One key expression pattern: who publishes it, who listens, what travels on it."""

    pattern: str  # under crossllm/<run_id>/; `*` = one chunk
    model: type[m.Message]
    kind: Literal["pub", "query"]
    producer: str
    consumers: str
    description: str
    reliable: bool = True  # BLOCK congestion control: the lock-step protocol cannot lose it
    reply: type[m.Message] | None = None  # for queries


_R = f"{ROOT}/*"
TOPICS: tuple[Topic, ...] = (
    Topic(f"{_R}/world/config", m.ConfigQuery, "query", "world", "robot, board, metrics, watch",
          "the fully resolved configuration", reply=m.ConfigReply),
    Topic(f"{_R}/world/claim", m.SlotClaim, "query", "world", "robot",
          "a robot instance claims a roster slot", reply=m.SlotAssignment),
    Topic(f"{_R}/world/status", m.RunStatus, "pub", "world", "launcher, watch", "phase of the run"),
    Topic(f"{_R}/world/boundary", m.BoundaryStart, "pub", "world", "robot",
          "initialisation boundary: every robot calls its LLM"),
    Topic(f"{_R}/world/round_end", m.RoundEnd, "pub", "world", "robot, watch", "a round's outcomes"),
    Topic(f"{_R}/world/restore", m.Restore, "pub", "world", "robot",
          "restore point after a world start: robots load the checkpoint not past it"),
    Topic(f"{_R}/world/stop", m.StopRequest, "query", "world", "crossllm stop, launcher",
          "stop the run at the next round commit", reply=m.StopReply),
    Topic(f"{_R}/robot/*/step", m.Step, "pub", "world", "robot",
          "lock-step tick: previous transition and the next observation"),
    Topic(f"{_R}/robot/*/action", m.ActionMsg, "pub", "robot", "world", "the robot's action for a tick"),
    Topic(f"{_R}/robot/*/joined", m.RobotJoined, "pub", "robot", "world",
          "a robot process (re)joined with the checkpoint stage it restored"),
    Topic(f"{_R}/robot/*/policy", m.PolicyReady, "pub", "robot", "world, watch",
          "the sanitized policy a robot will run next round"),
    Topic(f"{_R}/board/summary/*", m.RoundSummaryMsg, "pub", "robot", "board, metrics",
          "a robot's round summary (a row: metrics stores and acknowledges it)"),
    Topic(f"{_R}/board/round", m.BoardMsg, "pub", "board", "robot, world, watch", "the board B^k"),
    Topic(f"{_R}/board/history", m.BoardQuery, "query", "board", "anyone", "B^k by round",
          reply=m.BoardHistory),
    Topic(f"{_R}/telemetry/ticks/*", m.TickBatch, "pub", "robot", "metrics",
          "a robot's ticks.csv rows of a round"),
    Topic(f"{_R}/telemetry/record/*", m.RecordRow, "pub", "robot", "metrics", "a records.csv row"),
    Topic(f"{_R}/telemetry/llm/*", m.LlmCallRow, "pub", "robot", "metrics",
          "one LLM call: accounting and transcript"),
    Topic(f"{_R}/telemetry/progress", m.TickProgress, "pub", "world", "watch, anyone",
          "live per-tick positions (droppable)", reliable=False),
    Topic(f"{_R}/metrics/done", m.ExportsWritten, "pub", "metrics", "world, launcher, watch",
          "the run directory is written"),
    Topic(f"{_R}/metrics/ack/*", m.RowsAck, "pub", "metrics", "robot",
          "rows committed to the store: the robot stops re-sending them"),
    Topic(f"{_R}/metrics/committed", m.RoundCommitted, "pub", "metrics", "world, board, watch",
          "every row of rounds 1..k is stored"),
    Topic(f"{_R}/metrics/state", m.MetricsStateQuery, "query", "metrics", "world",
          "last committed round, what is missing, exports written", reply=m.MetricsState),
    Topic(f"{_R}/metrics/summaries", m.SummariesQuery, "query", "metrics", "board",
          "stored round summaries (the board rebuilds from them)", reply=m.SummariesReply),
)  # fmt: skip


class InvalidMessage(ValueError):
    """A sample that is not a valid message for its key; counted and dropped by the bus."""


@functools.lru_cache(maxsize=4096)
def topic_for(key: str) -> Topic | None:
    for topic in TOPICS:
        if matches(topic.pattern, key):
            return topic
    return None


def encode(message: m.Message) -> bytes:
    return orjson.dumps(message.model_dump(mode="python"))


def decode_as(model: type[M], payload: bytes, key: str = "?") -> M:
    try:
        return model.model_validate(orjson.loads(payload))
    except orjson.JSONDecodeError as exc:
        raise InvalidMessage(f"{key}: not JSON ({exc})") from exc
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
        raise InvalidMessage(
            f"{key}: invalid {model.__name__}: {loc}: {first['msg']} ({exc.error_count()} error(s))"
        ) from exc


def decode(key: str, payload: bytes) -> m.Message:
    """Bytes on `key` to the model the registry names for it."""
    topic = topic_for(key)
    if topic is None:
        raise InvalidMessage(f"{key}: no message is registered for this key")
    return decode_as(topic.model, payload, key)
