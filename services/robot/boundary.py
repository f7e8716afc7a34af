"""The robot's round boundaries: at a round's end its rows and summary go out (after a checkpoint);
at a policy boundary it calls its LLM (BoundaryStart for round 1, the board after that) and
installs the reply.
"""

from __future__ import annotations

import logging
import time

from contracts import keys
from contracts import messages as m
from services.bus import BusError, query_until
from services.robot.recovery import RobotRecovery
from shared.exports import record_row
from shared.llm.writers import LlmRequest
from shared.robot.agent import start_pose
from shared.robot.board import Board, deliver, source_round
from shared.robot.boundary import install_reply, plan_boundary
from shared.wire import board_of, outcome_of
from shared.world.geometry import on_patch

log = logging.getLogger("crossllm.robot")


class RobotBoundaries(RobotRecovery):
    """RoundEnd, BoundaryStart and the board: the robot's side of a round's transaction."""

    async def _boundary(self, request: LlmRequest, tokens_spent: int, cost_spent_usd: float) -> None:
        """Write the policy of `request.policy_round`: call the LLM (unless there is none, or the
        token or money budget is spent), install the sanitized reply, tell the world and metrics."""
        plan = plan_boundary(self.cfg, tokens_spent, request.policy_round, cost_spent_usd)
        call_key: str | None = None
        if plan.kind in ("default", "keep"):  # RL-only baseline, or past the advice timing: no call
            if plan.kind == "default":
                self.agent.install_default()
            else:
                self.agent.keep_policy()
            source, tokens, cost = self.agent.policy_source, 0, 0.0
        else:
            if plan.refusal is None:
                response = await self.writer.complete(request)
            else:
                response = plan.refusal
            call = install_reply(self.agent, request, response)
            source, tokens, cost = call.install.source, call.tokens, call.cost_usd
            call_key = keys.telemetry_llm(self.run_id, self.robot_id)
            self.outbox.add(call_key, call.row)
        self.installed = request.policy_round
        texts = self.agent.texts
        self.ready = m.PolicyReady(
            robot_id=self.robot_id, round=request.policy_round, source=source, tokens=tokens, cost_usd=cost,
            policy=m.PolicyFields(**self.agent.policy.as_dict()), mode=request.mode or "",
            summary=texts["cross_llm_summary"], rationale=texts["rationale"],
        )  # fmt: skip
        await self._checkpoint("policy", request.policy_round)  # ahead of what it makes public
        if call_key is not None:
            await self._send(f"llm/{request.policy_round}/boundary")
        await self.bus.publish(keys.robot_policy(self.run_id, self.robot_id), self.ready)
        self._prune_checkpoints()

    async def _send(self, rid: str) -> None:
        entry = self.outbox.entries.get(rid)
        if entry is not None:
            await self.bus.publish(*entry)

    async def _fetch_board(self, round_index: int, timeout_s: float = 5.0) -> m.BoardMsg | None:
        query = m.BoardQuery(round=round_index)
        try:
            reply = await query_until(
                self.bus, keys.board_history(self.run_id), query, m.BoardHistory, timeout_s,
                f"no board of round {round_index}", accept=lambda h: bool(h.boards),
            )  # fmt: skip
        except BusError as exc:
            log.info("%s: %s yet (the world asks again)", self.robot_id, exc)
            return None
        return reply.boards[0]

    async def _refine(self) -> None:
        assert self._board is not None
        board: Board | None = board_of(self._board)
        delivery = self.cfg.board_delivery
        if not delivery.perfect:  # issue #11: the board as this robot receives it, B^(k-d) with losses
            k = self._board.round  # and noise; recomputed from the board history (restart-safe)
            source = source_round(k, delivery.delay_rounds)
            true: Board | None = board
            if source is None:
                true = None
            elif source != k:
                found = await self._fetch_board(source)
                if found is None:
                    return  # the world sends BoundaryStart again
                true = board_of(found)
            board, _ = deliver(true, self.slot, k, delivery, self.cfg.seed, self.cfg.max_ticks)
        await self._boundary(self.agent.refine_request(board), self.tokens_spent, self.cost_spent_usd)

    async def _on_boundary_start(self, key: str, start: m.BoundaryStart) -> None:
        p = start.policy_round
        if p > self.cfg.rounds or p > self.ended + 1:
            self._reject(key, "future", f"BoundaryStart of policy {p} (round {self.ended} ended)")
            return
        if self.installed >= p:
            if self.ready is not None and self.ready.round == p:  # a repeat: answer again
                await self.bus.publish(keys.robot_policy(self.run_id, self.robot_id), self.ready)
            return
        if p == 1:
            await self._boundary(self.agent.init_request(), start.tokens_spent, start.cost_spent_usd)
        elif p == self.ended + 1 and self.installed == self.ended and p <= self.cfg.rounds:
            if self._board is None or self._board.round != self.ended:
                self._board = await self._fetch_board(self.ended)
            if self._board is not None:
                await self._refine()

    async def _on_board(self, key: str, board: m.BoardMsg) -> None:
        if board.round != self.ended:
            if board.round > self.ended:
                self._reject(key, "future", f"board of round {board.round} (round {self.ended} ended)")
            return  # an earlier board (a repeat, or one published again by a restarted board)
        if self._board is not None and self._board.round == board.round:
            if board != self._board:  # a well-formed one fails the run (WorldRounds._check_board)
                self._reject(key, "conflict", f"a second, different board of round {board.round}")
            return  # the first board of a round is the one this robot refines from
        if [e.robot_id for e in board.entries] != [s.robot_id for s in self.cfg.robots]:
            self._reject(key, "invalid", f"board of round {board.round} does not list the roster in order")
            return
        self._board = board
        if board.round < self.cfg.rounds and self.installed == self.ended:  # the final board refines nothing
            await self._refine()

    async def _round_end(self, key: str, end: m.RoundEnd) -> None:
        k = end.round
        if self.ended >= k or self.installed != k:
            if k > self.installed:
                self._reject(key, "future", f"RoundEnd {k} (policy {self.installed} installed)")
            elif k == self.ended and time.monotonic() - self._redelivered_at >= self.resend_s:
                self._redelivered_at = time.monotonic()  # the world repeats it while round k waits
                for entry in self.outbox.redeliver(k):  # for its commit (at most every resend_s)
                    await self.bus.publish(*entry)
            return  # a repeat (the rows are in the outbox until acknowledged), or not ours yet
        mine = [o for o in end.outcomes if o.robot_id == self.robot_id]
        if [o.robot_id for o in end.outcomes] != [s.robot_id for s in self.cfg.robots]:
            self._reject(key, "invalid", f"RoundEnd {k} does not list the roster's outcomes in order")
            return
        if self._rolled != k:
            if self._begun == k or self._replay == k:
                return  # this process lost part of the round: the world replays it for us
            if not on_patch(start_pose(self.cfg, self.cfg.robots[self.slot]), *self.cfg.goal):
                self._reject(key, "out_of_sequence", f"RoundEnd {k} before any Step of the round")
                return
            self._begun = k  # no Step at all: the robot started on the goal patch
            self.agent.begin_round(k)
        summary = self.agent.end_round(outcome_of(mine[0]))
        rid = self.run_id
        rows, self._rows = self._rows, []
        calls, self._tick_calls = self._tick_calls, 0
        batch = m.TickBatch(robot_id=self.robot_id, round=k, rows=rows, llm_calls=calls)
        record = record_row(self.cfg, rid, self.agent, summary)
        ids = [
            self.outbox.add(keys.telemetry_ticks(rid, self.robot_id), batch),
            self.outbox.add(keys.telemetry_record(rid, self.robot_id), record),
            self.outbox.add(keys.board_summary(rid, self.robot_id), summary),
        ]
        self.ended, self.tokens_spent, self.cost_spent_usd = k, end.tokens_spent, end.cost_spent_usd
        await self._checkpoint("round", k)  # ahead of what it makes public
        for row in ids:
            await self._send(row)
        self._prune_checkpoints()
