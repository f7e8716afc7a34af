"""One round's lock-step: per robot, Step (previous transition + observation) out, ActionMsg back.

Robots are independent in the world, so every robot's lock-step runs at once, off the event
loop (`_lockstep`): the hot path of a distributed run. The robots' subscriptions are taken over
(services/bus/hot.py) by an `Inline` inbox: the action a robot's lane waits for is verified,
decoded and executed, and the robot's next Step published, right on the Zenoh thread it arrived
on (`in_stride` in `_lanes`), with no thread woken and no hand-over to the loop. Everything else (a
duplicate, a restarted robot, a sample of a robot that is done) goes to a worker thread
(`_lanes`), which also re-sends unanswered Steps and fails the run past the deadlines; the loop
meanwhile serves queries, presence and the live progress. A robot process that restarted
mid-round has its round replayed from tick 0. Evaluation episodes (services/world/evals.py)
wait on the loop (`_await_reply`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from contracts import keys
from contracts import messages as m
from contracts.messages import Message
from services.bus import Hot, Inline, Sample, taken
from services.bus.hot import nothing
from services.world.roster import WorldRoster
from services.world.state import RunFailed
from shared.policy.schema import Action
from shared.robot.agent import start_pose
from shared.wire import motion_of, observation_msg, transition_msg
from shared.world.rollout import Rollout

log = logging.getLogger("crossllm.world")
M = TypeVar("M", bound=Message)
R = TypeVar("R")
Loop = asyncio.AbstractEventLoop


@dataclass
class _Lane:
    """One robot's lock-step on the worker: the Step that waits for its action."""

    rid: str
    key: str  # where its Steps go
    token: str  # its liveliness token
    step: m.Step | None = None
    pending: m.TransitionMsg | None = None  # the transition the next Step carries
    started: float = 0.0  # when `step` was first sent
    sent: float = 0.0  # when it was last sent


