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
import logging
import re
import sys
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import click
import orjson

from contracts import keys
from contracts import messages as m
from contracts.rows import row_id
from services import health, runtime
from services.bus import Bus, BusError, Dispatch, Handler, Subscription, query_handler
from services.bus.core import Presence
from services.metrics_store import MetricsStore, Stored, StoreOfAnotherRun, open_store
from services.run_dir import STORE_FILE, write_run
from services.tracking import RunTracking, config_document
from shared.config import ExperimentConfig
from shared.control.factory import calls_llm_per_tick
from shared.evaluation import evaluates_after
from shared.robot.boundary import calls_writer
from shared.robot.ucb import platform_lower_bound

log = logging.getLogger("crossllm.metrics")
REJECTIONS_FILE = "rejections.json"  # what every service rejected (written only when any did)
LATE_REPORTS_S = 5.0
"""How long metrics, once the run ended, still takes the other services' last rejection reports:
each publishes its totals as it exits, before its liveliness token goes (services/runtime.py
`leave`), after the world's end that metrics saw; metrics stops waiting once every other service's
token is gone and nothing came for QUIET_S (a report handed over just before), or after this long."""
QUIET_S = 0.01
GROUP_MAX = 256  # rows committed as one group at most (a steady inflow still gets acknowledged)


class Leaving:
    """The other services' liveliness tokens while they exit: `alive` starts as a complete
    snapshot of who is up (the bus's `alive_now`, taken after the watch of changes is declared,
    so no exit falls between them) and `note` only takes the ones that go away. A PUT is not
    counted: a token's history PUT can arrive after its DELETE (a peer's token is reported both by
    the peer and by the router), and a late one made metrics wait out LATE_REPORTS_S for a service
    that had already exited. (Before the snapshot, a 0.2 s wait for the watch's history to arrive
    was most of a run's shutdown.)"""

    def __init__(self, me: str, up: set[str]) -> None:
        self.alive = up - {me}

    def note(self, change: Presence) -> None:
        if not change.alive:
            self.alive.discard(change.key)


@dataclass(frozen=True)
class _Ack:
    """A stored row's acknowledgement, waiting for its group's commit."""

    slot: int
    row: str


_Pending = Callable[[], Awaitable[None]] | _Ack  # an action or an ack waiting for the group's commit
Row = TypeVar("Row", m.TickBatch, m.RecordRow, m.LlmCallRow, m.RoundSummaryMsg)
__all__ = ["MetricsService", "MetricsStore", "StoreOfAnotherRun", "open_store"]  # the store's, re-exported

