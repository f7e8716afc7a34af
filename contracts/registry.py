"""One registry from key expression to message model, and the wire codec (orjson).

The bus adapters decode every sample through `decode`, so bytes become a validated model once,
at the edge; the topic map in the README and the AsyncAPI document are generated from TOPICS.

Nothing reaches a parser unbounded: a payload over its topic's byte cap is rejected before it is
parsed; orjson stops at 1,024 levels of nesting while it parses (in C, before any Python object
escapes); the two free-form fields (a configuration, an export summary) are held to
`MAX_FREE_FORM_DEPTH`; every other model's shape is fixed, so its depth is too. Every rejection
carries a short `reason` the bus counts it under.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import orjson
from pydantic import ValidationError

from contracts import messages as m
from contracts.keys import ID_CHUNK as _ID
from contracts.keys import SPACE, matches

M = TypeVar("M", bound=m.Message)

KiB, MiB = 1024, 1024 * 1024
MAX_BYTES = 256 * KiB  # a message of fixed shape (a Step is ~0.5 KiB)
MAX_FREE_FORM_DEPTH = 32  # nesting of the free-form fields (a resolved configuration is 4 deep)
Reason = Literal["too_large", "not_json", "too_deep", "schema_version", "invalid", "unregistered_key"]


@dataclass(frozen=True)
class Topic:
    """One key expression pattern: who publishes it, who listens, what travels on it."""

    pattern: str  # under crossllm/@v1/<run_id>/; `*` = one chunk
    model: type[m.Message]
    kind: Literal["pub", "query"]
    producer: str
    consumers: str
    description: str
    reliable: bool = True  # BLOCK congestion control: the lock-step protocol cannot lose it
    reply: type[m.Message] | None = None  # for queries
    max_bytes: int = MAX_BYTES  # a larger payload is rejected before it is parsed
    reply_max_bytes: int = MAX_BYTES
    free_form: bool = False  # the model (or its reply) has a free-form field: depth is checked

    @property
    def short(self) -> str:
        """The pattern after `crossllm/@v1/*/` (`robot/*/step`): the key rejections are counted under."""
        return self.pattern.removeprefix(f"{_R}/")


_R = f"{SPACE}/*"
TICK_BATCH_MAX_BYTES = 32 * MiB  # a round's ticks: at most 0.72 KiB a row, so max_ticks <= 40,000
TOPICS: tuple[Topic, ...] = (
    Topic(f"{_R}/world/config", m.ConfigQuery, "query", "world", "robot, board, metrics, watch",
          "the fully resolved configuration", reply=m.ConfigReply, reply_max_bytes=4 * MiB, free_form=True),
    Topic(f"{_R}/world/claim", m.SlotClaim, "query", "world", "robot",
          "a robot instance claims a roster slot", reply=m.SlotAssignment),
    Topic(f"{_R}/world/status", m.RunStatus, "pub", "world", "robot, board, metrics, launcher, watch",
          "phase of the run"),
    Topic(f"{_R}/world/boundary", m.BoundaryStart, "pub", "world", "robot, watch",
          "a boundary: every robot calls its LLM (watched by `crossllm run`'s progress bar)"),
    Topic(f"{_R}/world/round_end", m.RoundEnd, "pub", "world", "robot, watch", "a round's outcomes"),
    Topic(f"{_R}/world/restore", m.Restore, "pub", "world", "robot",
          "restore point after a world start: robots load the checkpoint not past it"),
    Topic(f"{_R}/world/evals", m.EvalBatch, "pub", "world", "metrics, watch",
          "the evaluation episodes after a round (rows of evals.csv, part of the round's commit)",
          max_bytes=4 * MiB),
    Topic(f"{_R}/world/stop", m.StopRequest, "query", "world", "crossllm stop, launcher",
          "stop the run at the next round commit", reply=m.StopReply),
    Topic(f"{_R}/robot/*/step", m.Step, "pub", "world", "robot",
          "lock-step tick: previous transition and the next observation"),
    Topic(f"{_R}/robot/*/action", m.ActionMsg, "pub", "robot", "world", "the robot's action for a tick"),
    Topic(f"{_R}/robot/*/eval_step", m.EvalStep, "pub", "world", "robot",
          "an evaluation episode's tick: the robot answers greedily, learning nothing"),
    Topic(f"{_R}/robot/*/eval_action", m.EvalAction, "pub", "robot", "world",
          "the robot's greedy action for an evaluation tick"),
    Topic(f"{_R}/robot/*/joined", m.RobotJoined, "pub", "robot", "world",
          "a robot process (re)joined with the checkpoint stage it restored"),
    Topic(f"{_R}/robot/*/policy", m.PolicyReady, "pub", "robot", "world, watch",
          "a robot finished its boundary: where its next policy came from and the tokens it spent"),
    Topic(f"{_R}/board/summary/*", m.RoundSummaryMsg, "pub", "robot", "board, metrics",
          "a robot's round summary (a row: metrics stores and acknowledges it)", max_bytes=1 * MiB),
    Topic(f"{_R}/board/round", m.BoardMsg, "pub", "board", "robot, world, watch", "the board B^k",
          max_bytes=16 * MiB),
    Topic(f"{_R}/board/history", m.BoardQuery, "query", "board", "anyone", "B^k by round",
          reply=m.BoardHistory, reply_max_bytes=64 * MiB),
    Topic(f"{_R}/telemetry/ticks/*", m.TickBatch, "pub", "robot", "metrics, watch",
          "a robot's ticks.csv rows of a round", max_bytes=TICK_BATCH_MAX_BYTES),
    Topic(f"{_R}/telemetry/record/*", m.RecordRow, "pub", "robot", "metrics, watch", "a records.csv row"),
    Topic(f"{_R}/telemetry/llm/*", m.LlmCallRow, "pub", "robot", "metrics, watch",
          "one LLM call: accounting and transcript", max_bytes=8 * MiB),
    Topic(f"{_R}/telemetry/progress", m.TickProgress, "pub", "world", "watch, anyone",
          "live per-tick positions (droppable)", reliable=False),
    Topic(f"{_R}/telemetry/rejections/*", m.RejectionReport, "pub", "every service", "metrics, watch",
          "messages a service rejected, per key pattern and reason (droppable)", reliable=False),
    Topic(f"{_R}/metrics/done", m.ExportsWritten, "pub", "metrics", "world, launcher, watch",
          "the run directory is written", max_bytes=4 * MiB, free_form=True),
    Topic(f"{_R}/metrics/ack/*", m.RowsAck, "pub", "metrics", "robot",
          "rows committed to the store: the robot stops re-sending them"),
    Topic(f"{_R}/metrics/committed", m.RoundCommitted, "pub", "metrics", "world, board, watch",
          "every row of rounds 1..k is stored"),
    Topic(f"{_R}/metrics/state", m.MetricsStateQuery, "query", "metrics", "world, watch",
          "last committed round, what is missing, exports written", reply=m.MetricsState),
    Topic(f"{_R}/metrics/summaries", m.SummariesQuery, "query", "metrics", "board",
          "stored round summaries (the board rebuilds from them)", reply=m.SummariesReply,
          reply_max_bytes=64 * MiB),
)  # fmt: skip


class InvalidMessage(ValueError):
    """A sample that is not a valid message for its key; counted (under `reason`) and dropped."""

    def __init__(self, message: str, reason: Reason = "invalid") -> None:
        super().__init__(message)
        self.reason: Reason = reason


@functools.lru_cache(maxsize=4096)
def topic_for(key: str) -> Topic | None:
    """The topic of a concrete key; None when none matches or a chunk is not a valid id (the
    services parse run and robot ids out of keys); the version chunk must be this wire version's."""
    if not key.startswith(f"{SPACE}/"):
        return None
    if not all(_ID.fullmatch(chunk) for chunk in key[len(SPACE) + 1 :].split("/")):
        return None
    for topic in TOPICS:
        if matches(topic.pattern, key):
            return topic
    return None


