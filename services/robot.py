"""The robot service: one composite robot (UCB1, controller, its own LLM client) per process.

It claims a roster slot from the world (a pinned one with ROBOT_SLOT, else any free one, so
`docker compose up --scale robot=N` works), announces itself with a liveliness token, and then
follows the world's lock-step: learn from the previous transition, act on the observation, reply.
At round boundaries it publishes its summary (to the board) and its rows (to metrics), saves a
checkpoint, and calls its LLM when the board of a non-final round arrives.
"""

from __future__ import annotations

import asyncio
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click

from crossllm.contracts import keys
from crossllm.contracts import messages as m
from crossllm.services import llm_writers, runtime
from crossllm.services.bus import Bus, BusError, Dispatch, query_until
from crossllm.services.checkpoint import save_checkpoint
from crossllm.services.llm_writers import AsyncWriter
from crossllm.shared.config import ExperimentConfig
from crossllm.shared.control.types import Choice
from crossllm.shared.exports import record_row, tick_row
from crossllm.shared.llm.writers import LlmRequest, PolicyWriter
from crossllm.shared.robot.agent import RobotAgent
from crossllm.shared.robot.boundary import install_reply, plan_boundary
from crossllm.shared.wire import (
    action_msg,
    board_of,
    observation_of,
    outcome_of,
    policy_msg,
    summary_msg,
    transition_of,
)
from crossllm.shared.world.rollout import Observation

log = logging.getLogger("crossllm.robot")


async def claim_slot(
    bus: Bus, run_id: str, instance_id: str, pinned: int | None, timeout_s: float = 60.0
) -> int:
    """Claim a roster slot from the world (the pinned one, or any free one); BusError if refused."""
    claim = m.SlotClaim(instance_id=instance_id, slot=pinned)
    reply = await query_until(
        bus, keys.world_claim(run_id), claim, m.SlotAssignment, timeout_s, "no slot assignment",
        accept=lambda r: r.instance_id == instance_id,
    )  # fmt: skip
    if not reply.granted or reply.slot is None:
        raise BusError(f"slot claim refused: {reply.reason}")
    return reply.slot


@dataclass
class RobotService:
    bus: Bus
    run_id: str
    cfg: ExperimentConfig
    slot: int
    writer: AsyncWriter
    checkpoint_dir: Path | None = None
    agent: RobotAgent = field(init=False)
    _rows: list[dict[str, Any]] = field(default_factory=list)
    _last: tuple[Observation, Choice] | None = None
    _round: int = 0
    _tick_calls: int = 0
    tick_writer: PolicyWriter | None = None

    def __post_init__(self) -> None:
        self.agent = RobotAgent(self.cfg, self.slot, tick_writer=self.tick_writer)
        self.robot_id = self.agent.robot_id

    async def _boundary(self, request: LlmRequest, tokens_spent: int) -> None:
        """Write the policy of `request.policy_round`: call the LLM (unless there is none, or the
        token budget is spent), install the sanitized reply, tell the world and metrics."""
        plan = plan_boundary(self.cfg, tokens_spent)
        if plan.kind == "default":  # RL-only baseline: no call at all
            policy, source, tokens = self.agent.install_default(), self.agent.policy_source, 0
        else:
            if plan.refusal is None:
                response = await self.writer.complete(request)
            else:
                response = plan.refusal
            call = install_reply(self.agent, request, response)
            policy, source, tokens = call.install.policy, call.install.source, call.tokens
            await self.bus.publish(
                keys.telemetry_llm(self.run_id, self.robot_id), m.LlmCallRow(**call.wire_row())
            )
        ready = m.PolicyReady(
            robot_id=self.robot_id,
            round=request.policy_round,
            policy=policy_msg(policy),
            source=source,
            tokens=tokens,
        )
        await self.bus.publish(keys.robot_policy(self.run_id, self.robot_id), ready)
        self._checkpoint(f"policy-{request.policy_round:04d}")

    def _checkpoint(self, name: str) -> None:
        if self.checkpoint_dir is not None:
            save_checkpoint(
                self.checkpoint_dir / self.run_id / self.robot_id / f"{name}.ckpt", self.agent.state_dict()
            )

    async def _step(self, step: m.Step) -> None:
        if step.round != self._round:
            self._round = step.round
            self.agent.begin_round(step.round)
        if step.previous is not None:
            if self._last is None:
                raise BusError(
                    f"round {step.round} tick {step.tick}: a transition without a preceding action"
                )
            before, choice = self._last
            transition = transition_of(step.previous, before)
            learned = self.agent.learn(transition)
            self._rows.append(tick_row(self.run_id, transition, choice, learned))
            self._last = None
            await self._publish_tick_calls()
        reply: Choice | None = None
        if step.observation is not None:
            obs = observation_of(step.observation, self.robot_id, step.round, step.tick)
            if self.agent.blocking:  # e.g. an LLM call per tick: off the loop
                reply = await asyncio.to_thread(self.agent.act, obs)
            else:
                reply = self.agent.act(obs)
            self._last = (obs, reply)
        await self.bus.publish(
            keys.robot_action(self.run_id, self.robot_id), action_msg(step.round, step.tick, reply)
        )

    async def _publish_tick_calls(self) -> None:
        for row in self.agent.drain_tick_calls():
            self._tick_calls += 1
            await self.bus.publish(keys.telemetry_llm(self.run_id, self.robot_id), m.LlmCallRow(**row))

    async def _round_end(self, end: m.RoundEnd) -> None:
        mine = next(o for o in end.outcomes if o.robot_id == self.robot_id)
        summary = self.agent.end_round(outcome_of(mine))
        rid = self.run_id
        rows = [m.TickRow(**row) for row in self._rows]
        self._rows = []
        calls, self._tick_calls = self._tick_calls, 0
        await self.bus.publish(
            keys.telemetry_ticks(rid, self.robot_id),
            m.TickBatch(robot_id=self.robot_id, round=end.round, rows=rows, llm_calls=calls),
        )
        await self.bus.publish(
            keys.telemetry_record(rid, self.robot_id),
            m.RecordRow(**record_row(self.cfg, rid, self.agent, summary)),
        )
        await self.bus.publish(keys.board_summary(rid, self.robot_id), summary_msg(self.slot, summary))
        self._checkpoint(f"round-{end.round:04d}")

    async def run(self) -> str:
        """Serve the experiment until the world says it is done (or failed); returns the phase."""
        rid = self.run_id
        inbox = self.bus.subscribe(
            keys.robot_step(rid, self.robot_id),
            keys.world_boundary(rid),
            keys.world_round_end(rid),
            keys.board_round(rid),
            keys.world_status(rid),
        )
        token = self.bus.token(keys.alive(rid, "robot", self.robot_id))
        tokens_spent = 0

        async def on_boundary_start(key: str, start: m.BoundaryStart) -> None:
            await self._boundary(self.agent.init_request(), start.tokens_spent)

        async def on_round_end(key: str, end: m.RoundEnd) -> None:
            nonlocal tokens_spent
            await self._round_end(end)
            tokens_spent = end.tokens_spent

        async def on_board(key: str, board: m.BoardMsg) -> None:
            if board.round < self.cfg.rounds:  # the final board refines nothing
                await self._boundary(self.agent.refine_request(board_of(board)), tokens_spent)

        async def on_status(key: str, status: m.RunStatus) -> str | None:
            return status.phase if status.phase in ("done", "failed") else None

        dispatch = (  # one sample at a time, in arrival order
            Dispatch[str](f"robot {self.robot_id}")
            .on(m.Step, lambda key, step: self._step(step))
            .on(m.BoundaryStart, on_boundary_start)
            .on(m.RoundEnd, on_round_end)
            .on(m.BoardMsg, on_board)
            .on(m.RunStatus, on_status)
        )
        try:
            return await dispatch.run(inbox)
        finally:
            token.close()
            inbox.close()