_GROUP = re.compile(r"robots\.(\d{1,4})-(\d{1,4})")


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

    tracking: RunTracking | None = None

    def __post_init__(self) -> None:
        self.slots = {slot.robot_id: i for i, slot in enumerate(self.cfg.robots)}
        self.order = [slot.robot_id for slot in self.cfg.robots]
        self.tick_calls = calls_llm_per_tick(self.cfg)
        self.store: MetricsStore | None = None
        # the slots whose rows of round `_ready_round` (= committed + 1 when current) are all stored:
        # a slot's completeness only grows, so a new row checks its own slot, not the whole round
        self._ready: set[int] = set()
        self._ready_round = 0
        self._after_commit: list[_Pending] = []  # what waits for the group's commit
        self._announced = 0  # the last round a RoundCommitted went out for
        self._tracking_lock = asyncio.Lock()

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

    async def _announce_commit(self) -> None:
        """RoundCommitted, if a round committed since the last one was announced."""
        if self.committed > self._announced:
            self._announced = self.committed
            await self.bus.publish(
                keys.metrics_committed(self.run_id), m.RoundCommitted(round=self.committed)
            )

    async def _announce(self) -> None:
        """RoundCommitted for rounds not yet announced; the exports once round K committed."""
        assert self.store is not None
        await self._announce_commit()
        if self.tracking is not None:
            await self._track()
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

    async def open_tracking(self) -> RunTracking:
        """The run's trackers, given the configuration and provenance (config.json's document),
        opened off the event loop (MLflow's store takes seconds to create); the UCB arm counts of
        rounds logged before a restart are counted again, not re-logged."""
        assert self.store is not None

        def opened() -> RunTracking:
            tracking = RunTracking(self.cfg.track, self.out_dir, self.run_id)
            tracking.params(config_document(self.cfg, self.run_id))
            return tracking

        tracking = await asyncio.to_thread(opened)
        for k in range(1, self.store.tracked_through() + 1):  # the store stays on this thread
            tracking.count(self.store.round_rows(k)[0])
        return tracking

    async def _track(self) -> None:
        """Log each committed round the trackers have not logged, once, in order (the store
        remembers which: a restarted service or a re-sent row logs no step twice); the trackers
        write off the event loop."""
        assert self.store is not None and self.tracking is not None
        async with self._tracking_lock:
            for k in range(self.store.tracked_through() + 1, self.committed + 1):
                rows = self.store.round_rows(k)
                await asyncio.to_thread(self.tracking.round, k, *rows)
                self.store.mark_tracked(k)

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
            await self._once_durable(_Ack(slot, row_id(row)))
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

    async def _once_durable(self, action: _Pending) -> None:
        """`action` now if the store commits every row itself, else after the group's commit."""
        assert self.store is not None
        if self.store.deferred:
            self._after_commit.append(action)
        elif isinstance(action, _Ack):
            await self._acknowledge([action])
        else:
            await action()

    async def _acknowledge(self, acks: list[_Ack]) -> None:
        """One RowsAck per robot for its rows among `acks`, in the order of their first rows."""
        ids: dict[int, list[str]] = {}
        for ack in acks:
            ids.setdefault(ack.slot, []).append(ack.row)
        for slot, rows in ids.items():
            robot = self.order[slot]
            await self.bus.publish(keys.metrics_ack(self.run_id, robot), m.RowsAck(robot_id=robot, ids=rows))

    async def _flush(self) -> None:
        """Group commit: the rows stored since the last flush become durable with one fsync, and
        only then are the rounds they completed announced and they acknowledged (one RowsAck per
        robot). A row per transaction cost a WAL fsync each: 3N + calls of them at a round's end.
        (A round counts as committed within its group, so the next round's rows that arrive in
        the same group are not refused as future ones; nobody hears of it before the fsync.)"""
        if not self._after_commit or self.store is None:
            return
        self.store.commit()
        actions, self._after_commit = self._after_commit, []
        # the commit first, then one ack per robot, then the rest in arrival order: the world
        # waits for the commit, while an ack only lets a robot drop rows (at N = 48 a round's end
        # used to publish ~190 single-row acks before it)
        await self._announce_commit()
        await self._acknowledge([a for a in actions if isinstance(a, _Ack)])
        for action in actions:
            if not isinstance(action, _Ack):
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
        tokens, cost = self.store.boundary_spent(self.committed)
        asked = None if request.tokens_through is None else self.store.boundary_spent(request.tokens_through)
        return m.MetricsState(
            run_id=self.run_id, committed=self.committed,
            tokens_through_committed=tokens, cost_through_committed_usd=cost,
            missing=self._missing(nxt) if nxt <= self.cfg.rounds else [],
            exports_written=self.exports_written,
            tokens_through=None if asked is None else asked[0],
            cost_through_usd=None if asked is None else asked[1],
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
        pattern = keys.alive_all(self.run_id)
        watch = self.bus.watch_presence(pattern)  # declared before the snapshot
        try:
            try:
                up = await self.bus.alive_now(pattern, 1.0)
            except BusError as exc:  # the last reports may be missed; the exports are written
                log.warning("%s: not waiting for the services' last rejection reports", exc)
                up = set()
            leaving = Leaving(keys.alive(self.run_id, "metrics"), up)
            quiet = None  # once everyone left: when the inbox has been silent for QUIET_S
            while (left := deadline - loop.time()) > 0:
                while not watch.queue.empty():
                    leaving.note(watch.queue.get_nowait())
                if not leaving.alive:
                    quiet = loop.time() + QUIET_S if quiet is None else quiet
                    if (left := min(left, quiet - loop.time())) <= 0:
                        break
                try:
                    sample = await inbox.get(min(left, 0.02))
                except TimeoutError:
                    continue
                if isinstance(sample.message, m.RejectionReport):
                    await self._on_rejections(sample.key, sample.message)
                if quiet is not None:
                    quiet = loop.time() + QUIET_S
        finally:
            watch.close()

    async def run(self) -> str:
        """Ingest, acknowledge and commit until the world ends the run; returns its last phase."""
        rid = self.run_id
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.store = open_store(self.db_path or self.out_dir / STORE_FILE, rid)
        if self.cfg.track:
            self.tracking = await self.open_tracking()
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
            if self.tracking is not None:
                self.tracking.close()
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
