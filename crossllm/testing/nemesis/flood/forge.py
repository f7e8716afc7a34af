"""The hostile messages themselves (`Forger`, the payload half of `Flooder`): one (key, payload,
kind) per schedule slot, from examples, corruptions, replays and detectable mutations of the real
messages the flooder captured."""

from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass
from typing import Any

import orjson

from contracts import keys
from contracts import messages as m
from contracts.registry import TOPICS, Topic, encode, topic_for
from crossllm.testing.nemesis.flood.corruptions import corrupt, future_schema, huge, wrong_type
from crossllm.testing.nemesis.flood.examples import example_doc
from crossllm.testing.nemesis.flood.report import FloodReport
from crossllm.testing.nemesis.flood.vocabulary import (
    FOREVER,
    GARBAGE,
    HUGE,
    INVALID_KINDS,
    MB,
    MISSING,
    MUTATED,
    NEVER_VALID,
    OTHER_RUN,
    PUB_KINDS,
    QUERY_KINDS,
    REPLAY,
    UNKNOWN_ROBOTS,
    VALID_QUERY,
    WEIGHTS,
    WRONG_TYPE,
    key_of,
    pattern_name,
    per_robot,
)


# -- what the flooder keeps of the run -------------------------------------------------------------
@dataclass
class Captured:
    key: str
    message: m.Message
    payload: bytes


class Forger:
    """Makes the hostile messages; `Flooder` owns the state below and sends them."""

    rng: random.Random
    run_id: str
    robot_ids: list[str]
    rounds: int | None
    max_ticks: int | None
    huge_left: int
    huge_bytes_left: int
    huge_max_bytes: int
    other_run: str
    report: FloodReport
    pool: dict[str, deque[Captured]]
    latest_round: int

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
        doc = example_doc(topic.model, self.run_id, rid, max(self.latest_round, 1))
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


def _replace_robot(key: str, robot: str, other: str) -> str:
    parts = key.split("/")
    i = len(parts) - 1 - parts[::-1].index(robot)
    parts[i] = other
    return "/".join(parts)