def encode(message: m.Message) -> bytes:
    return orjson.dumps(message.model_dump(mode="python"))


def _depth_over(value: Any, limit: int) -> bool:
    """True when `value` nests containers deeper than `limit` (iterative: no recursion limit)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            children: Any = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        if depth > limit:
            return True
        stack.extend((child, depth + 1) for child in children)
    return False


def decode_as(
    model: type[M], payload: bytes, key: str = "?", max_bytes: int = MAX_BYTES, free_form: bool = False
) -> M:
    """Bytes to a validated `model`; InvalidMessage (with its reason) says what is wrong, and where."""
    if len(payload) > max_bytes:
        raise InvalidMessage(
            f"{key}: {len(payload)} bytes is over the {max_bytes}-byte cap of {model.__name__}", "too_large"
        )
    try:
        doc = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:
        if "depth limit" in str(exc) or "recursion" in str(exc):
            raise InvalidMessage(f"{key}: nested deeper than 1024 levels", "too_deep") from exc
        raise InvalidMessage(f"{key}: not JSON ({exc})", "not_json") from exc
    if free_form and _depth_over(doc, MAX_FREE_FORM_DEPTH):
        raise InvalidMessage(f"{key}: nested deeper than {MAX_FREE_FORM_DEPTH} levels", "too_deep")
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
        reason: Reason = "schema_version" if first["loc"][:1] == ("schema_version",) else "invalid"
        raise InvalidMessage(
            f"{key}: invalid {model.__name__}: {loc}: {first['msg']} ({exc.error_count()} error(s))", reason
        ) from exc
    except RecursionError as exc:  # pydantic on a free-form value (bounded above; defensive)
        raise InvalidMessage(f"{key}: nested too deeply to validate", "too_deep") from exc


def decode(key: str, payload: bytes) -> m.Message:
    """Bytes on `key` to the model the registry names for it."""
    topic = topic_for(key)
    if topic is None:
        raise InvalidMessage(f"{key}: no message is registered for this key", "unregistered_key")
    return decode_as(topic.model, payload, key, topic.max_bytes, topic.free_form)


def decode_request(key: str, payload: bytes) -> m.Message:
    """A query's request bytes on `key` (the topic must be a query)."""
    topic = topic_for(key)
    if topic is None or topic.reply is None:
        raise InvalidMessage(f"{key}: no query is registered for this key", "unregistered_key")
    return decode_as(topic.model, payload, key, topic.max_bytes)


def decode_reply(key: str, payload: bytes) -> m.Message:
    """A query's reply bytes on `key`, held to the reply's cap."""
    topic = topic_for(key)
    if topic is None or topic.reply is None:
        raise InvalidMessage(f"{key}: no query is registered for this key", "unregistered_key")
    return decode_as(topic.reply, payload, key, topic.reply_max_bytes, topic.free_form)


def short_pattern(key: str) -> str:
    """The topic pattern a key is counted under (`robot/*/step`), or `(unregistered)`."""
    topic = topic_for(key)
    return topic.short if topic is not None else "(unregistered)"
