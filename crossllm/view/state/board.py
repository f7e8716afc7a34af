"""The board's and metrics' messages (B^k, the history, stored summaries, commits, exports), the
services' rejection reports, presence, and the bus link and its counts."""

from __future__ import annotations

from collections.abc import Iterable

from contracts import keys
from contracts import messages as m
from crossllm.view.state.bounds import MAX_PRESENCE, MAX_ROBOTS, MAX_ROUNDS, MAX_SERVICES, text
from crossllm.view.state.core import StateCore
from crossllm.view.state.tables import Cell


class BoardMessages(StateCore):
    """What the board, metrics and the bus say."""

    # -- board and metrics --------------------------------------------------------------------------
    def on_board(self, key: str, msg: m.BoardMsg, now: float, live: bool = True) -> None:
        """B^k: every robot's round k (outcome and arms); live, it starts the refinement calls."""
        if not self._round_ok(key, msg.round, "BoardMsg"):
            return
        self._arrived(now)
        for e in msg.entries[:MAX_ROBOTS]:
            robot = self._robot(key, e.robot_id, "BoardMsg")
            if robot is None:
                continue
            cell = self._cells(msg.round).setdefault(e.robot_id, Cell())
            if cell.finish_tick is None:
                cell.success, cell.finish_tick = e.success, e.finish_tick
            self._arms(key, msg.round, e.robot_id, e.current_arm, e.next_arm, e.ucb_credit)
            if msg.round >= robot.policy_values_round:  # the policy that ran in round msg.round
                robot.policy = e.policy.model_dump(exclude={"schema_version"})
                robot.policy_values_round = msg.round
            if not live:
                self.ended.add(msg.round)
        last = self.cfg is not None and msg.round >= self.cfg.rounds
        if live and not last and msg.round >= self.round and not self.terminal:
            self._set_phase("boundary")
            self._start_calls(msg.round + 1, "refine", now)
        if not live and msg.round > self.round and not self.terminal:
            self.round = msg.round
        self._touch("run", "robots", "rounds")

    def on_history(self, key: str, boards: Iterable[m.BoardMsg], now: float) -> None:
        for board in boards:
            self.on_board(key, board, now, live=False)
        self.history_loaded = True

    def on_summaries(self, key: str, msg: m.SummariesReply, now: float) -> None:
        """metrics' stored round summaries (when the board is gone): outcomes and arms."""
        for s in msg.summaries[: MAX_ROBOTS * MAX_ROUNDS]:
            if self._robot(key, s.robot_id, "RoundSummaryMsg") is None or not self._round_ok(
                key, s.round, "summary"
            ):
                continue
            cell = self._cells(s.round).setdefault(s.robot_id, Cell())
            if cell.finish_tick is None:
                cell.success, cell.finish_tick = s.success, s.finish_tick
            self._arms(key, s.round, s.robot_id, s.current_arm, s.next_arm, s.ucb_credit)
        self.history_loaded = True
        self._touch("robots", "rounds")

    def on_committed(self, key: str, msg: m.RoundCommitted, now: float) -> None:
        self._arrived(now)
        if msg.round > self.committed and self._round_ok(key, msg.round, "RoundCommitted"):
            self.committed = msg.round
            self._touch("run")

    def on_metrics_state(self, key: str, msg: m.MetricsState, now: float) -> None:
        if msg.run_id != self.run_id:
            self.reject(key, "wrong_sender", f"view: metrics state of run {text(msg.run_id, 64)}")
            return
        if msg.committed != self.committed:
            self.committed = msg.committed
            self._touch("run")

    def on_exports(self, key: str, msg: m.ExportsWritten, now: float) -> None:
        self._arrived(now)
        s = msg.summary
        picked = {name: s.get(name) for name in ("successes", "records", "median", "mean", "p90", "sr")}
        self.exports = {
            "out_dir": text(msg.out_dir, 200), "records": msg.records, "ticks": msg.ticks,
            "llm_calls": msg.llm_calls,
            "summary": {k: v for k, v in picked.items()
                        if isinstance(v, int | float) and not isinstance(v, bool)},
        }  # fmt: skip
        if not self.terminal:
            self._set_phase("finishing")
        self._touch("run")

    def on_rejections(self, key: str, msg: m.RejectionReport, now: float) -> None:
        name = text(msg.service, 64)
        room = name in self.services or len(self.services) < MAX_SERVICES
        if room and self.services.get(name) != msg.total:
            self.services[name] = msg.total
            self._touch("run")

    def on_presence(self, key: str, alive: bool) -> None:
        try:
            who = keys.alive_of(key).who
        except ValueError:
            return
        if alive and len(self.presence) < MAX_PRESENCE:
            self.presence.add(who)
        elif not alive:
            self.presence.discard(who)
        self._touch("run")

    def set_link(self, link: str, detail: str = "") -> None:
        self.link, self.link_detail = link, text(detail, 300)
        self._touch("run")

    def set_rejected(self, total: int, by_reason: dict[str, int], overflow: int) -> None:
        """The bus's counts (edge and protocol rejections, queue overflows), when they changed."""
        snapshot = {"total": total, "by_reason": dict(sorted(by_reason.items())), "overflow": overflow}
        if snapshot != self.rejected:
            self.rejected = snapshot
            self._touch("run")
