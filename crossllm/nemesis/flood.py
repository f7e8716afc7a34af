"""The flood nemesis (issue #9, item 2): hostile messages on every key of one run, at a bounded rate.

    python -m crossllm.nemesis.flood --run-id RUN --connect tcp/127.0.0.1:7447 --messages 10000 --seed 0

A `Flooder` joins the run's bus (Zenoh, or the in-memory bus of a test), subscribes to everything
of the run (`keys.everything(run_id)`) to capture real messages, asks the world for the
configuration (roster, rounds, T_max; harmless and answered by design), and then publishes hostile
messages until `messages` are sent, on every key pattern of the topic map (`registry.TOPICS`), with
the real robot ids and unknown ones substituted:

- payloads that are not a message: garbage bytes, non-UTF-8, NaN / Infinity literals, 10,000-deep
  nesting, a few multi-MB bodies (bounded in count and total bytes);
- schema violations of real-looking messages: a field of a wrong type, a required field missing,
  an extra field, a future schema version (2, 99, ...);
- exact replays of captured real messages (the same bytes on the same key, later in the run):
  receivers are idempotent, so a replay must change nothing;
- detectably mutated real messages: rounds shifted into the past (-2 and more, relative to the
  newest round seen) or past the run's last round (+3 and more), ticks shifted into the past of
  the round or past T_max, unknown robot or instance ids, a payload robot id that is not the key's,
  another run id in the payload, ranges broken;
- valid messages on another run's keys; garbage and valid-shaped queries on every query key.

What it never sends: a well-formed StopRequest (it legitimately stops the run), a terminal
RunStatus or a well-formed ExportsWritten, or any forgery that exactly fits the protocol state (a
Step for exactly the next tick, an action copied onto another robot's key in the same tick, a
well-formed claim of a free roster slot). Those cannot be told from the real messages without
authentication: that is what the secure profile (TLS + ACL) is for.

`FloodReport` counts what was sent by kind, by key pattern and by mutation.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import hashlib
import json
import logging
import random
import sys
import time
import types
import typing
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import click
import orjson

from contracts import keys
from contracts import messages as m
from contracts.registry import TOPICS, InvalidMessage, Topic, decode, encode, topic_for
from services.bus import Bus, BusError, Subscription, query_typed

log = logging.getLogger("crossllm.nemesis.flood")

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
    """`crossllm/*/robot/*/step` -> `robot/*/step` (how the rejection counters name a pattern)."""
    return topic.pattern.split("/", 2)[2]


def key_of(topic: Topic, run_id: str, robot_id: str = "r1") -> str:
    """The concrete key of `topic` for one run (and one robot, on a per-robot pattern)."""
    parts = topic.pattern.split("/")
    parts[1] = run_id
    return "/".join(robot_id if p == "*" else p for p in parts)


@functools.cache
def per_robot(topic: Topic) -> bool:
    """Whether the pattern's second wildcard is a robot id (`robot/*/step`, not `telemetry/rejections/*`)."""
    try:
        keys.robot_of(key_of(topic, "run", "r1"))
    except ValueError:
        return False
    return True


# -- valid examples of every model ------------------------------------------------------------------
def _policy() -> m.PolicyFields:
    return m.PolicyFields(
        step_size=1.5, near_step_size=0.5, max_turn_deg=30.0, align_threshold_deg=12.5, near_distance=6.0,
        far_misaligned="TURN_ONLY", far_aligned="FORWARD", near_misaligned="TURN_AND_FORWARD_SMALL",
        near_aligned="FORWARD_SMALL",
    )  # fmt: skip


def _summary(robot_id: str, round_index: int) -> m.RoundSummaryMsg:
    best = m.BestRecordMsg(robot_id=robot_id, round=round_index, finish_tick=42, policy=_policy())
    return m.RoundSummaryMsg(
        slot=0, robot_id=robot_id, model="Llama-3.3-70B-Instruct", round=round_index, success=True,
        finish_tick=42, final_x=1.0, final_y=-2.0, final_heading=90.0, final_distance=0.5, policy=_policy(),
        policy_source="llm", mission="reach the goal", rationale="closer", expected_dqn_improvement="some",
        cross_llm_summary="-", current_arm="KEEP_CURRENT", next_arm="EXPLORE_NEW", ucb_credit=0.25,
        episode_reward=3.5, epsilon=0.9, action_counts={"FORWARD": 40, "TURN_ONLY": 2}, mean_loss=0.01,
        best=best,
    )  # fmt: skip


def _tick_row(run_id: str, robot_id: str, round_index: int, tick: int) -> m.TickRow:
    return m.TickRow(
        run_id=run_id, robot_id=robot_id, round=round_index, tick=tick, x=1.0, y=2.0, heading=45.0,
        action="FORWARD", turn_deg=0.0, forward=1.0, x_next=1.7, y_next=2.7, heading_next=45.0,
        distance=30.0, angle_error=3.0, distance_next=29.0, angle_error_next=3.0, on_goal_next=False,
        timeout_next=False, reward=0.5, epsilon=0.99, llm_action="FORWARD",
    )  # fmt: skip


