"""One round's lock-step: per robot, Step (previous transition + observation) out, ActionMsg back.

Robots are independent in the world, so every robot's loop runs concurrently (`_run_round`); a
robot process that restarted mid-round has its round replayed from tick 0 (`_robot_loop`).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import TypeVar

from contracts import keys
from contracts import messages as m
from contracts.messages import Message
from services.world.roster import WorldRoster
from services.world.state import RunFailed
from shared.policy.schema import Action
from shared.robot.agent import start_pose
from shared.wire import motion_of, observation_msg, transition_msg
from shared.world.rollout import Rollout

log = logging.getLogger("crossllm.world")
M = TypeVar("M", bound=Message)


class Rejoined(Exception):
    """A robot process came back with the stage it restored: the world replays what it lost."""

    def __init__(self, joined: m.RobotJoined) -> None:
        super().__init__(f"{joined.robot_id} rejoined at {joined.stage} {joined.round}")
        self.joined = joined


class WorldTicks(WorldRoster):
    """The rollout of a round, tick by tick, and its live progress."""

    async def _run_round(self, k: int) -> Rollout:
        """One round: every robot's lock-step loop runs concurrently (robots do not interact in
        the world, SPEC 1), each one its own Step -> ActionMsg -> execute cycle per tick."""
        cfg = self.cfg
        rollout = Rollout(
            cfg.world_spec, cfg.goal, cfg.max_ticks, k, [(s.robot_id, start_pose(cfg, s)) for s in cfg.robots]
        )
        self._last_actions = {}
        progress = asyncio.create_task(self._progress_loop(rollout))
        try:
            async with asyncio.TaskGroup() as group:
                for rid in self.order:
                    group.create_task(self._robot_loop(rollout, rid))
        except* RunFailed as failures:
            raise failures.exceptions[0] from None
        finally:
            progress.cancel()
        await self._progress(rollout)
        return rollout

    async def _robot_loop(self, rollout: Rollout, rid: str) -> None:
        """The robot's round; replayed from tick 0 when it comes back restored to the round's start."""
        k = rollout.round
        while True:
            try:
                return await self._robot_ticks(rollout, rid)
            except Rejoined as back:
                joined = back.joined
                if m.stage_index(joined.stage, joined.round) < m.stage_index("policy", k):
                    raise self._older(joined, f"the start of round {k}") from None
                if (joined.stage, joined.round) != ("policy", k):
                    raise RunFailed(
                        f"{rid} came back restored to {joined.stage} {joined.round}, not to the start of "
                        f"round {k} (are its checkpoints on a volume that survives restarts?)"
                    ) from None
                self.replays += 1
                log.warning("%s lost round %d mid-way: replaying its round from tick 0", rid, k)
                rollout.restart_robot(rid)

    async def _robot_ticks(self, rollout: Rollout, rid: str) -> None:
        """Step (previous transition + observation) out, action back, execute; until terminal
        and the terminal transition is acknowledged."""
        k = rollout.round
        pending: m.TransitionMsg | None = None
        while True:
            active = rollout.outcome(rid) is None and not rollout.settle_if_on_goal(rid)
            if not active and pending is None:
                return
            tick = rollout.robot_ticks(rid)
            obs = observation_msg(rollout.observe(rid)) if active else None
            step = m.Step(round=k, tick=tick, observation=obs, previous=pending)
            msg = await self._await_action(rid, step)
            if obs is None:
                return  # the terminal transition is acknowledged
            if msg.action is None:
                raise RunFailed(f"{rid} acknowledged round {k} tick {tick} without an action")
            action = Action(msg.action)
            self._last_actions[rid] = action
            pending = transition_msg(rollout.step(rid, action, motion_of(msg)))
            rollout.advance_robot(rid)

    async def _await_action(self, rid: str, step: m.Step) -> m.ActionMsg:
        """Send `step` and wait for its action (`_await_reply`); Rejoined when the robot process
        restarted meanwhile."""

        def timed_out(bound: float) -> Exception:
            return RunFailed(
                f"no action from {rid} for round {step.round} tick {step.tick} within {bound:.0f} s"
            )

        return await self._await_reply(
            rid, keys.robot_step(self.run_id, rid), step, m.ActionMsg, (step.round, step.tick),
            lambda msg: (msg.round, msg.tick),
            lambda got, want: f"action {got[0]}/{got[1]} while waiting for {want[0]}/{want[1]}",
            timed_out, Rejoined,
        )  # fmt: skip

    async def _await_reply(
        self,
        rid: str,
        key: str,
        request: Message,
        reply: type[M],
        want: tuple[int, ...],
        position: Callable[[M], tuple[int, ...]],
        describe: Callable[[tuple[int, ...], tuple[int, ...]], str],
        timed_out: Callable[[float], Exception],
        rejoined: Callable[[m.RobotJoined], Exception],
        ignore: tuple[type[Message], ...] = (),
    ) -> M:
        """Publish `request` to robot `rid` and wait for the `reply` at position `want`, re-sending
        the request every `resend_s` (a robot answers a repeat from its cache). An earlier reply is a
        counted duplicate (at-least-once delivery), a later one a counted future; `ignore` types are
        dropped silently. `timed_out(bound)` is raised past step_s (plus the lost robot's grace),
        `rejoined(joined)` when the robot process restarted meanwhile. The lock-step of rounds
        (`_await_action`) and of evaluation episodes (services/world/evals.py) both wait here."""
        sub = self._inbox[rid]
        token = keys.alive(self.run_id, "robot", rid)
        await self.bus.publish(key, request)
        started = sent = self._now()
        while True:  # the deadlines are checked whatever arrives (a trickle cannot suspend them)
            try:
                sample = await sub.get(max(0.0, sent + self.timeouts.resend_s - self._now()))
            except TimeoutError:
                sample = None
            if self._now() - sent >= self.timeouts.resend_s:
                extra = self._check_lost([token])
                if self._now() - started > self.timeouts.step_s + extra:
                    raise timed_out(self.timeouts.step_s + extra) from None
                await self.bus.publish(key, request)
                sent = self._now()
            if sample is None:
                continue
            msg = sample.message
            if isinstance(msg, reply):
                got = position(msg)
                if got == want:
                    return msg
                self._reject(sample.key, "duplicate" if got < want else "future", describe(got, want))
                continue
            if isinstance(msg, ignore):
                continue
            joined = self._new_join(sample.key, msg)
            if joined is not None:
                raise rejoined(joined)

    async def _progress_loop(self, rollout: Rollout) -> None:
        """Live positions at a bounded rate, whatever the tick rate (telemetry, droppable)."""
        while True:
            await asyncio.sleep(self.progress_every_s)
            await self._progress(rollout)

    async def _progress(self, rollout: Rollout) -> None:
        robots = []
        for rid in self.order:
            obs = rollout.observe(rid)
            action = self._last_actions.get(rid)
            robots.append(
                m.RobotProgress(
                    robot_id=rid, x=obs.pose.x, y=obs.pose.y, heading=obs.pose.heading, distance=obs.distance,
                    action=action.value if action else None, done=rollout.outcome(rid) is not None,
                )
            )  # fmt: skip
        await self.bus.publish(
            keys.telemetry_progress(self.run_id),
            m.TickProgress(round=rollout.round, tick=rollout.ticks, robots=robots),
        )
