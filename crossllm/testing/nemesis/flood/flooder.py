"""The flood nemesis (issue #9, item 2): hostile messages on every key of one run, at a bounded rate.

    python -m crossllm.testing.nemesis.flood --run-id RUN --connect tcp/127.0.0.1:7447 \\
        --messages 10000 --seed 0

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
well-formed claim of a free roster slot). Those cannot be told from the real messages by their
content: what keeps them out is authentication (the run key, services/bus/signing.py, and the
secure profile's TLS + ACL). Against a keyed run the flooder is an insider only with the run key
(`--run-key-file`); without it every message is dropped as `unsigned` before it is decoded.

`FloodReport` counts what was sent by kind, by key pattern and by mutation.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import random
import time
from collections import deque
from collections.abc import Iterable
from typing import Any

from contracts import keys
from contracts import messages as m
from contracts.registry import TOPICS, InvalidMessage, Topic, decode, encode, topic_for
from crossllm.testing.nemesis.flood.forge import Captured, Forger
from crossllm.testing.nemesis.flood.report import FloodReport
from crossllm.testing.nemesis.flood.vocabulary import (
    DIGESTS,
    FOREVER,
    INVALID_KINDS,
    MB,
    NEVER_VALID,
    POOL,
    REPLAY,
    pattern_name,
)
from services.bus import Bus, BusError, Subscription, query_typed


class Flooder(Forger):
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
        query_later = getattr(self.bus, "query_later", None)
        if query_later is not None:  # Zenoh: a get returns at once; its replies are counted later
            self._pending.append((time.monotonic(), query_later(key, payload, self.query_timeout_s)))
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
