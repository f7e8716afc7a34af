"""The metrics service: ingests every row the robots publish, stores it in SQLite, writes exports.

Rows are keyed by (round, slot[, tick]) and the first row of a key wins (a re-sent identical row
is a no-op, a different one a counted conflict), so a re-sent message never duplicates a record;
each row is acknowledged to its robot once committed, and the robot re-sends what is not
acknowledged. Round k commits when the store holds every row of rounds
1..k (the world starts round k+1 only then). After round K it writes the run directory exactly
as an in-process run does and announces it. Restarted, it reopens its store and carries on.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import re
import sqlite3
import sys
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import click
import orjson

from contracts import keys
from contracts import messages as m
from contracts.rows import row_id
from services import durable, health, runtime
from services.bus import Bus, Dispatch, Handler, Subscription, query_handler
from services.run_dir import STORE_FILE, write_run
from shared.config import ExperimentConfig
from shared.control.factory import calls_llm_per_tick
from shared.evaluation import evaluates_after
from shared.experiment import RunResult
from shared.metrics.summary import RoundOutcome
from shared.robot.board import board_view_rows, build_board
from shared.robot.boundary import calls_writer
from shared.robot.ucb import platform_lower_bound

log = logging.getLogger("crossllm.metrics")
REJECTIONS_FILE = "rejections.json"  # what every service rejected (written only when any did)
LATE_REPORTS_S = 5.0
"""How long metrics, once the run ended, still takes the other services' last rejection reports:
each publishes its totals as it exits (services/runtime.py run_on_bus), after the world's end
that metrics saw; metrics stops waiting as soon as every other service's liveliness token is gone
(the report goes out before the token), or after this long."""
GROUP_MAX = 256  # rows committed as one group at most (a steady inflow still gets acknowledged)
Row = TypeVar("Row", m.TickBatch, m.RecordRow, m.LlmCallRow, m.RoundSummaryMsg)
Kept = TypeVar("Kept", m.TickRow, m.RecordRow, m.LlmCallRow)

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS records (round INTEGER, slot INTEGER, row BLOB, PRIMARY KEY (round, slot));
CREATE TABLE IF NOT EXISTS ticks (round INTEGER, tick INTEGER, slot INTEGER, row BLOB,
                                  PRIMARY KEY (round, tick, slot));
CREATE TABLE IF NOT EXISTS tick_batches (round INTEGER, slot INTEGER, llm_calls INTEGER, digest TEXT,
                                         PRIMARY KEY (round, slot));
-- phase 0: the boundary call producing round `round`'s policy; phase 1: tick calls during it
CREATE TABLE IF NOT EXISTS llm_calls (round INTEGER, phase INTEGER, tick INTEGER, slot INTEGER, row BLOB,
                                      PRIMARY KEY (round, phase, tick, slot));
CREATE TABLE IF NOT EXISTS summaries (round INTEGER, slot INTEGER, row BLOB, PRIMARY KEY (round, slot));
-- the evaluation episodes after round `round` (issue #11 item 1): the world's EvalBatch rows
CREATE TABLE IF NOT EXISTS evals (round INTEGER PRIMARY KEY, rows BLOB);
"""
_GROUP = re.compile(r"robots\.(\d{1,4})-(\d{1,4})")
_COUNTS = (  # what a round needs of each slot, counted in one query (MetricsStore.missing)
    ("record", "COUNT(*) FROM records WHERE {where} GROUP BY slot"),
    ("ticks", "COUNT(*) FROM tick_batches WHERE {where} GROUP BY slot"),
    ("summary", "COUNT(*) FROM summaries WHERE {where} GROUP BY slot"),
    ("boundary", "COUNT(*) FROM llm_calls WHERE {where} AND phase = 0 GROUP BY slot"),
    ("announced", "llm_calls FROM tick_batches WHERE {where}"),
    ("tick_calls", "COUNT(*) FROM llm_calls WHERE {where} AND phase = 1 GROUP BY slot"),
)


def _row(msg: m.Message) -> dict[str, Any]:
    return msg.model_dump(exclude={"schema_version"})


