"""The metrics service's store: one run's rows in SQLite, keyed as the rows are (split out of
services/metrics.py, which re-exports its public names).

Rows are keyed by (round, slot[, tick]) and the first row of a key wins (a re-sent identical row
is a no-op, a different one a counted conflict). WAL + FULL sync: a row is on disk before it is
acknowledged.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, TypeVar

import orjson

from contracts import messages as m
from services import durable
from shared.config import ExperimentConfig
from shared.experiment import RunResult
from shared.metrics.summary import RoundOutcome
from shared.prices import NANO, nano_usd
from shared.robot.board import board_view_rows, build_board

log = logging.getLogger("crossllm.metrics")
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
-- the committed rounds the run's trackers logged (issue #23 item 1): each is logged once
CREATE TABLE IF NOT EXISTS tracked (round INTEGER PRIMARY KEY);
"""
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
        return self.boundary_spent(through_round)[0]

    def boundary_spent(self, through_round: int) -> tuple[int, float]:
        """Tokens and USD of the boundary calls producing policies 1..through_round (the cost
        summed in whole nano-dollars, as the world sums it)."""
        tokens = nanos = 0
        for (blob,) in self.db.execute(
            "SELECT row FROM llm_calls WHERE phase = 0 AND round <= ?", (through_round,)
        ):
            row = orjson.loads(blob)
            tokens += (row["prompt_tokens"] or 0) + (row["completion_tokens"] or 0)
            nanos += nano_usd(row.get("cost_usd", 0.0))
        return tokens, nanos / NANO

    def tracked_through(self) -> int:
        """The last round the trackers logged (0: none); rounds are logged in order."""
        found = self.db.execute("SELECT MAX(round) FROM tracked").fetchone()
        return int(found[0] or 0)

    def mark_tracked(self, round_index: int) -> None:
        with self.db:
            self.db.execute("INSERT OR IGNORE INTO tracked VALUES (?)", (round_index,))

    def round_rows(self, round_index: int) -> tuple[list[m.RecordRow], list[m.LlmCallRow]]:
        """A round's records (by slot) and its LLM calls: the boundary call that wrote its policy
        and its tick calls, by phase, tick, slot."""
        k = int(round_index)
        records = self._rows(m.RecordRow, f"SELECT row FROM records WHERE round = {k} ORDER BY slot")
        calls = self._rows(
            m.LlmCallRow, f"SELECT row FROM llm_calls WHERE round = {k} ORDER BY phase, tick, slot"
        )
        return records, calls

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
