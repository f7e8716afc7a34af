"""The metrics service: ingests every row the robots publish, stores it in SQLite, writes exports.

Rows are keyed by (round, slot[, tick]) and written with INSERT OR REPLACE, so a replayed message
never duplicates a record. When all N*K records, tick batches and LLM calls are in, it writes the
run directory exactly as an in-process run does and announces it.
"""

from __future__ import annotations

import logging
import sqlite3
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import click
import orjson

from crossllm.contracts import keys
from crossllm.contracts import messages as m
from crossllm.services import runtime
from crossllm.services.bus import Bus, Dispatch, Handler
from crossllm.services.run_dir import STORE_FILE, write_run
from crossllm.shared.config import ExperimentConfig
from crossllm.shared.experiment import RunResult
from crossllm.shared.exports import LLM_CALL_FIELDS, split_transcript
from crossllm.shared.metrics.summary import RoundOutcome

log = logging.getLogger("crossllm.metrics")
Row = TypeVar("Row", m.TickBatch, m.RecordRow, m.LlmCallRow)

SCHEMA = """
CREATE TABLE IF NOT EXISTS records (round INTEGER, slot INTEGER, row BLOB, PRIMARY KEY (round, slot));
CREATE TABLE IF NOT EXISTS ticks (round INTEGER, tick INTEGER, slot INTEGER, row BLOB,
                                  PRIMARY KEY (round, tick, slot));
CREATE TABLE IF NOT EXISTS tick_batches (round INTEGER, slot INTEGER, llm_calls INTEGER,
                                         PRIMARY KEY (round, slot));
-- phase 0: the boundary call producing round `round`'s policy; phase 1: tick calls during it
CREATE TABLE IF NOT EXISTS llm_calls (round INTEGER, phase INTEGER, tick INTEGER, slot INTEGER, row BLOB,
                                      PRIMARY KEY (round, phase, tick, slot));
"""
_LLM_EXTRA = ("policy_source", "clamped", "defaulted")


def _row(msg: m.Message) -> dict[str, Any]:
    return msg.model_dump(exclude={"schema_version"})


