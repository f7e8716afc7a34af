"""The robot's lock-step: learn from a Step's previous transition, act on its observation, reply.

Each Step is handled exactly once (a re-sent one is answered from cache); an evaluation tick
(EvalStep) is a pure function of the observation and the robot after its round.

The ride (issue #22): on a bus with network threads, once a Step of a round is answered the
loop parks (`_ride`, up to RIDE_S) and the round's next Steps are handled right where they
arrive, on Zenoh's network thread (`_stride`): no thread woken, no hand-over to the loop, the
same code as on the loop. The first sample that is not exactly the next Step (a repeat, a
RoundEnd, a Restore, a RunStatus, ...) wakes the loop, which handles it and everything after it
in order; after RIDE_S the loop runs its other tasks (acknowledgements, re-sends, the heartbeat)
and parks again at the next Step. A process that hosts several robots never rides (one robot's
park would stall the others).
"""

from __future__ import annotations

import asyncio

from contracts import keys
from contracts import messages as m
from services.bus import Hot, Inline, Sample
from services.robot.recovery import RobotRecovery
from shared.control.types import Choice
from shared.evaluation import evaluates_after, greedy_action
from shared.exports import tick_row
from shared.wire import action_msg, observation_of, transition_of
from shared.world.geometry import Motion, action_motion
from shared.world.rollout import Observation

RIDE_S = 0.25  # the longest the loop parks while Steps are handled on the network thread


