"""The board service: collects the robots' round summaries and publishes B^k once all are in.

It keeps every board of the run and answers `board/history` queries by round. Summaries are rows
the metrics service stores, so a restarted board rebuilds its history from metrics (and robots
re-send what metrics has not acknowledged yet): B^k is the same whichever board instance builds it.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field

import click

from contracts import keys
from contracts import messages as m
from contracts.messages import Message
from services import health, runtime
from services.bus import Bus, BusError, Dispatch, query_handler, query_until
from shared.config import ExperimentConfig
from shared.robot.board import build_board
from shared.wire import board_msg

log = logging.getLogger("crossllm.board")


@dataclass
class BoardService:
    bus: Bus
    run_id: str
    cfg: ExperimentConfig
    boards: dict[int, m.BoardMsg] = field(default_factory=dict)
    _pending: dict[int, dict[str, m.RoundSummaryMsg]] = field(default_factory=dict)
    _rebuilt_at: float = -1e9
    _rebuild_soon: bool = False

    def __post_init__(self) -> None:
        self.order = [slot.robot_id for slot in self.cfg.robots]

    async def _on_history(self, key: str, request: m.BoardQuery) -> Message:
        if request.round is None:
            return m.BoardHistory(boards=[self.boards[k] for k in sorted(self.boards)])
        board = self.boards.get(request.round)
        return m.BoardHistory(boards=[board] if board else [])

    def add(self, summary: m.RoundSummaryMsg, key: str | None = None) -> m.BoardMsg | None:
        """Store one summary; B^k once every robot of round k has reported (roster order).

        From the bus (`key` given) a summary counts only if it fits: its robot's own key, its
        roster slot, the round after the last board (a restarted board rebuilds first), and the
        first summary of a robot-round wins (a re-sent one is identical; a different one is a
        forgery or a fault, counted as a conflict)."""
        if summary.robot_id not in self.order:
            self._reject(key, "unknown_robot", f"summary of {summary.robot_id}")
            return None
        if key is not None and keys.robot_of(key) != summary.robot_id:
            self._reject(key, "wrong_sender", f"summary of {summary.robot_id} on another robot's key")
            return None
        if self.order.index(summary.robot_id) != summary.slot or summary.round > self.cfg.rounds:
            what = f"summary of {summary.robot_id} (slot {summary.slot}) round {summary.round}"
            self._reject(key, "invalid", what)
            return None
        if summary.round in self.boards:  # a re-sent summary: the board is built already
            return None
        last = max(self.boards, default=0)
        if key is not None and summary.round > last + 1:
            self._reject(key, "future", f"summary of round {summary.round} (last board {last})")
            self._rebuild_soon = True  # or this board missed boards (metrics did not answer at its start)
            return None
        pending = self._pending.setdefault(summary.round, {})
        first = pending.get(summary.robot_id)
        if first is not None:
            if first != summary:
                what = f"a second, different summary of {summary.robot_id} round {summary.round}"
                self._reject(key, "conflict", what)
            return None
        pending[summary.robot_id] = summary
        if len(pending) < len(self.order):
            return None
        board = board_msg(build_board(summary.round, [pending[rid] for rid in self.order]))
        self.boards[summary.round] = board
        del self._pending[summary.round]
        return board

    def _reject(self, key: str | None, reason: str, detail: str) -> None:
        if key is None:  # a stored summary from metrics (a rebuild): logged, not counted
            log.warning("rebuild: ignored %s", detail)
        else:
            self.bus.stats.rejections.note(key, reason, f"board: {detail}")

    async def _on_summary(self, key: str, summary: m.RoundSummaryMsg) -> None:
        board = self.add(summary, key)
        if board is not None:
            await self.bus.publish(keys.board_round(self.run_id), board)
        if self._rebuild_soon and time.monotonic() - self._rebuilt_at >= 1.0:
            self._rebuild_soon = False
            self._rebuilt_at = time.monotonic()
            await self.rebuild(timeout_s=2.0)

    async def _on_committed(self, key: str, committed: m.RoundCommitted) -> None:
        """A committed round's summaries are all in metrics: a board that missed some of them
        (it restarted while they were in flight) rebuilds from there (at most once a second)."""
        if committed.round > self.cfg.rounds:
            self._reject(key, "invalid", f"RoundCommitted {committed.round} (K = {self.cfg.rounds})")
            return
        now = time.monotonic()
        if committed.round and committed.round not in self.boards and now - self._rebuilt_at >= 1.0:
            self._rebuilt_at = now
            await self.rebuild()

    async def rebuild(self, timeout_s: float = 5.0) -> int:
        """Rebuild the boards from the summaries metrics holds; returns the last round rebuilt
        (0: none, or no metrics answered within `timeout_s`, as at a fresh start). The last
        rebuilt board is published again (the world or a robot may be waiting for it)."""
        try:
            reply = await query_until(
                self.bus, keys.metrics_summaries(self.run_id), m.SummariesQuery(requester="board"),
                m.SummariesReply, timeout_s, "no metrics answered",
            )  # fmt: skip
        except BusError:
            return 0
        last = None
        for summary in reply.summaries:
            last = self.add(summary) or last
        if last is None:
            return 0
        log.info("rebuilt boards 1..%d from the stored summaries", last.round)
        await self.bus.publish(keys.board_round(self.run_id), last)
        return last.round

    async def run(self) -> str:
        """Serve until the world says the run is done (or failed); returns that phase."""
        rid = self.run_id
        inbox = self.bus.subscribe(
            keys.board_summary_all(rid), keys.metrics_committed(rid), keys.world_status(rid)
        )
        served = self.bus.serve(keys.board_history(rid), query_handler(m.BoardQuery, self._on_history))
        token = self.bus.token(keys.alive(rid, "board"))
        end = runtime.WorldEnd(self.bus, rid)
        dispatch = Dispatch[str]("board", self.bus.stats.rejections)
        dispatch.on(m.RoundSummaryMsg, self._on_summary).on(m.RunStatus, end.status)
        dispatch.on(m.RoundCommitted, self._on_committed)
        try:
            await self.rebuild()
            return await runtime.serve_until_end(dispatch.run(inbox), end)
        finally:
            await runtime.leave(self.bus, rid, token)  # its last rejection report first
            served.close()
            inbox.close()


# -- the process: `python -m services.board` (what `crossllm serve board` executes) ----------
def serve(run_id: str, connect: list[str]) -> int:
    async def body(bus: Bus) -> int:
        cfg, _ = await runtime.fetch_config(bus, run_id, runtime.instance_name())
        log.info("board of run %s up (%d robots)", run_id, len(cfg.robots))
        health.mark_up()
        phase = await runtime.until_world_gone(bus, run_id, "board", BoardService(bus, run_id, cfg).run())
        return runtime.finished("board", run_id, phase)

    return runtime.run_on_bus(connect, body, run_id, "board")


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@runtime.log_option
def main(run_id: str, connect: str, log_level: str) -> None:
    """The shared board: collects round summaries, publishes B^k, answers history queries."""
    runtime.setup_logging(log_level)
    sys.exit(serve(run_id, runtime.endpoints(connect)))


if __name__ == "__main__":
    main()