class MetricsStore:
    """SQLite (the embedded default) holding one run's rows."""

    def __init__(self, path: Path | str) -> None:
        self.db = sqlite3.connect(str(path))
        self.db.executescript(SCHEMA)

    def close(self) -> None:
        self.db.close()

    def add_ticks(self, slot: int, batch: m.TickBatch) -> None:
        rows = [(r.round, r.tick, slot, orjson.dumps(_row(r))) for r in batch.rows]
        with self.db:
            self.db.executemany("INSERT OR REPLACE INTO ticks VALUES (?, ?, ?, ?)", rows)
            self.db.execute(
                "INSERT OR REPLACE INTO tick_batches VALUES (?, ?, ?)", (batch.round, slot, batch.llm_calls)
            )

    def add_record(self, slot: int, record: m.RecordRow) -> None:
        with self.db:
            self.db.execute(
                "INSERT OR REPLACE INTO records VALUES (?, ?, ?)",
                (record.round, slot, orjson.dumps(_row(record))),
            )

    def add_llm_call(self, slot: int, call: m.LlmCallRow) -> None:
        row = _row(call)
        if row["tick"] is None:
            del row["tick"]  # boundary calls carry no tick, as in-process
        phase, tick = (0, 0) if call.tick is None else (1, call.tick)
        with self.db:
            self.db.execute(
                "INSERT OR REPLACE INTO llm_calls VALUES (?, ?, ?, ?, ?)",
                (call.round, phase, tick, slot, orjson.dumps(row)),
            )

    def tick_calls_announced(self) -> int:
        return int(self.db.execute("SELECT COALESCE(SUM(llm_calls), 0) FROM tick_batches").fetchone()[0])

    def counts(self) -> dict[str, int]:
        return {
            table: int(self.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
            for table in ("records", "tick_batches", "llm_calls", "ticks")
        }

    def _rows(self, sql: str) -> list[dict[str, Any]]:
        return [orjson.loads(blob) for (blob,) in self.db.execute(sql)]

    def result(self, cfg: ExperimentConfig, run_id: str) -> RunResult:
        """The run's rows in the in-process order: by round, then tick, then roster slot."""
        result = RunResult(cfg, run_id)
        result.records = self._rows("SELECT row FROM records ORDER BY round, slot")
        result.ticks = self._rows("SELECT row FROM ticks ORDER BY round, tick, slot")
        for wire in self._rows("SELECT row FROM llm_calls ORDER BY round, phase, tick, slot"):
            call, transcript = split_transcript(wire)
            extra = ("tick",) if "tick" in call else ()
            result.llm_calls.append({k: call[k] for k in (*LLM_CALL_FIELDS, *_LLM_EXTRA, *extra)})
            result.transcripts.append(transcript)
        result.outcomes = [
            RoundOutcome(r["robot_id"], r["round"], r["success"], r["finish_tick"], r["lower_bound"])
            for r in result.records
        ]
        return result


@dataclass
class MetricsService:
    bus: Bus
    run_id: str
    cfg: ExperimentConfig
    out_dir: Path
    db_path: Path | None = None
    summary: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.slots = {slot.robot_id: i for i, slot in enumerate(self.cfg.robots)}
        self.expected = len(self.slots) * self.cfg.rounds
        self.expected_calls = 0 if self.cfg.llm.backend == "none" else self.expected

    def _complete(self, store: MetricsStore) -> bool:
        c = store.counts()
        calls = self.expected_calls + store.tick_calls_announced()
        return c["records"] == c["tick_batches"] == self.expected and c["llm_calls"] == calls

    def _slot_of(self, key: str, msg: m.Message) -> int | None:
        """The roster slot of the robot whose per-robot key `key` is (None: not one of ours)."""
        try:
            robot_id = keys.robot_of(key)
        except ValueError:
            robot_id = key
        slot = self.slots.get(robot_id)
        if slot is None:
            log.warning("ignored %s from unknown robot %s", type(msg).__name__, robot_id)
        return slot

    def _row_handler(self, store: MetricsStore, add: Callable[[int, Row], None]) -> Handler[Row, str]:
        """Store a robot's row; when that completes the run, write the exports ("done")."""

        async def handle(key: str, row: Row) -> str | None:
            slot = self._slot_of(key, row)
            if slot is None:
                return None
            add(slot, row)
            if not self._complete(store):
                return None
            result = store.result(self.cfg, self.run_id)
            self.summary = write_run(self.out_dir, result)
            done = m.ExportsWritten(
                out_dir=str(self.out_dir), records=len(result.records), ticks=len(result.ticks),
                llm_calls=len(result.llm_calls), summary=self.summary,
            )  # fmt: skip
            await self.bus.publish(keys.metrics_done(self.run_id), done)
            return "done"

        return handle

    @staticmethod
    async def _on_status(key: str, status: m.RunStatus) -> str | None:
        return "failed" if status.phase == "failed" else None

    async def run(self) -> str:
        """Ingest until every row is in (exports written: "done") or the run failed ("failed")."""
        rid = self.run_id
        self.out_dir.mkdir(parents=True, exist_ok=True)
        store = MetricsStore(self.db_path or self.out_dir / STORE_FILE)
        inbox = self.bus.subscribe(
            keys.telemetry_ticks_all(rid),
            keys.telemetry_record_all(rid),
            keys.telemetry_llm_all(rid),
            keys.world_status(rid),
        )
        token = self.bus.token(keys.alive(rid, "metrics"))
        dispatch = (
            Dispatch[str]("metrics")
            .on(m.RunStatus, self._on_status)
            .on(m.TickBatch, self._row_handler(store, store.add_ticks))
            .on(m.RecordRow, self._row_handler(store, store.add_record))
            .on(m.LlmCallRow, self._row_handler(store, store.add_llm_call))
        )
        try:
            return await dispatch.run(inbox)
        finally:
            token.close()
            inbox.close()
            store.close()


# -- the process: `python -m crossllm.services.metrics` (what `crossllm serve metrics` executes) ------
def serve(run_id: str, connect: list[str], out_dir: Path) -> int:
    async def body(bus: Bus) -> int:
        cfg, _ = await runtime.fetch_config(bus, run_id, runtime.instance_name())
        service = MetricsService(bus, run_id, cfg, out_dir)
        log.info("metrics of run %s up, writing to %s", run_id, out_dir)
        return runtime.finished("metrics", run_id, await service.run())

    return runtime.run_on_bus(connect, body)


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