Stored = Literal["new", "same", "conflict"]
"""What storing a row did: stored it, found the identical row (a re-send), or found a different
row under the same key (kept: the first row of a key wins)."""


class StoreOfAnotherRun(RuntimeError):
    """The store at a path holds another run's rows."""


class MetricsStore:
    """SQLite (the embedded default) holding one run's rows, keyed by its run id: opening the
    store of another run raises StoreOfAnotherRun (the service moves it aside)."""

    def __init__(self, path: Path | str, run_id: str) -> None:
        self.db = sqlite3.connect(str(path))
        # WAL + FULL: every commit fsyncs the WAL before it returns, so a row is on disk before it
        # is acknowledged (a robot forgets an acknowledged row). WAL + NORMAL survived the process
        # being killed but not a power loss: it fsyncs only at WAL checkpoints, so the last commits
        # (rows their robots no longer hold) could vanish and the round never commit again (issue
        # #21; its cost per row is in `make bench`, which turns services.durable.SYNC off to compare).
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute(f"PRAGMA synchronous={'FULL' if durable.SYNC else 'NORMAL'}")
        self.db.executescript(SCHEMA)
        columns = {row[1] for row in self.db.execute("PRAGMA table_info(tick_batches)")}
        if "digest" not in columns:  # a store written before batches were fingerprinted
            self.db.execute("ALTER TABLE tick_batches ADD COLUMN digest TEXT")
        found = self.db.execute("SELECT value FROM meta WHERE key = 'run_id'").fetchone()
        if found is None:
            with self.db:
                self.db.execute("INSERT INTO meta VALUES ('run_id', ?)", (run_id,))
        elif found[0] != run_id:
            self.db.close()
            raise StoreOfAnotherRun(f"{path} holds the rows of run {found[0]!r}, not {run_id!r}")
        self.run_id = run_id
        self.deferred = False  # True: rows wait in the open transaction for `commit` (a group)
        if str(path) != ":memory:":  # the store's and its WAL's names are durable too (once)
            durable.fsync_dir(Path(path).resolve().parent)

    def close(self) -> None:
        self.db.close()

    @contextlib.contextmanager
    def _write(self) -> Iterator[None]:
        """One row's writes: committed at once (one fsync each), or with `deferred` left in the
        open transaction until `commit` makes the whole group durable with one fsync."""
        if not self.deferred:
            with self.db:
                yield
            return
        if not self.db.in_transaction:
            self.db.execute("BEGIN")
        self.db.execute("SAVEPOINT row")  # a row that fails half-way leaves nothing in the group
        try:
            yield
        except BaseException:
            self.db.execute("ROLLBACK TO row")
            raise
        finally:
            self.db.execute("RELEASE row")

    def commit(self) -> None:
        """Make every deferred write durable (WAL + synchronous FULL: one fsync for the group)."""
        self.db.commit()

    def _existing(self, sql: str, args: tuple[Any, ...], blob: bytes | str) -> Stored | None:
        found = self.db.execute(sql, args).fetchone()
        if found is None:
            return None
        return "same" if found[0] == blob else "conflict"

    def add_ticks(self, slot: int, batch: m.TickBatch) -> Stored:
        rows = [(r.round, r.tick, slot, orjson.dumps(_row(r))) for r in batch.rows]
        digest = hashlib.sha256(b"".join(row[3] for row in rows) + str(batch.llm_calls).encode()).hexdigest()
        sql = "SELECT digest FROM tick_batches WHERE round = ? AND slot = ?"
        if (seen := self._existing(sql, (batch.round, slot), digest)) is not None:
            return seen
        with self._write():
            self.db.execute("DELETE FROM ticks WHERE round = ? AND slot = ?", (batch.round, slot))
            self.db.executemany("INSERT INTO ticks VALUES (?, ?, ?, ?)", rows)
            self.db.execute(
                "INSERT INTO tick_batches VALUES (?, ?, ?, ?)", (batch.round, slot, batch.llm_calls, digest)
            )
        return "new"

    def add_record(self, slot: int, record: m.RecordRow) -> Stored:
        blob = orjson.dumps(_row(record))
        sql = "SELECT row FROM records WHERE round = ? AND slot = ?"
        if (seen := self._existing(sql, (record.round, slot), blob)) is not None:
            return seen
        with self._write():
            self.db.execute("INSERT INTO records VALUES (?, ?, ?)", (record.round, slot, blob))
        return "new"

    def add_summary(self, slot: int, summary: m.RoundSummaryMsg) -> Stored:
        blob = orjson.dumps(summary.model_dump(mode="json"))
        sql = "SELECT row FROM summaries WHERE round = ? AND slot = ?"
        if (seen := self._existing(sql, (summary.round, slot), blob)) is not None:
            return seen
        with self._write():
            self.db.execute("INSERT INTO summaries VALUES (?, ?, ?)", (summary.round, slot, blob))
        return "new"

    def add_llm_call(self, slot: int, call: m.LlmCallRow) -> Stored:
        row = _row(call)
        if row["tick"] is None:
            del row["tick"]  # boundary calls carry no tick, as in-process
        phase, tick = (0, 0) if call.tick is None else (1, call.tick)
        blob = orjson.dumps(row)
        sql = "SELECT row FROM llm_calls WHERE round = ? AND phase = ? AND tick = ? AND slot = ?"
        if (seen := self._existing(sql, (call.round, phase, tick, slot), blob)) is not None:
            return seen
        with self._write():
            self.db.execute("INSERT INTO llm_calls VALUES (?, ?, ?, ?, ?)", (call.round, phase, tick, slot,
                                                                            blob))  # fmt: skip
        return "new"

    def add_evals(self, batch: m.EvalBatch) -> Stored:
        """The evaluation episodes after a round; the first batch of a round is kept."""
        blob = orjson.dumps([_row(r) for r in batch.rows])
        sql = "SELECT rows FROM evals WHERE round = ?"
        if (seen := self._existing(sql, (batch.round,), blob)) is not None:
            return seen
        with self._write():
            self.db.execute("INSERT INTO evals VALUES (?, ?)", (batch.round, blob))
        return "new"

    def has_evals(self, round_index: int) -> bool:
        return self.db.execute("SELECT 1 FROM evals WHERE round = ?", (round_index,)).fetchone() is not None

    def has_batch(self, round_index: int, slot: int) -> bool:
        found = self.db.execute(
            "SELECT 1 FROM tick_batches WHERE round = ? AND slot = ?", (round_index, slot)
        )
        return found.fetchone() is not None

    def missing(
        self, round_index: int, n_slots: int, boundary_calls: bool, slot: int | None = None
    ) -> dict[int, list[str]]:
        """What round `round_index` still lacks, per roster slot (empty: the round is complete);
        with `slot`, what that one slot lacks (index lookups, not a scan of the round). One query."""
        where = "round = ?" if slot is None else "round = ? AND slot = ?"
        args = (round_index,) if slot is None else (round_index, slot)
        counts: dict[str, dict[int, int]] = {kind: {} for kind, _ in _COUNTS}
        sql = " UNION ALL ".join(
            f"SELECT '{kind}', slot, {query}".format(where=where) for kind, query in _COUNTS
        )
        for kind, i, n in self.db.execute(sql, args * len(_COUNTS)):
            counts[kind][int(i)] = int(n)
        out: dict[int, list[str]] = {}
        for i in range(n_slots) if slot is None else (slot,):
            lacks = [kind for kind in ("record", "ticks", "summary") if not counts[kind].get(i)]
            if boundary_calls and not counts["boundary"].get(i):
                lacks.append("boundary llm call")
            short = counts["announced"].get(i, 0) - counts["tick_calls"].get(i, 0)
            if short > 0:
                lacks.append(f"{short} tick llm call(s)")
            if lacks:
                out[i] = lacks
        return out

    def boundary_tokens(self, through_round: int) -> int:
        """Prompt + completion tokens of the boundary calls producing policies 1..through_round."""
        total = 0
        for (blob,) in self.db.execute(
            "SELECT row FROM llm_calls WHERE phase = 0 AND round <= ?", (through_round,)
        ):
            row = orjson.loads(blob)
            total += (row["prompt_tokens"] or 0) + (row["completion_tokens"] or 0)
        return total

    def summaries(self) -> list[m.RoundSummaryMsg]:
        return [
            m.RoundSummaryMsg.model_validate(orjson.loads(blob))
            for (blob,) in self.db.execute("SELECT row FROM summaries ORDER BY round, slot")
        ]

    def _rows(self, model: type[Kept], sql: str) -> list[Kept]:
        """Stored rows as their models (validated again: the store is a file another process wrote)."""
        return [model.model_validate_json(blob) for (blob,) in self.db.execute(sql)]

    def result(self, cfg: ExperimentConfig, run_id: str) -> RunResult:
        """The run's rows in the in-process order: by round, then tick, then roster slot."""
        result = RunResult(cfg, run_id)
        result.records = self._rows(m.RecordRow, "SELECT row FROM records ORDER BY round, slot")
        result.ticks = self._rows(m.TickRow, "SELECT row FROM ticks ORDER BY round, tick, slot")
        batches = self.db.execute("SELECT rows FROM evals ORDER BY round")
        result.evals = [m.EvalRow.model_validate(row) for (blob,) in batches for row in orjson.loads(blob)]
        result.llm_calls = self._rows(
            m.LlmCallRow, "SELECT row FROM llm_calls ORDER BY round, phase, tick, slot"
        )
        result.outcomes = [
            RoundOutcome(r.robot_id, r.round, r.success, r.finish_tick, r.lower_bound) for r in result.records
        ]
        if cfg.board and not cfg.board_delivery.perfect and cfg.rounds > 1:
            # board_views.jsonl: the views are a pure function of the true boards (the robots
            # computed theirs the same way from the board history), rebuilt here from the summaries
            by_round: dict[int, list[m.RoundSummaryMsg]] = {}
            for msg in self.summaries():
                by_round.setdefault(msg.round, []).append(msg)
            boards = {k: build_board(k, sorted(msgs, key=lambda s: s.slot))
                      for k, msgs in by_round.items() if k < cfg.rounds}  # fmt: skip
            ids = [slot.robot_id for slot in cfg.robots]
            result.board_views = board_view_rows(run_id, boards, len(ids), cfg.rounds, cfg.board_delivery,
                                                 cfg.seed, cfg.max_ticks, ids)  # fmt: skip
        return result