class RobotTicks(RobotRecovery):
    """The Step and EvalStep handlers."""

    async def _step(self, key: str, step: m.Step) -> None:
        """Act on the Step of exactly the next tick of the round being run; answer a repeat of
        the last one from cache (the world re-sends an unanswered Step); reject anything else
        without touching the learner."""
        k, t = step.round, step.tick
        if self._answered is not None and self._answered[:2] == (k, t):
            await self.bus.publish(keys.robot_action(self.run_id, self.robot_id), self._answered[2])
            return  # a re-sent Step: the same answer, nothing learned twice
        if k != self.installed or self.ended >= k:
            reason = "future" if k > self.installed else "stale"
            self._reject(key, reason, f"Step {k}/{t} (policy {self.installed}, round {self.ended} ended)")
            if t == 0 and k <= self.installed:  # the world replays a round: did it restart unseen?
                await self._sync_with_world()
            return
        if self._begun != k:
            if t != 0:
                self._reject(key, "out_of_sequence", f"Step {k}/{t} before this process began round {k}")
                await self._reannounce()  # the world may have missed that this process restarted
                return  # the world replays this round from tick 0
            if step.previous is not None:
                self._reject(key, "invalid", f"Step {k}/0 carries a previous transition")
                return
            self._begun, self._expected_tick, self._replay = k, 0, 0
            self._rows, self._last = [], None
            self.agent.begin_round(k)
            self.outbox.committed(k - 1)  # the world starts round k only after round k-1 committed
        if t != self._expected_tick or self._rolled == k:
            reason = "future" if t > self._expected_tick else "stale"
            self._reject(key, reason, f"Step {k}/{t} (expected tick {self._expected_tick})")
            if t == 0:  # the world replays this round: did it restart unseen?
                await self._sync_with_world()
            return
        if (step.previous is None) != (self._last is None):
            what = "without the transition of" if step.previous is None else "with a transition but no"
            self._reject(key, "out_of_sequence", f"Step {k}/{t} {what} a preceding action")
            return
        if step.previous is not None:
            self._learn_previous(step)
            await self._publish_tick_calls()
        obs, choice = self._observed(step), None
        if obs is not None:
            if self.agent.blocking:  # e.g. an LLM call per tick: off the loop
                choice = await asyncio.to_thread(self.agent.act, obs)
            else:
                choice = self.agent.act(obs)
        action = self._answer(step, obs, choice)
        await self.bus.publish(keys.robot_action(self.run_id, self.robot_id), action)
        if obs is not None and self.rides and not self.agent.blocking:
            self._ride()

    def _in_stride(self, step: m.Step) -> bool:
        """Whether `step` is exactly the next tick of the round under way, which `_step` would
        learn from and answer with none of its other branches (no repeat, nothing to reject,
        no round to begin) and an agent that does not block."""
        k, t = step.round, step.tick
        return (
            k == self.installed and self.ended < k and self._begun == k and self._rolled != k
            and t == self._expected_tick and (self._answered is None or self._answered[:2] != (k, t))
            and (step.previous is None) == (self._last is None) and not self.agent.blocking
        )  # fmt: skip

    def _learn_previous(self, step: m.Step) -> None:
        """Learn from the transition the Step carries (the one of this robot's last action)."""
        if step.previous is None:
            return
        assert self._last is not None
        before, choice = self._last
        transition = transition_of(step.previous, before)
        learned = self.agent.learn(transition)
        self._rows.append(tick_row(self.run_id, transition, choice, learned))
        self._last = None

    def _observed(self, step: m.Step) -> Observation | None:
        if step.observation is None:
            return None
        return observation_of(step.observation, self.robot_id, step.round, step.tick)

    def _answer(self, step: m.Step, obs: Observation | None, choice: Choice | None) -> m.ActionMsg:
        """The reply to `step` (its action, or none after the terminal transition), cached."""
        k, t = step.round, step.tick
        decided: tuple[Choice, Motion] | None = None
        if obs is not None and choice is not None:
            decided = (choice, action_motion(choice.action, self.agent.policy, obs.angle_error))
            self._last = (obs, choice)
            self._expected_tick = t + 1
        else:
            self._rolled = k
        action = action_msg(k, t, decided)
        self._answered = (k, t, action)
        return action

    def _stride(self, tag: str, sample: Sample) -> bool:
        """On the network thread, during a ride: the next Step learned from, acted on and
        answered, as `_step` would (True); anything else is the loop's (False)."""
        step = sample.message
        if not isinstance(step, m.Step) or not self._in_stride(step):
            return False
        self._learn_previous(step)  # a non-blocking agent makes no tick-level LLM calls to publish
        obs = self._observed(step)
        action = self._answer(step, obs, None if obs is None else self.agent.act(obs))
        self.bus.publish_now(keys.robot_action(self.run_id, self.robot_id), action)
        return True

    def _ride(self) -> None:
        """Park the loop (up to RIDE_S) while `_stride` handles the round's next Steps where they
        arrive; the first sample it does not take ends the ride (it and what follows it go back
        to the loop, in order). An exception `_stride` raised is raised here."""
        assert self._inbox is not None
        inline = Inline(self._stride)
        with Hot({"inbox": self._inbox}, inline):
            inline.queued.wait(RIDE_S)
        self.rode = (self.rode[0] + 1, self.rode[1] + inline.handled)
        if inline.error is not None:
            raise inline.error

    async def _eval_step(self, key: str, step: m.EvalStep) -> None:
        """An evaluation tick after round k (issue #11 item 1), between round k's last tick and its
        RoundEnd: the greedy action with theta^k and the learner as round k left it. Nothing is
        learned, stored or drawn, so a re-sent EvalStep gets the same answer."""
        k = step.round
        if not evaluates_after(self.cfg, k) or (self.installed, self.ended, self._rolled) != (k, k - 1, k):
            where = f"policy {self.installed}, round {self.ended} ended, round {self._rolled} rolled out"
            self._reject(key, "out_of_sequence", f"EvalStep {k}/{step.episode}/{step.tick} ({where})")
            await self._reannounce()  # a restarted robot lost round k: the world replays it first
            return
        obs = observation_of(step.observation, self.robot_id, k, step.tick)
        action = greedy_action(self.agent.controller, self.agent.policy, obs)
        motion = action_motion(action, self.agent.policy, obs.angle_error)
        reply = m.EvalAction(round=k, episode=step.episode, tick=step.tick, action=action.value,
                             turn_deg=motion.turn_deg, forward=motion.forward)  # fmt: skip
        await self.bus.publish(keys.robot_eval_action(self.run_id, self.robot_id), reply)

    async def _publish_tick_calls(self) -> None:
        key = keys.telemetry_llm(self.run_id, self.robot_id)
        for row in self.agent.drain_tick_calls():
            self._tick_calls += 1
            self.outbox.add(key, row)
            await self.bus.publish(key, row)
