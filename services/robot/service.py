"""The robot service: `RobotService.run` serves the world's messages, one at a time, until the world
is done (its handlers: `ticks`, `boundary`, `recovery`).
"""

from __future__ import annotations

import asyncio
import logging

from contracts import keys
from contracts import messages as m
from contracts.rows import row_id
from services import runtime
from services.bus import Dispatch, Subscription
from services.robot.boundary import RobotBoundaries
from services.robot.ticks import RobotTicks

log = logging.getLogger("crossllm.robot")


class RobotService(RobotTicks, RobotBoundaries):
    """One robot as an idempotent state machine over the world's messages.

    `installed` is the policy round installed, `ended` the last round ended (ended <= installed
    <= ended + 1). A message that repeats one already handled (a re-sent Step, BoundaryStart or
    RoundEnd) is answered from what was sent before, never handled twice: the learner never
    learns a transition twice. Checkpoints are written ahead of what they make public (after a
    boundary: `policy-p`; at a round's end: `round-k`), with the unacknowledged rows in them."""

    async def _acks(self, sub: Subscription) -> None:
        while True:
            ack = await sub.receive(m.RowsAck)
            if ack.robot_id != self.robot_id:
                self._reject(keys.metrics_ack(self.run_id, self.robot_id), "wrong_sender",
                             f"RowsAck for {ack.robot_id} on this robot's key")  # fmt: skip
                continue
            self.outbox.ack(ack.ids)

    async def _resend(self) -> None:
        while True:
            await asyncio.sleep(self.resend_s / 2)
            due = self.outbox.due(self.resend_s)
            if due:  # one line per re-send, not per row (a per-tick LLM run has thousands)
                ids = [row_id(msg) for _, msg in due]  # type: ignore[arg-type]
                log.info("%s: re-sending %d row(s) not acknowledged: %s%s", self.robot_id, len(ids),
                         ", ".join(ids[:5]), ", ..." if len(ids) > 5 else "")  # fmt: skip
            for key, msg in due:
                await self.bus.publish(key, msg)

    async def run(self) -> str:
        """Serve the experiment until the world says it is done (or failed, or stopped)."""
        rid = self.run_id
        inbox = self.bus.subscribe(
            keys.robot_step(rid, self.robot_id),
            keys.robot_eval_step(rid, self.robot_id),
            keys.world_boundary(rid),
            keys.world_round_end(rid),
            keys.world_restore(rid),
            keys.board_round(rid),
            keys.world_status(rid),
        )
        self._inbox = inbox  # a ride (ticks.py) takes it over
        acks = self.bus.subscribe(keys.metrics_ack(rid, self.robot_id))
        token = self.token or self.bus.token(keys.alive(rid, "robot", self.robot_id))

        end = runtime.WorldEnd(self.bus, rid)
        dispatch = (  # one sample at a time, in arrival order
            Dispatch[str](f"robot {self.robot_id}", self.rejections)
            .on(m.Step, self._step)
            .on(m.EvalStep, self._eval_step)
            .on(m.BoundaryStart, self._on_boundary_start)
            .on(m.RoundEnd, self._round_end)
            .on(m.BoardMsg, self._on_board)
            .on(m.Restore, self._on_restore)
            .on(m.RunStatus, end.status)
        )
        helpers = [asyncio.create_task(self._acks(acks)), asyncio.create_task(self._resend())]
        try:
            await self._announce()
            return await runtime.serve_until_end(dispatch.run(inbox), end)
        finally:
            if self.rides:
                log.info("%s: %d Steps handled on the network thread in %d rides", self.robot_id,
                         self.rode[1], self.rode[0])  # fmt: skip
            for task in helpers:
                task.cancel()
            await asyncio.gather(*helpers, return_exceptions=True)
            await runtime.leave(self.bus, rid, token)  # its last rejection report first
            acks.close()
            inbox.close()