class WorldTicks(WorldRoster):
    """The rollout of a round, tick by tick, and its live progress."""

    async def _run_round(self, k: int) -> Rollout:
        """One round: every robot's lock-step (robots do not interact in the world, SPEC 1),
        each one its own Step -> ActionMsg -> execute cycle per tick."""
        cfg = self.cfg
        rollout = Rollout(
            cfg.world_spec, cfg.goal, cfg.max_ticks, k, [(s.robot_id, start_pose(cfg, s)) for s in cfg.robots]
        )
        self._last_actions = {}
        progress = asyncio.create_task(self._progress_loop(rollout))
        try:
            await self._lockstep(rollout, self.order)
        finally:
            progress.cancel()
        await self._progress(rollout)
        return rollout

    async def _robot_loop(self, rollout: Rollout, rid: str) -> None:
        """One robot's round again, from tick 0 (it came back restored to the round's start)."""
        await self._lockstep(rollout, [rid])

    async def _lockstep(self, rollout: Rollout, rids: list[str]) -> None:
        """The robots `rids` through their round on a worker thread (`_lanes`), until each one's
        terminal transition is acknowledged; its RunFailed is raised here. Cancelled, the worker
        is told to stop and its inbox handed back."""
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        stop = threading.Event()

        def settle(error: BaseException | None) -> None:
            if done.done():
                return
            if error is None:
                done.set_result(None)
            else:
                done.set_exception(error)

        inline = Inline()
        with Hot({rid: self._inbox[rid] for rid in rids}, inline) as hot:

            def work() -> None:
                error: BaseException | None = None
                try:
                    self._lanes(rollout, rids, hot, inline, stop, loop)
                except BaseException as exc:  # the loop raises it
                    error = exc
                with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                    loop.call_soon_threadsafe(settle, error)

            threading.Thread(target=work, name=f"lockstep-{rollout.round}", daemon=True).start()
            try:
                await done
            except asyncio.CancelledError:
                stop.set()
                inline.wake()  # it wakes at once and stops
                raise
            finally:
                self.inline_samples += inline.handled
                self.worker_samples += inline.passed

    def _lanes(
        self, rollout: Rollout, rids: list[str], hot: Hot, inline: Inline, stop: threading.Event, loop: Loop
    ) -> None:
        """The worker: each robot's Step out, then the actions `in_stride` takes on the network
        threads; here, whatever it leaves (`_on_sample`), an unanswered Step re-sent every
        `resend_s` (a robot answers a repeat from its cache), RunFailed past `step_s` (plus a
        lost robot's grace). A stale or early action is counted (`duplicate`, `future`), a robot
        that restarted meanwhile has its round replayed; what arrives for a robot that is done
        is left for the loop. All of it under `inline.lock`, so one thread at a time."""
        k, resend = rollout.round, self.timeouts.resend_s
        lanes = {rid: _Lane(rid, keys.robot_step(self.run_id, rid), keys.alive(self.run_id, "robot", rid))
                 for rid in rids}  # fmt: skip
        with inline.lock:
            live = {rid for rid, lane in lanes.items() if self._next_step(rollout, lane)}

        def in_stride(tag: str, sample: Sample) -> bool:
            """On a network thread: the action `tag`'s lane waits for, executed and the next Step
            out (True); anything else is the worker's (False)."""
            lane, msg = lanes.get(tag), sample.message
            if tag not in live or lane is None or lane.step is None or not isinstance(msg, m.ActionMsg):
                return False
            if (msg.round, msg.tick) != (lane.step.round, lane.step.tick):
                return False
            if not self._acted(rollout, lane, msg):
                live.discard(tag)
                if not live:
                    inline.wake()  # the round is done: the worker returns
            return True

        if self.bus.network_threads:  # on MemoryBus every sample goes through the worker
            inline.start(in_stride)
        while not stop.is_set():
            with inline.lock:
                if not live:
                    return
                wait = min(lanes[rid].sent for rid in live) + resend - time.monotonic()
            try:
                tag, item = inline.get(timeout=max(0.0, wait))
            except queue.Empty:
                tag, item = "", nothing
            with inline.lock:
                if inline.error is not None:  # raised by `in_stride` on a network thread
                    raise inline.error
                self._deadlines(lanes, live, k, resend)
                if not tag:
                    continue
                try:
                    if tag not in live:
                        hot.leave(tag, item)  # for the loop, as it would have found it
                    elif (sample := taken(item)) is not None and not self._on_sample(
                        rollout, lanes[tag], sample, loop
                    ):
                        live.discard(tag)
                finally:
                    inline.done(tag)

    def _deadlines(self, lanes: dict[str, _Lane], live: set[str], k: int, resend: float) -> None:
        """Every live lane's Step unanswered for `resend` re-sent, RunFailed past `step_s` (plus
        a lost robot's grace): checked whatever arrives (a trickle cannot suspend them)."""
        now = time.monotonic()
        for rid in live:
            lane = lanes[rid]
            if now - lane.sent < resend:
                continue
            extra = self._check_lost([lane.token])
            if now - lane.started > self.timeouts.step_s + extra:
                assert lane.step is not None
                raise RunFailed(f"no action from {rid} for round {k} tick {lane.step.tick} within "
                                f"{self.timeouts.step_s + extra:.0f} s")  # fmt: skip
            self.bus.publish_now(lane.key, lane.step)  # type: ignore[arg-type]
            lane.sent = now

    def _on_sample(self, rollout: Rollout, lane: _Lane, sample: Sample, loop: Loop) -> bool:
        """One sample of the robot's inbox on the worker; False once its round is done."""
        msg, step = sample.message, lane.step
        assert step is not None
        if isinstance(msg, m.ActionMsg):
            got, want = (msg.round, msg.tick), (step.round, step.tick)
            if got != want:
                reason = "duplicate" if got < want else "future"
                detail = f"action {got[0]}/{got[1]} while waiting for {want[0]}/{want[1]}"
                loop.call_soon_threadsafe(self._reject, sample.key, reason, detail)
                return True
            return self._acted(rollout, lane, msg)
        joined = _on_loop(loop, self._new_join, sample.key, msg, bound_s=self.timeouts.step_s)
        if joined is None:
            return True  # not one this world acts on (counted there), or another type (ignored)
        self._replay(rollout, lane, joined)
        return self._next_step(rollout, lane)

    def _acted(self, rollout: Rollout, lane: _Lane, msg: m.ActionMsg) -> bool:
        """The action executed and the next Step out; False when it acknowledged the terminal
        transition (the robot's round is done)."""
        step, rid = lane.step, lane.rid
        assert step is not None
        if step.observation is None:
            return False
        if msg.action is None:
            raise RunFailed(f"{rid} acknowledged round {step.round} tick {step.tick} without an action")
        action = Action(msg.action)
        self._last_actions[rid] = action
        lane.pending = transition_msg(rollout.step(rid, action, motion_of(msg)))
        rollout.advance_robot(rid)
        return self._next_step(rollout, lane)

    def _next_step(self, rollout: Rollout, lane: _Lane) -> bool:
        """The robot's next Step out (its observation and the previous transition; after a
        terminal one, the transition alone); False when nothing is left to send."""
        rid = lane.rid
        active = rollout.outcome(rid) is None and not rollout.settle_if_on_goal(rid)
        if not active and lane.pending is None:
            return False
        tick = rollout.robot_ticks(rid)
        obs = observation_msg(rollout.observe(rid)) if active else None
        lane.step = m.Step(round=rollout.round, tick=tick, observation=obs, previous=lane.pending)
        self.bus.publish_now(lane.key, lane.step)
        lane.started = lane.sent = time.monotonic()
        return True

    def _replay(self, rollout: Rollout, lane: _Lane, joined: m.RobotJoined) -> None:
        """A robot process that came back restored to the round's start has its round replayed
        from tick 0; restored to anything else, the run cannot go on."""
        k, rid = rollout.round, lane.rid
        hint = " (are its checkpoints on a volume that survives restarts?)"
        self._check_back_at_start(joined, k, lambda text: RunFailed(text + hint))
        self.replays += 1
        log.warning("%s lost round %d mid-way: replaying its round from tick 0", rid, k)
        rollout.restart_robot(rid)
        lane.pending = None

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
        `rejoined(joined)` when the robot process restarted meanwhile. Evaluation episodes
        (services/world/evals.py) wait here; a round's ticks take the same rules to the worker
        (`_lanes`)."""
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


def _on_loop(loop: Loop, fn: Callable[..., R], *args: Any, bound_s: float) -> R:
    """`fn(*args)` run on the loop (its state is the loop's), from the worker, waited for."""
    result: concurrent.futures.Future[R] = concurrent.futures.Future()

    def run() -> None:
        try:
            result.set_result(fn(*args))
        except BaseException as exc:
            result.set_exception(exc)

    loop.call_soon_threadsafe(run)
    try:
        return result.result(timeout=bound_s)
    except concurrent.futures.TimeoutError:
        what = getattr(fn, "__name__", repr(fn))
        raise RunFailed(f"the world's loop did not run {what} within {bound_s:.0f} s") from None