def open_store(path: Path, run_id: str) -> MetricsStore:
    """The run's store at `path`; another run's store found there is moved aside (and logged)."""
    try:
        return MetricsStore(path, run_id)
    except StoreOfAnotherRun as exc:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        aside = path.with_name(f"{path.stem}.previous-{stamp}{path.suffix}")
        n = 1
        while aside.exists():  # never replace an earlier one
            n += 1
            aside = path.with_name(f"{path.stem}.previous-{stamp}-{n}{path.suffix}")
        path.rename(aside)
        log.warning("%s; moved it to %s and started a new store", exc, aside.name)
        return MetricsStore(path, run_id)


@dataclass
class MetricsService:
    """Stores every row, acknowledges it once committed, and commits rounds in order: round k
    commits when the store holds every row of rounds 1..k. After round K it writes the exports
    and stays up (answering the world's state queries) until the world ends the run."""

    bus: Bus
    run_id: str
    cfg: ExperimentConfig
    out_dir: Path
    db_path: Path | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    committed: int = 0
    exports_written: bool = False
    reports: dict[str, m.RejectionReport] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.slots = {slot.robot_id: i for i, slot in enumerate(self.cfg.robots)}
        self.order = [slot.robot_id for slot in self.cfg.robots]
        self.tick_calls = calls_llm_per_tick(self.cfg)
        self.store: MetricsStore | None = None
        # the slots whose rows of round `_ready_round` (= committed + 1 when current) are all stored:
        # a slot's completeness only grows, so a new row checks its own slot, not the whole round
        self._ready: set[int] = set()
        self._ready_round = 0
        self._after_commit: list[Callable[[], Awaitable[None]]] = []  # what waits for the group's commit
        self._announced = 0  # the last round a RoundCommitted went out for

    def _reject(self, key: str, reason: str, detail: str) -> None:
        self.bus.stats.rejections.note(key, reason, f"metrics: {detail}")

    def _slot_of(self, key: str, row: Row) -> int | None:
        """The roster slot of a row that fits the protocol (None, counted, when it does not): the
        robot's own key, this run, a round not past the next one to commit (a boundary call may
        run one ahead: it writes the next round's policy), ticks in order within T_max."""
        robot_id = keys.robot_of(key)
        slot = self.slots.get(robot_id)
        kind = type(row).__name__
        if slot is None:
            self._reject(key, "unknown_robot", f"{kind} from {robot_id}")
            return None
        if row.robot_id != robot_id:
            self._reject(key, "wrong_sender", f"{kind} of {row.robot_id} on {robot_id}'s key")
            return None
        ahead = 2 if isinstance(row, m.LlmCallRow) and row.tick is None else 1
        if not 1 <= row.round <= self.cfg.rounds:
            self._reject(key, "invalid", f"{kind} of round {row.round} (K = {self.cfg.rounds})")
            return None
        if row.round > self.committed + ahead:
            self._reject(key, "future", f"{kind} of round {row.round} (round {self.committed} committed)")
            return None
        problem = self._inconsistent(row, slot)
        if problem:
            self._reject(key, "invalid", f"{kind} of {robot_id} round {row.round}: {problem}")
            return None
        return slot

    def _inconsistent(self, row: Row, slot: int) -> str:
        """What in a row contradicts its own robot, round or this run ('' when nothing does)."""
        cfg = self.cfg
        if isinstance(row, m.TickBatch):
            ticks = [r.tick for r in row.rows]
            if ticks != list(range(len(ticks))) or len(ticks) > cfg.max_ticks:
                return f"ticks are not 0..n-1 within T_max = {cfg.max_ticks}"
            own = (self.run_id, row.robot_id, row.round)
            if any((r.run_id, r.robot_id, r.round) != own for r in row.rows):
                return "a tick row of another run, robot or round"
        elif isinstance(row, m.RecordRow):
            if (row.run_id, row.config, row.seed) != (self.run_id, cfg.config, cfg.seed):
                return f"run {row.run_id} / {row.config} / seed {row.seed}"
        elif isinstance(row, m.LlmCallRow):
            if (row.stage == "tick") != (row.tick is not None):
                return f"a {row.stage} call with tick {row.tick}"
            if row.tick is not None and not (self.tick_calls and 0 <= row.tick < cfg.max_ticks):
                return f"tick call at {row.tick} (tick-level calls: {self.tick_calls}, T_max {cfg.max_ticks})"
            if row.tick is None and not calls_writer(cfg, row.round):
                return f"a boundary call of policy {row.round}, which asks no policy writer"
            if row.model != cfg.robots[slot].model:
                return f"model {row.model!r}, not {cfg.robots[slot].model!r}"
        elif row.slot != slot:
            return f"slot {row.slot}, not {slot}"
        return ""

    def _missing(self, round_index: int) -> list[str]:
        assert self.store is not None
        lacks = self.store.missing(round_index, len(self.order), calls_writer(self.cfg, round_index))
        out = [f"{self.order[slot]}: {', '.join(kinds)}" for slot, kinds in sorted(lacks.items())]
        if evaluates_after(self.cfg, round_index) and not self.store.has_evals(round_index):
            out.append("world: evaluation episodes")
        return out

    def _eval_problem(self, batch: m.EvalBatch) -> str:
        """What in an EvalBatch contradicts this run ('' when nothing does)."""
        cfg, k = self.cfg, batch.round
        if not evaluates_after(cfg, k):
            return f"no evaluation follows round {k} (eval_every = {cfg.eval_every}, K = {cfg.rounds})"
        want = [(e, rid) for e in range(1, cfg.eval_episodes + 1) for rid in self.order]
        if [(r.episode, r.robot_id) for r in batch.rows] != want:
            return f"rows are not episodes 1..{cfg.eval_episodes} x the roster, by episode then slot"
        for r in batch.rows:
            slot = cfg.robots[self.slots[r.robot_id]]
            d0 = cfg.start_distance(slot)
            if (r.run_id, r.config, r.seed, r.after_round) != (self.run_id, cfg.config, cfg.seed, k):
                return f"a row of run {r.run_id} / {r.config} / seed {r.seed} / after round {r.after_round}"
            bound = platform_lower_bound(d0, slot.platform.max_step if slot.platform else None)
            if r.start_distance != d0 or r.lower_bound != bound:
                return f"{r.robot_id}: start distance {r.start_distance} / L {r.lower_bound} (want {d0!r})"
            if r.finish_tick > cfg.max_ticks or (not r.success and r.finish_tick != cfg.max_ticks):
                return f"{r.robot_id}/{r.episode}: finish tick {r.finish_tick} (T_max {cfg.max_ticks})"
        return ""

    async def _on_evals(self, key: str, batch: m.EvalBatch) -> None:
        """Store the evaluation episodes after a round (a repeat is a no-op), commit rounds."""
        if self.store is None:
            return
        if batch.round > self.committed + 1:
            what = f"EvalBatch of round {batch.round} (round {self.committed} committed)"
            self._reject(key, "future", what)
            return
        problem = self._eval_problem(batch)
        if problem:
            self._reject(key, "invalid", f"EvalBatch of round {batch.round}: {problem}")
            return
        stored = self.store.add_evals(batch)
        if stored == "conflict":
            self._reject(key, "conflict", f"a different EvalBatch of round {batch.round}: the first is kept")
        if stored == "new" and batch.round == self.committed + 1:
            await self._advance()

    def _robots_ready(self, slot: int) -> bool:
        """Whether every robot's rows of round committed + 1 are stored, now that `slot` stored a
        new one: a round read in full from the store once (when it becomes the next to commit),
        then one slot per new row; `_advance` checks the whole round again before committing."""
        assert self.store is not None
        nxt, n = self.committed + 1, len(self.order)
        if self._ready_round != nxt:
            calls = calls_writer(self.cfg, nxt)
            self._ready = set(range(n)) - set(self.store.missing(nxt, n, calls))
            self._ready_round = nxt
        elif slot not in self._ready and not self.store.missing(
            nxt, n, calls_writer(self.cfg, nxt), slot=slot
        ):
            self._ready.add(slot)
        return len(self._ready) == n

    async def _advance(self) -> None:
        """Commit every complete round after the last committed one; write the exports after K.
        What it announces (RoundCommitted, the exports) waits for the group's fsync."""
        assert self.store is not None
        while self.committed < self.cfg.rounds and not self._missing(self.committed + 1):
            self.committed += 1
            log.info("round %d committed", self.committed)
        await self._once_durable(self._announce)

    async def _announce(self) -> None:
        """RoundCommitted for rounds not yet announced; the exports once round K committed."""
        assert self.store is not None
        if self.committed > self._announced:
            self._announced = self.committed
            await self.bus.publish(
                keys.metrics_committed(self.run_id), m.RoundCommitted(round=self.committed)
            )
        if self.committed == self.cfg.rounds and not self.exports_written:
            result = self.store.result(self.cfg, self.run_id)
            self.summary = write_run(self.out_dir, result)
            self.exports_written = True
            done = m.ExportsWritten(
                out_dir=str(self.out_dir), records=len(result.records), ticks=len(result.ticks),
                llm_calls=len(result.llm_calls), summary=self.summary,
            )  # fmt: skip
            log.info("exports written to %s", self.out_dir)
            await self.bus.publish(keys.metrics_done(self.run_id), done)

    def _row_handler(self, add: Callable[[MetricsStore, int, Row], Stored]) -> Handler[Row, str]:
        """Store a robot's row (a re-sent one is a no-op), acknowledge it, commit rounds."""

        async def handle(key: str, row: Row) -> str | None:
            slot = self._slot_of(key, row)
            if slot is None or self.store is None:
                return None
            stored = add(self.store, slot, row)
            if stored == "conflict":  # still acknowledged: a row of that id is stored
                what = f"a different {type(row).__name__} {row_id(row)}: the first is kept"
                self._reject(key, "conflict", what)
            ack = m.RowsAck(robot_id=self.order[slot], ids=[row_id(row)])
            ack_key = keys.metrics_ack(self.run_id, self.order[slot])
            await self._once_durable(lambda: self.bus.publish(ack_key, ack))
            # a tick call completes its round only once the TickBatch announcing it is in (the
            # per-tick LLM sends thousands of them a round: no full round check for each)
            tick_call = isinstance(row, m.LlmCallRow) and row.tick is not None
            if (
                stored == "new"
                and row.round == self.committed + 1
                and not (tick_call and not self.store.has_batch(row.round, slot))
                and self._robots_ready(slot)
            ):
                await self._advance()
            return None

        return handle

    async def _once_durable(self, action: Callable[[], Awaitable[None]]) -> None:
        """`action` now if the store commits every row itself, else after the group's commit."""
        assert self.store is not None
        if self.store.deferred:
            self._after_commit.append(action)
        else:
            await action()

    async def _flush(self) -> None:
        """Group commit: the rows stored since the last flush become durable with one fsync, and
        only then are they acknowledged and the rounds they completed announced, in arrival
        order. A row per transaction cost a WAL fsync each: 3N + calls of them at a round's end.
        (A round counts as committed within its group, so the next round's rows that arrive in
        the same group are not refused as future ones; nobody hears of it before the fsync.)"""
        if not self._after_commit or self.store is None:
            return
        self.store.commit()
        actions, self._after_commit = self._after_commit, []
        for action in actions:
            await action()

    async def _ingest(self, dispatch: Dispatch[str], inbox: Subscription) -> str:
        """Handle every sample in order until a handler returns the run's end phase; the rows
        stored meanwhile are committed as a group whenever nothing more is waiting in the inbox
        (or GROUP_MAX rows are), before any of them is acknowledged."""
        while True:
            if self._after_commit and (inbox.queue.empty() or len(self._after_commit) >= GROUP_MAX):
                await self._flush()
            phase = await dispatch(await inbox.get())
            if phase is not None:
                await self._flush()
                return phase

    async def _on_state(self, key: str, request: m.MetricsStateQuery) -> m.Message:
        assert self.store is not None
        await self._flush()  # what it reports holding is durable (and its acks out)
        nxt = self.committed + 1
        return m.MetricsState(
            run_id=self.run_id, committed=self.committed,
            tokens_through_committed=self.store.boundary_tokens(self.committed),
            missing=self._missing(nxt) if nxt <= self.cfg.rounds else [],
            exports_written=self.exports_written,
            tokens_through=None if request.tokens_through is None else self.store.boundary_tokens(
                request.tokens_through),
        )  # fmt: skip

    async def _on_summaries(self, key: str, request: m.SummariesQuery) -> m.Message:
        assert self.store is not None
        await self._flush()  # only durable rows leave the store
        return m.SummariesReply(summaries=self.store.summaries())

    async def _on_rejections(self, key: str, report: m.RejectionReport) -> None:
        """Keep each service's latest rejection counts; `rejections.json` in the run directory
        holds them (with this service's own), rewritten as they change."""
        services = {"world", "board", *(f"robot.{rid}" for rid in self.order)}
        group = _GROUP.fullmatch(report.service)  # a process of several robots: robots.<slot>-<slot>
        known = report.service in services or (
            group is not None and int(group[1]) <= int(group[2]) < len(self.order)
        )
        if not known or key != keys.telemetry_rejections(self.run_id, report.service):
            self._reject(key, "unknown_service", f"RejectionReport of {report.service!r}")
            return
        self.reports[report.service] = report
        self.write_rejections()

    def write_rejections(self) -> None:
        own = runtime.rejection_report("metrics", self.bus.stats.rejections)
        reports = {**self.reports, "metrics": own}
        if not any(r.total for r in reports.values()):
            return
        doc = {
            "run_id": self.run_id,
            "total": sum(r.total for r in reports.values()),
            "services": {name: r.model_dump(exclude={"schema_version", "service"})
                         for name, r in sorted(reports.items())},
        }  # fmt: skip
        path = self.out_dir / REJECTIONS_FILE
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(orjson.dumps(doc, option=orjson.OPT_INDENT_2))
        tmp.replace(path)

    async def _last_reports(self, inbox: Subscription, wait_s: float = LATE_REPORTS_S) -> None:
        """The rejection reports the other services send as they exit, until none of them is left
        (their liveliness tokens gone) or `wait_s` passed: a forgery rejected in the run's last
        seconds is in rejections.json too. Every other message is late and ignored."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait_s
        watch = self.bus.watch_presence(keys.alive_all(self.run_id))
        me = keys.alive(self.run_id, "metrics")
        alive: set[str] = set()
        try:
            while (left := deadline - loop.time()) > 0:
                while not watch.queue.empty():
                    change = watch.queue.get_nowait()
                    if change.key != me:
                        (alive.add if change.alive else alive.discard)(change.key)
                if not alive and loop.time() - (deadline - wait_s) > 0.2:  # the history had its turn
                    break
                try:
                    sample = await inbox.get(min(left, 0.1))
                except TimeoutError:
                    continue
                if isinstance(sample.message, m.RejectionReport):
                    await self._on_rejections(sample.key, sample.message)
        finally:
            watch.close()

    async def run(self) -> str:
        """Ingest, acknowledge and commit until the world ends the run; returns its last phase."""
        rid = self.run_id
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.store = open_store(self.db_path or self.out_dir / STORE_FILE, rid)
        inbox = self.bus.subscribe(
            keys.telemetry_ticks_all(rid),
            keys.telemetry_record_all(rid),
            keys.telemetry_llm_all(rid),
            keys.board_summary_all(rid),
            keys.world_evals(rid),
            keys.world_status(rid),
            keys.telemetry_rejections_any(rid),
        )
        served = [
            self.bus.serve(keys.metrics_state(rid), query_handler(m.MetricsStateQuery, self._on_state)),
            self.bus.serve(keys.metrics_summaries(rid), query_handler(m.SummariesQuery, self._on_summaries)),
        ]
        token = self.bus.token(keys.alive(rid, "metrics"))
        end = runtime.WorldEnd(self.bus, rid)
        dispatch = (
            Dispatch[str]("metrics", self.bus.stats.rejections)
            .on(m.RunStatus, end.status)
            .on(m.RejectionReport, self._on_rejections)
            .on(m.TickBatch, self._row_handler(MetricsStore.add_ticks))
            .on(m.RecordRow, self._row_handler(MetricsStore.add_record))
            .on(m.LlmCallRow, self._row_handler(MetricsStore.add_llm_call))
            .on(m.RoundSummaryMsg, self._row_handler(MetricsStore.add_summary))
            .on(m.EvalBatch, self._on_evals)
        )
        try:
            await self._advance()  # a reopened store may already hold committed rounds
            if self.committed:
                log.info("reopened the store of run %s: rounds 1..%d committed", rid, self.committed)
            self.store.deferred = True  # group commits (`_ingest`)
            phase = await runtime.serve_until_end(self._ingest(dispatch, inbox), end)
            await self._last_reports(inbox)
            return phase
        finally:
            self.write_rejections()
            token.close()
            for handle in served:
                handle.close()
            inbox.close()
            self.store.close()


# -- the process: `python -m services.metrics` (what `crossllm serve metrics` executes) ------
def serve(run_id: str, connect: list[str], out_dir: Path) -> int:
    async def body(bus: Bus) -> int:
        cfg, _ = await runtime.fetch_config(bus, run_id, runtime.instance_name())
        service = MetricsService(bus, run_id, cfg, out_dir)
        log.info("metrics of run %s up, writing to %s", run_id, out_dir)
        health.mark_up()
        phase = await runtime.until_world_gone(bus, run_id, "metrics", service.run())
        return runtime.finished("metrics", run_id, phase)

    return runtime.run_on_bus(connect, body, run_id, "metrics")


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@runtime.log_option
@click.option(
    "--out", envvar="CROSSLLM_OUT_DIR", type=click.Path(path_type=Path, file_okay=False), required=True
)
def main(run_id: str, connect: str, log_level: str, out: Path) -> None:
    """Metrics: stores every row in SQLite and writes the run directory."""
    runtime.setup_logging(log_level)
    sys.exit(serve(run_id, runtime.endpoints(connect), out))


if __name__ == "__main__":
    main()