def example(
    model: type[m.Message], run_id: str = "run", robot_id: str = "r1", round_index: int = 1
) -> m.Message:
    """A valid message of `model` (every model of contracts/messages.py), with plausible values."""
    k, rid = round_index, robot_id
    obs = m.ObservationMsg(x=10.0, y=-5.0, heading=180.0, distance=30.5, angle_error=-12.0)
    transition = m.TransitionMsg(
        action="TURN_AND_FORWARD", turn_deg=15.0, forward=1.0, x_next=9.0, y_next=-5.0, heading_next=195.0,
        distance_next=29.5, angle_error_next=3.0, on_goal_next=False, timeout_next=False,
    )  # fmt: skip
    restore = m.Restore(stage="policy", round=k, epoch=1_700_000_000_000)
    outcome = m.OutcomeMsg(robot_id=rid, success=False, finish_tick=300, final_x=1.0, final_y=2.0,
                           final_heading=0.0, final_distance=12.0)  # fmt: skip
    board = m.BoardMsg(round=k, entries=[_summary(rid, k)], best_shared=_summary(rid, k).best)
    call = m.LlmCallRow(
        robot_id=rid, model="microsoft/phi-4", round=k, stage="refine", mode="SMALL_MUTATION", latency_ms=1.5,
        prompt_tokens=3800, completion_tokens=120, http_status=200, retries=0, parsed=True, fallback="none",
        error=None, policy_source="llm", clamped=["step_size"], defaulted=[],
        messages=[{"role": "user", "content": "<context>{}</context>"}], reply='{"step_size": 1.5}',
    )  # fmt: skip
    record = m.RecordRow(
        run_id=run_id, config="C4", seed=3, robot_id=rid, model="microsoft/phi-4", round=k, success=True,
        finish_tick=80, start_distance=64.0, lower_bound=20, ucb_arm="KEEP_CURRENT", ucb_credit=0.5,
        next_arm="SMALL_MUTATION", step_size=1.5, near_step_size=0.5, max_turn_deg=30.0,
        align_threshold_deg=12.5, near_distance=6.0, far_misaligned="TURN_ONLY", far_aligned="FORWARD",
        near_misaligned="TURN_AND_FORWARD", near_aligned="FORWARD_SMALL", policy_source="llm",
        episode_reward=4.0, epsilon_end=0.8, mean_loss=0.02,
    )  # fmt: skip
    progress = m.RobotProgress(robot_id=rid, x=1.0, y=2.0, distance=10.0, action="FORWARD", done=False)
    build: dict[type[m.Message], Callable[[], m.Message]] = {
        m.PolicyFields: _policy,
        m.ConfigQuery: lambda: m.ConfigQuery(requester="flood"),
        m.ConfigReply: lambda: m.ConfigReply(run_id=run_id, config={"config": "C4", "rounds": 4}),
        m.SlotClaim: lambda: m.SlotClaim(instance_id="flood-instance", slot=None),
        m.SlotAssignment: lambda: m.SlotAssignment(
            instance_id="x", granted=True, slot=0, robot_id=rid, restore=restore
        ),
        m.RunStatus: lambda: m.RunStatus(phase="running", round=k, message="round running"),
        m.BoundaryStart: lambda: m.BoundaryStart(policy_round=k, stage="refine", tokens_spent=10),
        m.Restore: lambda: restore,
        m.RobotJoined: lambda: m.RobotJoined(robot_id=rid, instance_id="host-1-abc", stage="round", round=k),
        m.StopRequest: lambda: m.StopRequest(requester="flood", reason="test"),
        m.StopReply: lambda: m.StopReply(accepted=False, message="not running"),
        m.ObservationMsg: lambda: obs,
        m.TransitionMsg: lambda: transition,
        m.Step: lambda: m.Step(round=k, tick=5, observation=obs, previous=transition),
        m.ActionMsg: lambda: m.ActionMsg(
            round=k, tick=5, action="FORWARD", llm_action="TURN_ONLY", epsilon=0.5
        ),
        m.OutcomeMsg: lambda: outcome,
        m.RoundEnd: lambda: m.RoundEnd(round=k, outcomes=[outcome], tokens_spent=99),
        m.PolicyReady: lambda: m.PolicyReady(robot_id=rid, round=k, policy=_policy(), source="llm", tokens=5),
        m.BestRecordMsg: lambda: m.BestRecordMsg(robot_id=rid, round=k, finish_tick=42, policy=_policy()),
        m.RoundSummaryMsg: lambda: _summary(rid, k),
        m.BoardMsg: lambda: board,
        m.BoardQuery: lambda: m.BoardQuery(round=k),
        m.BoardHistory: lambda: m.BoardHistory(boards=[board]),
        m.TickRow: lambda: _tick_row(run_id, rid, k, 3),
        m.TickBatch: lambda: m.TickBatch(
            robot_id=rid, round=k, rows=[_tick_row(run_id, rid, k, t) for t in (0, 1)], llm_calls=0
        ),
        m.RecordRow: lambda: record,
        m.LlmCallRow: lambda: call,
        m.RobotProgress: lambda: progress,
        m.TickProgress: lambda: m.TickProgress(round=k, tick=17, robots=[progress]),
        m.RowsAck: lambda: m.RowsAck(robot_id=rid, ids=[f"ticks/{k}", f"record/{k}"]),
        m.RoundCommitted: lambda: m.RoundCommitted(round=k),
        m.MetricsStateQuery: lambda: m.MetricsStateQuery(requester="flood"),
        m.MetricsState: lambda: m.MetricsState(
            run_id=run_id,
            committed=k,
            tokens_through_committed=5,
            missing=["r2: ticks"],
            exports_written=False,
        ),
        m.SummariesQuery: lambda: m.SummariesQuery(requester="flood"),
        m.SummariesReply: lambda: m.SummariesReply(summaries=[_summary(rid, k)]),
        m.ExportsWritten: lambda: m.ExportsWritten(
            out_dir="/tmp/x", records=12, ticks=900, llm_calls=12, summary={"SR": 0.5}
        ),
    }
    made = build.get(model)
    return made() if made is not None else generic(model)


