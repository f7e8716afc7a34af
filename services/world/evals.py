"""The world's evaluation phase (issue #11 item 1): greedy episodes after every E-th round.

Between round k's last tick and its RoundEnd the world runs `eval_episodes` evaluation episodes:
per episode a fresh Rollout from the starts (`shared.evaluation.eval_rollout`), every robot's
lock-step loop concurrently as in a round, EvalStep out and EvalAction back. A robot answers an
EvalStep with a pure function of the observation and its state after round k, so a re-sent one
gets the same answer and nothing of the robot changes. The rows go to metrics as one EvalBatch,
which is part of round k's transaction (metrics commits round k only once it holds it).

A robot that comes back restored to the start of round k during the phase (it crashed and lost
what it learned in round k) has its round replayed first, then the whole phase is rerun from
its first episode: the episodes are deterministic, so the rows are the same as uninterrupted.
"""

from __future__ import annotations

import asyncio
import logging
from typing import TYPE_CHECKING

from contracts import keys
from contracts import messages as m
from shared.evaluation import eval_rollout, eval_row
from shared.policy.schema import Action
from shared.robot.agent import start_pose
from shared.wire import motion_of, observation_msg
from shared.world.rollout import Rollout

if TYPE_CHECKING:
    from services.world.service import WorldService

log = logging.getLogger("crossllm.world")


class EvalFailed(RuntimeError):
    """The evaluation phase cannot go on (the world turns it into its RunFailed)."""


class EvalRejoined(Exception):
    """A robot process came back during the evaluation phase, restored to `joined`."""

    def __init__(self, joined: m.RobotJoined) -> None:
        super().__init__(f"{joined.robot_id} rejoined at {joined.stage} {joined.round}")
        self.joined = joined


async def run_evals(world: WorldService, round_rollout: Rollout, k: int) -> m.EvalBatch:
    """Every evaluation episode after round `k` (rows by episode, then roster slot); a robot that
    rejoined restored to round k's start has round k replayed in `round_rollout` first. EvalFailed
    when it cannot finish; the world's own failures (a robot gone too long) pass through as raised."""
    cfg = world.cfg
    starts = [(s.robot_id, start_pose(cfg, s)) for s in cfg.robots]
    while True:
        rows: list[m.EvalRow] = []
        back: list[EvalRejoined] = []
        try:
            for episode in range(1, cfg.eval_episodes + 1):
                rollout = eval_rollout(cfg, k, episode, starts)
                async with asyncio.TaskGroup() as group:
                    for rid in world.order:
                        group.create_task(_eval_ticks(world, rollout, rid, k, episode))
                for slot, rid in enumerate(world.order):
                    outcome = rollout.outcome(rid)
                    assert outcome is not None  # every robot's loop ran to its terminal tick
                    rows.append(eval_row(cfg, world.run_id, slot, k, episode, outcome))
        except* EvalRejoined as rejoined:
            back = [exc for exc in rejoined.exceptions if isinstance(exc, EvalRejoined)]
        except* Exception as failures:  # EvalFailed, or the world's RunFailed: the first, unwrapped
            raise failures.exceptions[0] from None
        if not back:
            return m.EvalBatch(round=k, rows=rows)
        for exc in back:
            joined = exc.joined
            world._check_back_at_start(joined, k, EvalFailed, f" during the evaluation after round {k}")
            world.replays += 1
            log.warning("%s lost round %d during its evaluation: replaying the round, then the "
                        "evaluation from its first episode", joined.robot_id, k)  # fmt: skip
            round_rollout.restart_robot(joined.robot_id)
            await world._robot_loop(round_rollout, joined.robot_id)


async def _eval_ticks(world: WorldService, rollout: Rollout, rid: str, k: int, episode: int) -> None:
    """One robot's evaluation episode: EvalStep out, EvalAction back, execute, until terminal."""
    while rollout.outcome(rid) is None and not rollout.settle_if_on_goal(rid):
        tick = rollout.robot_ticks(rid)
        step = m.EvalStep(
            round=k, episode=episode, tick=tick, observation=observation_msg(rollout.observe(rid))
        )
        reply = await _await_eval_action(world, rid, step)
        rollout.step(rid, Action(reply.action), motion_of(reply))
        rollout.advance_robot(rid)


async def _await_eval_action(world: WorldService, rid: str, step: m.EvalStep) -> m.EvalAction:
    """Send `step`, wait for its EvalAction (the world's `_await_reply`, re-sending every
    `resend_s`); EvalRejoined when the robot process restarted meanwhile, EvalFailed past the step
    timeout. A late repeat of the round's last ActionMsg is dropped (the round is over)."""

    def timed_out(bound: float) -> Exception:
        return EvalFailed(
            f"no evaluation action from {rid} for round {step.round} episode {step.episode} tick "
            f"{step.tick} within {bound:.0f} s"
        )

    return await world._await_reply(
        rid, keys.robot_eval_step(world.run_id, rid), step, m.EvalAction,
        (step.round, step.episode, step.tick), lambda msg: (msg.round, msg.episode, msg.tick),
        lambda got, want: f"evaluation action {got} while waiting for {want}",
        timed_out, EvalRejoined, ignore=(m.ActionMsg,),
    )  # fmt: skip