# -- the process: `python -m crossllm.services.robot` (what `crossllm serve robot` executes) ----------
def serve(
    run_id: str, connect: list[str], slot: int | None, checkpoint_dir: Path | None, stub_url: str | None
) -> int:
    async def body(bus: Bus) -> int:
        me = runtime.instance_name()
        cfg, _ = await runtime.fetch_config(bus, run_id, me)
        index = await claim_slot(bus, run_id, me, slot)
        writer = llm_writers.async_writer(cfg, index, stub_url)
        tick = llm_writers.tick_writer(cfg, index, stub_url)
        service = RobotService(bus, run_id, cfg, index, writer, checkpoint_dir, tick_writer=tick)
        log.info(
            "robot %s (slot %d, %s) joined run %s", service.robot_id, index, cfg.robots[index].model, run_id
        )
        try:
            phase = await service.run()
        finally:
            close = getattr(writer, "aclose", None)
            if close is not None:
                await close()
        return runtime.finished(f"robot {service.robot_id}", run_id, phase)

    return runtime.run_on_bus(connect, body)


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@runtime.log_option
@click.option("--slot", envvar="ROBOT_SLOT", type=click.IntRange(min=0), default=None,
              help="Pin a roster slot [ROBOT_SLOT]; default: claim any free slot.")  # fmt: skip
@click.option("--checkpoint-dir", envvar="CHECKPOINT_DIR", type=click.Path(path_type=Path, file_okay=False),
              default=None, help="Where round-boundary checkpoints go [CHECKPOINT_DIR].")  # fmt: skip
@click.option("--stub-url", envvar="LLM_STUB_URL", default=None,
              help="HTTP stub LLM base URL for the stub backend [LLM_STUB_URL].")  # fmt: skip
def main(run_id: str, connect: str, log_level: str, slot: int | None, checkpoint_dir: Path | None,
         stub_url: str | None) -> None:  # fmt: skip
    """One robot: UCB1, its controller, its own LLM client."""
    runtime.setup_logging(log_level)
    sys.exit(serve(run_id, runtime.endpoints(connect), slot, checkpoint_dir, stub_url))


if __name__ == "__main__":
    main()