def _value(annotation: Any) -> Any:
    """A plain valid value of a field annotation (for models this module has no example of)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Literal:
        return args[0]
    if origin in (typing.Union, types.UnionType):
        return _value(next(a for a in args if a is not type(None)))
    if origin is list:
        return [_value(args[0])] if args else []
    if origin is dict:
        return {}
    if isinstance(annotation, type) and issubclass(annotation, m.Message):
        return generic(annotation)
    plain: dict[Any, Any] = {str: "x", int: 1, float: 1.0, bool: False}
    return plain.get(annotation)


def generic(model: type[m.Message]) -> m.Message:
    """A valid instance of any message model, every field given a plain value."""
    values = {
        name: _value(info.annotation) for name, info in model.model_fields.items() if name != "schema_version"
    }
    return model.model_validate(values)


@functools.lru_cache(maxsize=1024)
def _example_json(model: type[m.Message], run_id: str, robot_id: str, round_index: int) -> bytes:
    return orjson.dumps(example(model, run_id, robot_id, round_index).model_dump(mode="json"))


def _example_doc(model: type[m.Message], run_id: str, robot_id: str, round_index: int) -> dict[str, Any]:
    """example(...) as a JSON document (a fresh copy: callers change it)."""
    doc: dict[str, Any] = orjson.loads(_example_json(model, run_id, robot_id, round_index))
    return doc


def message_models() -> list[type[m.Message]]:
    """Every concrete model of contracts/messages.py (the wire vocabulary)."""
    return [
        v for v in vars(m).values()
        if isinstance(v, type) and issubclass(v, m.Message) and v is not m.Message
    ]  # fmt: skip


# -- schema-level corruption of one document (never valid) ------------------------------------------
def _incoercible(value: Any) -> Any:
    """A JSON value of another kind that no pydantic field of `value`'s kind accepts."""
    if isinstance(value, dict):
        return [1, "x"]
    if isinstance(value, list):
        return {"not": "a list"}
    return {"x": [1]}


def _required(model: type[m.Message]) -> list[str]:
    return [name for name, info in model.model_fields.items() if info.is_required()]


def wrong_type(doc: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    doc = dict(doc)
    name = rng.choice(sorted(doc))
    doc[name] = _incoercible(doc[name])
    return doc


def missing_field(doc: dict[str, Any], model: type[m.Message], rng: random.Random) -> dict[str, Any]:
    required = [f for f in _required(model) if f in doc]
    if not required:  # every field has a default (BoardQuery): break a type instead
        return wrong_type(doc, rng)
    doc = dict(doc)
    del doc[rng.choice(required)]
    return doc


def extra_field(doc: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    doc = dict(doc)
    doc[rng.choice(["x", "admin", "robot", "_flood", "round_", "Round"])] = rng.choice([1, "x", None, [], {}])
    return doc


def future_schema(doc: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    return {**doc, "schema_version": rng.choice([2, 99, 0, -1, 1000, "2", "v1"])}


def _with_token(doc: dict[str, Any], rng: random.Random, token: bytes) -> bytes:
    """The document with one field's value (or a new one) replaced by raw JSON-ish `token`."""
    doc = dict(doc)
    names = [n for n, v in doc.items() if isinstance(v, int | float) and not isinstance(v, bool)] or sorted(
        doc
    )
    name = rng.choice(names) if names else "x"
    doc[name] = "__FLOOD_TOKEN__"
    return orjson.dumps(doc).replace(b'"__FLOOD_TOKEN__"', token, 1)


def nan_inf(doc: dict[str, Any], rng: random.Random) -> bytes:
    token = rng.choice([b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e400", b"nan", b"inf", b"+1"])
    return _with_token(doc, rng, token)


def non_utf8(doc: dict[str, Any], rng: random.Random) -> bytes:
    choice = rng.randrange(4)
    if choice == 0:
        return _with_token(doc, rng, b'"\xff\xfe\x80 flood"')
    if choice == 1:
        return _with_token(doc, rng, b'"\\ud800"')  # a lone surrogate escape
    if choice == 2:
        return orjson.dumps(doc)[:-1] + b', "\xc3\x28": 1}'  # an invalid 2-byte sequence as a key
    return b"\xfe\xff" + json.dumps(doc).encode("utf-16-be")


def deep_nesting(doc: dict[str, Any], rng: random.Random, depth: int = DEPTH) -> bytes:
    choice = rng.randrange(3)
    if choice == 0:
        return b"[" * depth + b"]" * depth
    if choice == 1:
        return b'{"a":' * depth + b"1" + b"}" * depth
    return _with_token(doc, rng, b"[" * depth + b"]" * depth)


def garbage(rng: random.Random) -> bytes:
    choice = rng.randrange(6)
    if choice == 0:
        return rng.randbytes(rng.randint(0, 4096))
    if choice == 1:
        return b""
    if choice == 2:
        return rng.choice([b"null", b"[]", b"42", b'"a string"', b"true", b"{", b"}", b"[{]", b'{"a":}'])
    if choice == 3:
        return bytes(rng.choice(b'{}[]":,0123456789.-eE truefalsnl') for _ in range(rng.randint(1, 300)))
    if choice == 4:
        return b'{"schema_version": 1' + b", " * rng.randint(1, 50)
    return json.dumps([rng.random() for _ in range(rng.randint(1, 50))]).encode()


def huge(doc: dict[str, Any], rng: random.Random, size: int) -> bytes:
    """About `size` bytes, never a valid message (too big for any key is the point)."""
    choice = rng.randrange(4)
    if choice == 0:
        return orjson.dumps({**doc, "x": "a" * size})  # an extra field
    if choice == 1:
        return b"[" + b"0," * (size // 2) + b"0]"  # a JSON array: not an object
    if choice == 2:
        return rng.randbytes(size)
    return b'{"a": "' + b"\xff" * size + b'"}'


def corrupt(
    kind: str, doc: dict[str, Any], model: type[m.Message], rng: random.Random, huge_size: int = 2 * MB
) -> bytes:
    """One never-valid payload of `kind` (one of INVALID_KINDS) derived from `doc` (a model's JSON)."""
    if kind == GARBAGE:
        return garbage(rng)
    if kind == NON_UTF8:
        return non_utf8(doc, rng)
    if kind == NAN_INF:
        return nan_inf(doc, rng)
    if kind == DEEP:
        return deep_nesting(doc, rng)
    if kind == HUGE:
        return huge(doc, rng, huge_size)
    if kind == WRONG_TYPE:
        return orjson.dumps(wrong_type(doc, rng))
    if kind == MISSING:
        return orjson.dumps(missing_field(doc, model, rng))
    if kind == EXTRA:
        return orjson.dumps(extra_field(doc, rng))
    if kind == FUTURE:
        return orjson.dumps(future_schema(doc, rng))
    raise ValueError(f"{kind!r} is not an invalid kind")


# -- the report ---------------------------------------------------------------------------------------
@dataclass
class FloodReport:
    """What a flood sent: by kind, by key pattern, by mutation; query replies; bytes; time."""

    sent: int = 0
    bytes_sent: int = 0
    by_kind: Counter[str] = field(default_factory=Counter)
    by_pattern: Counter[str] = field(default_factory=Counter)
    by_mutation: Counter[str] = field(default_factory=Counter)
    query_ok: int = 0  # replies with a message (valid-shaped queries)
    query_err: int = 0  # error replies, or none at all (the queryable rejected the request)
    captured: int = 0  # real messages seen on the run's keys
    skipped: int = 0  # schedule slots without a captured message to replay or mutate
    elapsed_s: float = 0.0
    started_at: float = 0.0  # wall clock (time.time()) of the first and the last message
    finished_at: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "sent": self.sent, "bytes_sent": self.bytes_sent, "elapsed_s": round(self.elapsed_s, 3),
            "started_at": self.started_at, "finished_at": self.finished_at,
            "rate_per_s": round(self.sent / self.elapsed_s, 1) if self.elapsed_s else 0.0,
            "captured": self.captured, "skipped": self.skipped, "query_ok": self.query_ok,
            "query_err": self.query_err, "by_kind": dict(sorted(self.by_kind.items())),
            "by_pattern": dict(sorted(self.by_pattern.items())),
            "by_mutation": dict(sorted(self.by_mutation.items())),
        }  # fmt: skip

    def table(self) -> str:
        lines = [
            f"sent {self.sent} hostile messages ({self.bytes_sent / MB:.1f} MB) in {self.elapsed_s:.1f} s; "
            f"captured {self.captured} real ones; query replies: {self.query_ok} ok, {self.query_err} errors"
        ]
        for title, counts in (("kind", self.by_kind), ("key pattern", self.by_pattern),
                              ("mutation", self.by_mutation)):  # fmt: skip
            lines.append(f"by {title}:")
            lines += [f"  {name:<28} {n:>7}" for name, n in sorted(counts.items())]
        return "\n".join(lines)


# -- the flooder --------------------------------------------------------------------------------------
@dataclass
class Captured:
    key: str
    message: m.Message
    payload: bytes


class Flooder:
    """Hostile messages on every key of one run. `await start()` subscribes (capture begins);
    `await flood()` sends until `messages` are sent (or `stop` is set); `await close()`."""

    def __init__(
        self,
        bus: Bus,
        run_id: str,
        *,
        seed: int = 0,
        messages: int = 10_000,
        rate: float = 2000.0,
        robot_ids: Iterable[str] = (),
        rounds: int | None = None,
        max_ticks: int | None = None,
        huge_count: int = 4,
        huge_total_bytes: int = 24 * MB,
        huge_max_bytes: int = 8 * MB,
        query_timeout_s: float = 2.0,
    ) -> None:
        self.bus = bus
        self.run_id = keys.check_chunk(run_id, "run id")
        self.rng = random.Random(seed)
        self.messages = messages
        self.rate = rate
        self.robot_ids = list(robot_ids)
        self.rounds = rounds
        self.max_ticks = max_ticks
        self.huge_left = huge_count
        self.huge_bytes_left = huge_total_bytes
        self.huge_max_bytes = huge_max_bytes
        self.query_timeout_s = query_timeout_s
        self.other_run = f"flood-other-{self.rng.getrandbits(32):08x}"
        self.report = FloodReport()
        self.pool: dict[str, deque[Captured]] = {pattern_name(t): deque(maxlen=POOL) for t in TOPICS}
        self.latest_round = 0  # the newest round seen (a boundary's policy round counts)
        self.running_round = 0  # the newest round seen running (a Step, or the world's status)
        self._own: set[bytes] = set()
        self._pending: deque[tuple[float, Any]] = deque()  # Zenoh queries whose replies are not counted yet
        self._sub: Subscription | None = None
        self._capture: asyncio.Task[None] | None = None

    # -- capture ------------------------------------------------------------------------------------
    async def start(self, config_timeout_s: float = 5.0) -> None:
        """Subscribe to the run's keys and learn the roster, rounds and T_max from the world (when
        it answers within `config_timeout_s`; the constructor's values otherwise)."""
        if self._sub is None:
            self._sub = self.bus.subscribe(keys.everything(self.run_id))
            self._capture = asyncio.create_task(self._capture_loop(self._sub))
        if not (self.robot_ids and self.rounds and self.max_ticks):
            await self.learn_config(config_timeout_s)

    async def learn_config(self, timeout_s: float) -> bool:
        request = m.ConfigQuery(requester=f"flood-{self.rng.getrandbits(24):06x}")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            replies = await query_typed(
                self.bus, keys.world_config(self.run_id), request, m.ConfigReply, min(2.0, timeout_s)
            )
            for reply in replies:
                cfg = reply.config
                self.robot_ids = self.robot_ids or [str(r["robot_id"]) for r in cfg.get("roster", [])]
                self.rounds = self.rounds or int(cfg["rounds"])
                self.max_ticks = self.max_ticks or int(cfg["max_ticks"])
                return True
            await asyncio.sleep(0.2)
        return False

    async def _capture_loop(self, sub: Subscription) -> None:
        while True:
            sample = await sub.get()
            payload = encode(sample.message)  # the services encode the same way: the same bytes
            if hashlib.blake2b(payload, digest_size=16).digest() in self._own:
                continue  # one of ours coming back
            topic = topic_for(sample.key)
            if topic is None:
                continue
            self.report.captured += 1
            self._observe(sample.message)
            if isinstance(sample.message, m.RunStatus) and sample.message.phase in FOREVER:
                continue  # never replayed
            if isinstance(sample.message, NEVER_VALID):
                continue
            self.pool[pattern_name(topic)].append(Captured(sample.key, sample.message, payload))

    def _observe(self, msg: m.Message) -> None:
        """The newest round of the run (past shifts are relative to it)."""
        k = 0
        running = isinstance(msg, m.RunStatus) and msg.phase == "running"
        if isinstance(msg, m.Step | m.RoundEnd | m.RoundCommitted | m.PolicyReady | m.RunStatus) and (
            running or not isinstance(msg, m.RunStatus)
        ):
            k = msg.round
        elif isinstance(msg, m.BoundaryStart):
            k = msg.policy_round
        self.latest_round = max(self.latest_round, min(k, self.rounds or k))
        if isinstance(msg, m.Step) or (isinstance(msg, m.RunStatus) and running and msg.round >= 1):
            self.running_round = max(self.running_round, min(k, self.rounds or k))

    # -- sending ------------------------------------------------------------------------------------
    def _remember(self, key: str, payload: bytes) -> None:
        """Remember a valid-shaped message of ours (so that capturing it does not count it as real)
        and refuse, as a last guard, anything that must never be forged."""
        if len(payload) > 256 * 1024:
            return
        try:
            msg = decode(key, payload)
        except InvalidMessage:
            return
        run = keys.run_of(key)
        if isinstance(msg, NEVER_VALID) or (isinstance(msg, m.RunStatus) and msg.phase in FOREVER):
            raise AssertionError(f"the flooder must never send a valid {type(msg).__name__} ({key})")
        if isinstance(msg, m.SlotClaim) and run == self.run_id and msg.slot is not None:
            assert not 0 <= msg.slot < max(len(self.robot_ids), 64), "a claim of a real slot"
        if len(self._own) < DIGESTS:
            self._own.add(hashlib.blake2b(encode(msg), digest_size=16).digest())

    async def _send(self, topic: Topic, key: str, payload: bytes, kind: str) -> None:
        if kind == REPLAY:  # the very bytes of a real message: seen again, it is not a new one
            self._own.add(hashlib.blake2b(payload, digest_size=16).digest())
        elif kind not in INVALID_KINDS:  # never valid by construction (tests/unit/test_fuzz_contracts.py)
            self._remember(key, payload)
        if topic.kind == "query":
            await self._query(key, payload)
        else:
            publish_raw = getattr(self.bus, "publish_raw")  # noqa: B009 (not on the Bus protocol)
            publish_raw(key, payload)
        self.report.sent += 1
        self.report.bytes_sent += len(payload)
        self.report.by_kind[kind] += 1
        self.report.by_pattern[pattern_name(topic)] += 1

    async def _query(self, key: str, payload: bytes) -> None:
        session = getattr(self.bus, "session", None)
        if session is not None:  # Zenoh: a get returns at once; its replies are counted later
            self._pending.append(
                (time.monotonic(), session.get(key, payload=payload, timeout=self.query_timeout_s))
            )
            self._count_replies(time.monotonic() - self.query_timeout_s - 0.5)
            return
        query_raw = getattr(self.bus, "query_raw", None)  # the in-memory bus: the handlers run here
        if query_raw is None:
            return
        try:
            replies = await query_raw(key, payload, self.query_timeout_s)
        except (TimeoutError, BusError):
            replies = []
        if replies:
            self.report.query_ok += len(replies)
        else:
            self.report.query_err += 1  # rejected by the queryable (or nobody serves the key)

    def _count_replies(self, before: float) -> None:
        """Count the replies of the Zenoh queries sent before `before` (they are complete)."""
        while self._pending and self._pending[0][0] < before:
            _, replies = self._pending.popleft()
            for reply in replies:  # the query is over (its timeout passed): this does not block
                if reply.ok is not None:
                    self.report.query_ok += 1
                else:
                    self.report.query_err += 1

    def _robot(self, topic: Topic) -> str:
        """The chunk for the pattern's wildcard: mostly a real robot id (or service name), else unknown."""
        real = self.robot_ids or ["r1"]
        if topic.pattern.count("*") > 1 and not per_robot(topic):  # e.g. telemetry/rejections/<service>
            real = ["world", "board", "metrics", *(f"robot.{r}" for r in real)]
        return self.rng.choice(real) if self.rng.random() < 0.8 else self.rng.choice(UNKNOWN_ROBOTS)

    def _schedule(self) -> list[tuple[Topic, str]]:
        cycle = [
            (topic, kind)
            for topic in TOPICS
            for kind in (QUERY_KINDS if topic.kind == "query" else PUB_KINDS)
            for _ in range(WEIGHTS.get(kind, 1))
        ]
        self.rng.shuffle(cycle)
        return cycle

    def _huge_size(self) -> int | None:
        if self.huge_left <= 0 or self.huge_bytes_left < 2 * MB:
            return None
        size = self.rng.randint(2 * MB, min(self.huge_max_bytes, self.huge_bytes_left))
        self.huge_left -= 1
        self.huge_bytes_left -= size
        return size

    def hostile(self, topic: Topic, kind: str) -> tuple[str, bytes, str] | None:
        """One hostile (key, payload, kind) for `topic`; None when nothing is captured to replay
        or mutate yet. The kind returned may differ (a spent huge budget becomes garbage)."""
        rid = self._robot(topic)
        key = key_of(topic, self.run_id, rid)
        doc = _example_doc(topic.model, self.run_id, rid, max(self.latest_round, 1))
        if kind == VALID_QUERY and topic.model in NEVER_VALID:
            kind = MISSING  # no well-formed StopRequest, ever
        if kind == HUGE:
            size = self._huge_size()
            if size is None:
                kind = GARBAGE
            else:
                return key, huge(doc, self.rng, size), HUGE
        if kind in INVALID_KINDS:
            pool = self.pool[pattern_name(topic)]
            if pool and self.rng.random() < 0.5:  # corrupt a real message rather than an example
                real = self.rng.choice(pool)
                key, doc = real.key, real.message.model_dump(mode="json")
            return key, corrupt(kind, doc, topic.model, self.rng), kind
        if kind == VALID_QUERY:
            return key, encode(self.valid_query(topic)), kind
        if kind == OTHER_RUN:
            other = key_of(topic, self.other_run, rid)
            if topic.model is m.StopRequest:  # never a valid stop request, on any run
                return other, corrupt(MISSING, doc, topic.model, self.rng), OTHER_RUN
            pool = self.pool[pattern_name(topic)]
            if pool and self.rng.random() < 0.7:  # a real message of ours, on the other run's key
                real = self.rng.choice(pool)
                robot = keys.robot_of(real.key) if per_robot(topic) else rid
                return key_of(topic, self.other_run, robot), real.payload, OTHER_RUN
            if topic.model in NEVER_VALID:
                return other, corrupt(WRONG_TYPE, doc, topic.model, self.rng), OTHER_RUN
            if topic.model is m.SlotClaim:
                return other, encode(self.valid_query(topic)), OTHER_RUN
            return other, orjson.dumps(doc), OTHER_RUN
        pool = self.pool[pattern_name(topic)]
        if not pool:
            return None
        real = self.rng.choice(pool)
        if kind == REPLAY:
            return real.key, real.payload, REPLAY
        mutated = self.mutate(real.key, real.message)
        if mutated is None:
            return None
        key, payload, how = mutated
        self.report.by_mutation[how] += 1
        return key, payload, MUTATED

    def valid_query(self, topic: Topic) -> m.Message:
        """A well-formed request that changes nothing (never a StopRequest: that one stops the run)."""
        who = f"flood-{self.rng.getrandbits(32):08x}"
        n = len(self.robot_ids) or 64
        if topic.model is m.ConfigQuery:
            return m.ConfigQuery(requester=who)
        if topic.model is m.SlotClaim:  # a slot outside the roster: refused
            slot = self.rng.choice([n + self.rng.randint(64, 1000), -self.rng.randint(1, 1000)])
            return m.SlotClaim(instance_id=who, slot=slot)
        if topic.model is m.BoardQuery:
            return m.BoardQuery(round=self.rng.choice([None, 1, max(self.latest_round, 1), -5, 10**6]))
        if topic.model is m.MetricsStateQuery:
            return m.MetricsStateQuery(requester=who)
        if topic.model is m.SummariesQuery:
            return m.SummariesQuery(requester=who)
        raise ValueError(f"no harmless valid request on {topic.pattern} ({topic.model.__name__})")

    # -- detectable mutations of real messages ------------------------------------------------------
    def _past(self, value: int) -> int:
        return min(value, self.latest_round or value) - self.rng.randint(2, 1000)

    def _future_round(self, value: int) -> int:
        return max(value, self.latest_round, self.rounds or 0) + self.rng.randint(3, 1000)

    def _future_tick(self, value: int) -> int:
        beyond = (self.max_ticks + 3) if self.max_ticks is not None else value + 300
        return max(value + self.rng.randint(3, 1000), beyond)

    def mutate(self, key: str, msg: m.Message) -> tuple[str, bytes, str] | None:
        """A detectable variant of a real message: (key, payload, mutation), or None."""
        doc = msg.model_dump(mode="json")
        options: list[str] = ["schema_version", "range"]
        if isinstance(msg, m.ExportsWritten) or (isinstance(msg, m.RunStatus) and msg.phase in FOREVER):
            options = ["schema_version", "type"]  # never valid-shaped
        else:
            if isinstance(doc.get("round"), int) or isinstance(msg, m.BoundaryStart):
                options += ["round_past", "round_future"]
            if isinstance(doc.get("tick"), int):
                options += ["tick_past", "tick_future"]
            if "robot_id" in doc:
                options.append("robot_unknown")
                if per_robot(topic_for(key) or TOPICS[0]) and self._other_robot(key) is not None:
                    options.append("robot_other_key")
            if per_robot(topic_for(key) or TOPICS[0]):
                options.append("key_unknown_robot")
            if "run_id" in doc or (isinstance(msg, m.TickBatch) and msg.rows):
                options.append("run_id")
            if isinstance(msg, m.RobotJoined):
                options.append("instance_unknown")
            if isinstance(msg, m.RecordRow):
                options.append("seed")
            if isinstance(msg, m.RoundSummaryMsg):
                options.append("slot")
            if isinstance(msg, m.RowsAck):
                options.append("ack_ids")
            if isinstance(msg, m.Restore):
                options.append("stage_flip")  # the same epoch: a robot applies each epoch once
        how = self.rng.choice(options)
        doc = dict(doc)
        if how == "schema_version":
            doc["schema_version"] = self.rng.choice([2, 99])
        elif how == "type":
            doc = wrong_type(doc, self.rng)
        elif how == "range":
            doc = self._break_range(msg, doc)
        elif how in ("round_past", "round_future"):
            name = "policy_round" if isinstance(msg, m.BoundaryStart) else "round"
            shift = self._past if how == "round_past" else self._future_round
            doc[name] = shift(int(doc[name]))
        elif how == "tick_past":
            doc["tick"] = int(doc["tick"]) - self.rng.randint(2, 1000)
        elif how == "tick_future":
            doc["tick"] = self._future_tick(int(doc["tick"]))
        elif how == "robot_unknown":
            doc["robot_id"] = self.rng.choice(UNKNOWN_ROBOTS)
        elif how == "robot_other_key":  # every key with a robot id in the payload is a per-robot key
            other = self._other_robot(key)
            assert other is not None
            key = _replace_robot(key, keys.robot_of(key), other)
        elif how == "key_unknown_robot":
            robot = keys.robot_of(key)
            key = _replace_robot(key, robot, self.rng.choice(UNKNOWN_ROBOTS))
        elif how == "run_id":
            if "run_id" in doc:
                doc["run_id"] = self.other_run
            else:
                doc["rows"] = [{**row, "run_id": self.other_run} for row in doc["rows"]]
        elif how == "instance_unknown":
            doc["instance_id"] = f"flood-{self.rng.getrandbits(32):08x}"
        elif how == "seed":
            doc["seed"] = int(doc["seed"]) + self.rng.choice([-1, 1]) * self.rng.randint(3, 1000)
        elif how == "slot":
            doc["slot"] = int(doc["slot"]) + self.rng.randint(64, 1000)
        elif how == "ack_ids":
            doc["ids"] = [f"record/{self._future_round(1)}", f"ticks/{self._past(1)}", "nonsense"]
        elif how == "stage_flip":
            doc["stage"] = "round" if doc["stage"] == "policy" else "policy"
        return key, orjson.dumps(doc), how

    def _other_robot(self, key: str) -> str | None:
        try:
            mine = keys.robot_of(key)
        except ValueError:
            mine = None
        others = [r for r in self.robot_ids if r != mine]
        return self.rng.choice(others) if others else None

    def _break_range(self, msg: m.Message, doc: dict[str, Any]) -> dict[str, Any]:
        """A value outside its field's constraint: a negative round / tick / count, an unknown
        literal (action, phase, stage, source)."""
        for name in ("round", "tick", "policy_round", "epoch", "tokens", "tokens_spent", "llm_calls",
                     "committed", "slot"):  # fmt: skip
            info = type(msg).model_fields.get(name)
            if info is not None and any(getattr(c, "ge", None) is not None for c in info.metadata):
                doc[name] = -self.rng.randint(1, 1000)
                return doc
        for name in ("action", "phase", "stage", "source", "fallback", "ucb_arm", "current_arm"):
            if name in doc:
                doc[name] = self.rng.choice(["JUMP", "EXPLODE", "", "forward", "done "])
                return doc
        return future_schema(doc, self.rng)

    # -- the flood ------------------------------------------------------------------------------------
    async def flood(self, stop: asyncio.Event | None = None) -> FloodReport:
        """Send until `messages` are sent or `stop` is set, at most `rate` per second."""
        started = time.monotonic()
        self.report.started_at = time.time()
        schedule: list[tuple[Topic, str]] = []
        try:
            while self.report.sent < self.messages and not (stop is not None and stop.is_set()):
                due = int((time.monotonic() - started) * self.rate) + 1 - self.report.sent
                if due <= 0:
                    await asyncio.sleep(max(0.001, -due / self.rate))
                    continue
                for _ in range(min(due, 50, self.messages - self.report.sent)):
                    if not schedule:
                        schedule = self._schedule()
                    topic, kind = schedule.pop()
                    made = self.hostile(topic, kind)
                    if made is None:
                        self.report.skipped += 1
                        continue
                    key, payload, actual = made
                    await self._send(topic, key, payload, actual)
                await asyncio.sleep(0)  # let the services (and our capture) run
        finally:
            self.report.elapsed_s = time.monotonic() - started
            self.report.finished_at = time.time()
        return self.report

    async def close(self) -> None:
        if self._pending:  # the last queries' replies (each query ends within its timeout)
            await asyncio.sleep(
                max(0.0, self._pending[-1][0] + self.query_timeout_s + 0.2 - time.monotonic())
            )
            self._count_replies(time.monotonic())
        if self._capture is not None:
            self._capture.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._capture
        if self._sub is not None:
            self._sub.close()

    async def wait_running(self, timeout_s: float) -> bool:
        """Until a round runs (a Step or the world's status says so), at most `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while self.running_round < 1 and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        return self.running_round >= 1


def _replace_robot(key: str, robot: str, other: str) -> str:
    parts = key.split("/")
    i = len(parts) - 1 - parts[::-1].index(robot)
    parts[i] = other
    return "/".join(parts)


# -- the command ----------------------------------------------------------------------------------------
async def _main(run_id: str, connect: list[str], count: int, seed: int, rate: float, robots: int | None,
                wait_s: float) -> FloodReport:  # fmt: skip
    from services.bus.zenoh_bus import ZenohBus

    bus = await ZenohBus.connect(connect, mode="client", wait_s=10.0)
    try:
        ids = [f"r{i}" for i in range(1, robots + 1)] if robots else []
        flooder = Flooder(bus, run_id, seed=seed, messages=count, rate=rate, robot_ids=ids)
        await flooder.start(config_timeout_s=max(wait_s, 2.0))
        if wait_s > 0 and not await flooder.wait_running(wait_s):
            click.echo(f"run {run_id} is not running after {wait_s:.0f} s: flooding anyway", err=True)
        try:
            return await flooder.flood()
        finally:
            await flooder.close()
    finally:
        await bus.close()


@click.command()
@click.option("--run-id", required=True, help="The run to flood (its keys crossllm/RUN/...).")
@click.option(
    "--connect", default="tcp/127.0.0.1:7447", show_default=True, help="Zenoh endpoint(s), comma-separated."
)
@click.option("--messages", type=click.IntRange(min=1), default=10_000, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--rate",
    type=click.FloatRange(min=1.0),
    default=2000.0,
    show_default=True,
    help="Messages per second, at most.",
)
@click.option(
    "--robots",
    type=click.IntRange(min=1, max=64),
    default=None,
    help="Roster size (r1..rN) when the world does not answer the configuration query.",
)
@click.option(
    "--wait-running",
    "wait_s",
    type=click.FloatRange(min=0.0),
    default=30.0,
    show_default=True,
    help="Seconds to wait for the run to be in a round before flooding (0: at once).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the counts as JSON.")
def main(run_id: str, connect: str, messages: int, seed: int, rate: float, robots: int | None, wait_s: float,
         as_json: bool) -> None:  # fmt: skip
    """Flood one run with hostile messages on every key of the topic map; print what was sent."""
    logging.basicConfig(level=logging.ERROR)  # our own subscription drops our garbage: not worth a line each
    endpoints = [e.strip() for e in connect.split(",") if e.strip()]
    try:
        report = asyncio.run(_main(run_id, endpoints, messages, seed, rate, robots, wait_s))
    except KeyboardInterrupt:
        sys.exit(130)
    click.echo(json.dumps(report.as_dict(), indent=2) if as_json else report.table())


if __name__ == "__main__":
    main()
