"""The world service: owns poses, ticks and rounds; runs the lock-step and round protocols.

Per tick it sends every robot that needs one a Step (its previous transition, and its next
observation while it is active), waits for every reply, then executes the actions in roster order.
Robots are independent in the world, so this equals the in-process loop action for action.
Rounds are transactions: round k+1 starts only once metrics committed round k. A participant
that disappears is waited for (bounded); a restarted robot has the round it lost replayed; a
restarted world resumes after the last committed round, from what metrics holds.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, TypeVar

import click

from contracts import keys
from contracts import messages as m
from contracts.messages import Message
from services import runtime
from services.bus import Bus, Subscription, query_handler, query_typed
from services.run_dir import resolved_config_dict
from services.world.evals import EvalFailed, run_evals
from shared.config import ConfigError, ExperimentConfig
from shared.control.factory import calls_llm_per_tick
from shared.evaluation import check_eval_config, evaluates_after
from shared.policy.schema import Action
from shared.robot.agent import start_pose
from shared.wire import motion_of, observation_msg, outcome_msg, transition_msg
from shared.world.rollout import Rollout

log = logging.getLogger("crossllm.world")
Phase = Literal["waiting", "running", "done", "failed", "stopped"]
M = TypeVar("M", bound=Message)


class RunFailed(RuntimeError):
    """The run cannot go on (a participant vanished and did not come back, or stopped answering)."""


class Rejoined(Exception):
    """A robot process came back with the stage it restored: the world replays what it lost."""

    def __init__(self, joined: m.RobotJoined) -> None:
        super().__init__(f"{joined.robot_id} rejoined at {joined.stage} {joined.round}")
        self.joined = joined


@dataclass
class WorldTimeouts:
    join_s: float = 120.0  # robots, board and metrics to appear
    step_s: float = 60.0  # one tick's reply (re-sent every resend_s meanwhile)
    boundary_s: float = 1800.0  # one LLM boundary (real models can be slow)
    board_s: float = 60.0  # a round's board and commit after its end
    recover_s: float = 60.0  # a vanished participant to come back (restarted or reconnected)
    exports_s: float = 120.0  # metrics to write the exports after the last commit
    resend_s: float = 2.0  # re-send an unanswered Step
    retrigger_s: float = 5.0  # repeat a BoundaryStart while policies are missing
    claim_s: float = 30.0  # a granted slot whose robot shows no liveliness token by then is free again


@dataclass
class WorldService:
    """The coordinator: runs rounds as transactions. Round k+1 starts only after metrics
    committed round k (holds every row of it) and its board is out; the run is done only after
    the exports are written. A participant that vanishes is waited for (`recover_s`): a robot
    that comes back restored to the start of the round it lost has that round replayed."""

    bus: Bus
    cfg: ExperimentConfig
    run_id: str
    timeouts: WorldTimeouts = field(default_factory=WorldTimeouts)
    progress_every_s: float = 0.1
    boundary_ms: list[float] = field(default_factory=list)
    config_doc: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.order = [slot.robot_id for slot in self.cfg.robots]
        check_eval_config(self.cfg)
        self._evals: m.EvalBatch | None = None  # the evaluation episodes of the round committing
        if calls_llm_per_tick(self.cfg):  # a Step's answer waits for an LLM call
            self.timeouts.step_s = max(self.timeouts.step_s, self.timeouts.boundary_s)
        if not self.config_doc:  # what robots, board and metrics resolve their configuration from
            self.config_doc = resolved_config_dict(self.cfg)
        self.claims: dict[str, int] = {}  # instance id -> slot
        self._claimed_at: dict[str, float] = {}
        self.instance_of: dict[str, str] = {}  # robot id -> the instance that holds its slot
        self._announced: set[str] = set()  # instances whose RobotJoined this world handled
        self.rejections = self.bus.stats.rejections
        self._hinted: tuple[object, float] = (None, -1e9)  # what the last hint was about, and when
        self.alive: set[str] = set()
        self.lost_since: dict[str, float] = {}
        self.running = False
        self._joined = asyncio.Event()
        self._inbox: dict[str, Subscription] = {}
        self._last_actions: dict[str, Action] = {}
        self._handled: set[tuple[str, str, str, int]] = set()
        self.tokens_spent = 0
        self.committed = 0
        self.epoch = int(time.time() * 1000)
        self.restore_point: tuple[Literal["policy", "round"], int] = ("policy", 1)
        self.stop_requested = ""
        self.replays = 0
        self._missing: list[str] = []

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    def _restore_msg(self) -> m.Restore:
        stage, round_index = self.restore_point
        return m.Restore(stage=stage, round=round_index, epoch=self.epoch)

    # -- queries ----------------------------------------------------------------------------
    async def _on_config(self, key: str, request: m.ConfigQuery) -> Message:
        return m.ConfigReply(run_id=self.run_id, config=dict(self.config_doc), restore=self._restore_msg())

    async def _on_claim(self, key: str, request: m.SlotClaim) -> Message:
        iid = request.instance_id
        if iid in self.claims:
            slot = self.claims[iid]
            return m.SlotAssignment(instance_id=iid, granted=True, slot=slot, robot_id=self.order[slot],
                                    restore=self._restore_msg())  # fmt: skip
        now = self._now()
        live = {i for i, rid in enumerate(self.order) if keys.alive(self.run_id, "robot", rid) in self.alive}
        # a claim whose robot never came up (no liveliness token within claim_s) holds nothing:
        # a client that claims and never runs cannot keep a restarting robot out of its slot
        self.claims = {
            i: slot for i, slot in self.claims.items()
            if slot in live or now - self._claimed_at.get(i, now) < self.timeouts.claim_s
        }  # fmt: skip
        taken = set(self.claims.values()) | live  # a live robot holds its slot even when this
        # world did not grant it (a world restart)
        if request.slot is not None:
            if not 0 <= request.slot < len(self.order):
                return m.SlotAssignment(
                    instance_id=iid,
                    granted=False,
                    reason=f"slot {request.slot} is outside the roster 0..{len(self.order) - 1}",
                )
            if request.slot in taken:
                return m.SlotAssignment(
                    instance_id=iid, granted=False, reason=f"slot {request.slot} is taken"
                )
            slot = request.slot
        else:
            # an unpinned robot takes the highest free slot: pinned robots hold the low slots
            # (compose's robot-1..3 pin 0..2), so scaled robots racing them never take theirs
            free = [i for i in range(len(self.order)) if i not in taken]
            if not free:
                return m.SlotAssignment(instance_id=iid, granted=False, reason="every roster slot is taken")
            slot = free[-1]
        self.claims[iid] = slot
        self._claimed_at[iid] = self._now()
        self.instance_of[self.order[slot]] = iid
        log.info("slot %d (%s) claimed by %s", slot, self.order[slot], iid)
        return m.SlotAssignment(instance_id=iid, granted=True, slot=slot, robot_id=self.order[slot],
                                restore=self._restore_msg())  # fmt: skip

    async def _on_stop(self, key: str, request: m.StopRequest) -> Message:
        if not self.running:
            return m.StopReply(accepted=False, message=f"run {self.run_id} is not running")
        self.stop_requested = request.reason or f"requested by {request.requester}"
        log.warning("stop requested (%s): the run stops after the next round commit", self.stop_requested)
        return m.StopReply(accepted=True, message=f"run {self.run_id} stops after the next round commit")

    # -- presence ---------------------------------------------------------------------------
    def _required(self) -> set[str]:
        robots = {keys.alive(self.run_id, "robot", rid) for rid in self.order}
        return robots | {keys.alive(self.run_id, "board"), keys.alive(self.run_id, "metrics")}

    async def _watch_presence(self) -> None:
        watch = self.bus.watch_presence(keys.alive_all(self.run_id))
        required = self._required()
        try:
            while True:
                change = await watch.get()
                if change.alive:
                    self.alive.add(change.key)
                    if self.lost_since.pop(change.key, None) is not None:
                        log.info("%s is back", keys.alive_of(change.key).who)
                    if required <= self.alive:
                        self._joined.set()
                    continue
                self.alive.discard(change.key)
                if change.key in required:
                    who = keys.alive_of(change.key)
                    self.lost_since.setdefault(change.key, self._now())
                    if who.role == "robot":  # its slot may be claimed again (a restarted robot)
                        slot = self.order.index(who.name) if who.name in self.order else -1
                        self.claims = {i: s for i, s in self.claims.items() if s != slot}
                    if self.running:
                        log.warning("%s disappeared; waiting up to %.0f s for it to come back",
                                    who.who, self.timeouts.recover_s)  # fmt: skip
        finally:
            watch.close()

    def _check_lost(self, who: list[str] | None = None) -> float:
        """RunFailed when a required participant (of `who`, default all) has been gone longer
        than `recover_s`; returns the extra time to allow the current wait (recover_s if anyone
        is gone now)."""
        now, extra = self._now(), 0.0
        for key in self._required() if who is None else set(who):
            since = self.lost_since.get(key)
            if since is None:
                continue
            extra = self.timeouts.recover_s
            if now - since > self.timeouts.recover_s:
                name = keys.alive_of(key).who
                raise RunFailed(f"{name} disappeared {now - since:.0f} s ago and did not come back")
        return extra

    def _reject(self, key: str, reason: str, detail: str) -> None:
        self.rejections.note(key, reason, f"world: {detail}")

    def _new_join(self, key: str, msg: Message) -> m.RobotJoined | None:
        """A RobotJoined this world acts on: the first announcement of the instance that holds
        the robot's slot (it claimed it from this world, or, after a world restart, the first
        instance to announce for a robot nobody claimed). Any other is counted and ignored: a
        repeat, an instance that holds no slot, a robot speaking on another's key."""
        if not isinstance(msg, m.RobotJoined):
            return None
        rid, iid = msg.robot_id, msg.instance_id
        if keys.robot_of(key) != rid:
            self._reject(key, "wrong_sender", f"RobotJoined of {rid} on {keys.robot_of(key)}'s key")
            return None
        if rid not in self.order:
            self._reject(key, "unknown_robot", f"RobotJoined of {rid}")
            return None
        if iid in self._announced:
            return None  # a repeat (a robot says it again when a Step comes out of sequence)
        holder = self.instance_of.get(rid)
        if holder is None:  # this world restarted: the robots of the run are already up
            self.instance_of[rid] = holder = iid
        if iid != holder:
            self._reject(key, "unknown_instance", f"RobotJoined of {rid} from {iid}, not {holder}")
            return None
        self._announced.add(iid)
        if self.running:
            log.warning("%s rejoined (%s) restored to %s %d", rid, iid, msg.stage, msg.round)
        return msg

    async def _status(self, phase: Phase, round_index: int = 0, message: str = "") -> None:
        status = m.RunStatus(phase=phase, round=round_index, message=message)
        await self.bus.publish(keys.world_status(self.run_id), status)

    # -- protocol ---------------------------------------------------------------------------
    async def _collect_policies(self, sub: Subscription, p: int, announce: bool) -> None:
        """Every robot's PolicyReady for round `p` (the barrier: each robot keeps its policy and
        commands the motion of every action itself). BoundaryStart goes out at once with `announce`
        (round 1's boundary, or a resumed run; otherwise the board is the trigger) and is repeated
        while any policy is missing: a robot that lost its boundary does it again, one that has it
        answers again."""
        stage: Literal["init", "refine"] = "init" if p == 1 else "refine"
        trigger = m.BoundaryStart(policy_round=p, stage=stage, tokens_spent=self.tokens_spent)
        if announce:
            await self.bus.publish(keys.world_boundary(self.run_id), trigger)
        waiting, started = set(self.order), self._now()
        triggered = started
        robots = [keys.alive(self.run_id, "robot", rid) for rid in self.order]
        while waiting:  # the deadlines are checked whatever arrives (a trickle cannot suspend them)
            try:
                sample = await sub.get(max(0.0, triggered + self.timeouts.retrigger_s - self._now()))
            except TimeoutError:
                sample = None
            if self._now() - triggered >= self.timeouts.retrigger_s:
                extra = self._check_lost(robots)
                if self._now() - started > self.timeouts.boundary_s + extra:
                    raise RunFailed(
                        f"no policies for round {p} from {sorted(waiting)} within "
                        f"{self.timeouts.boundary_s + extra:.0f} s"
                    ) from None
                await self.bus.publish(keys.world_restore(self.run_id), self._restore_msg())  # if lost
                await self.bus.publish(keys.world_boundary(self.run_id), trigger)
                triggered = self._now()
            if sample is None:
                continue
            msg = sample.message
            if isinstance(msg, m.PolicyReady):
                if keys.robot_of(sample.key) != msg.robot_id:
                    self._reject(sample.key, "wrong_sender", f"PolicyReady of {msg.robot_id}")
                elif msg.round > p:
                    self._reject(sample.key, "future", f"PolicyReady of round {msg.round} (boundary {p})")
                elif msg.round == p and msg.robot_id in waiting:
                    self.tokens_spent += msg.tokens
                    waiting.discard(msg.robot_id)
            elif (joined := self._new_join(sample.key, msg)) is not None:
                if p > 1 and m.stage_index(joined.stage, joined.round) < m.stage_index("round", p - 1):
                    raise RunFailed(
                        f"{joined.robot_id} came back restored to {joined.stage} {joined.round}, not to "
                        f"round {p - 1}'s end (are its checkpoints on a volume that survives restarts?)"
                    )
                await self.bus.publish(keys.world_boundary(self.run_id), trigger)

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
        (`_await_action`) and of evaluation episodes (services/world_eval.py) both wait here."""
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

    async def _await_commit(self, sub: Subscription, rollout: Rollout, end: m.RoundEnd) -> None:
        """Until metrics committed round k and the board B^k is out. A robot that comes back
        restored to the round's start (it lost its rows) has its round replayed and the RoundEnd
        repeated; every wait re-asks metrics and the board, and the failure names what is missing."""
        k = end.round
        have_board = False
        started = polled = repeated = self._now()
        while not (have_board and self.committed >= k):
            try:
                sample = await sub.get(1.0)
            except TimeoutError:
                sample = None
            if sample is not None:
                msg = sample.message
                if isinstance(msg, m.BoardMsg):
                    if msg.round > k:
                        self._reject(sample.key, "future", f"board of round {msg.round} (round {k} ended)")
                    have_board = have_board or msg.round == k
                elif isinstance(msg, m.RoundCommitted):
                    await self._commit_hint(sample.key, msg, k)
                elif (joined := self._new_join(sample.key, msg)) is not None:
                    if (joined.stage, joined.round) == ("policy", k):
                        self.replays += 1
                        log.warning("%s lost its rows of round %d: replaying its round", joined.robot_id, k)
                        self.restore_point = ("policy", k)  # while the round replays
                        rollout.restart_robot(joined.robot_id)
                        await self._robot_loop(rollout, joined.robot_id)
                        self.restore_point = ("round", k)
                        await self.bus.publish(keys.world_round_end(self.run_id), end)
                        started = self._now()  # the commit deadline counts from the replay's end
                    elif (joined.stage, joined.round) != ("round", k):
                        raise RunFailed(f"{joined.robot_id} came back restored to {joined.stage} "
                                        f"{joined.round}, not to round {k}")  # fmt: skip
            if self._now() - polled >= 1.0:
                polled = self._now()
                await self._poll_metrics()
                if not have_board:
                    have_board = await self._board_exists(k)
            if self._now() - repeated >= self.timeouts.retrigger_s:  # a robot that missed it ends
                repeated = self._now()  # its round now (a repeat is a no-op for the others)
                await self.bus.publish(keys.world_round_end(self.run_id), end)
                if self._evals is not None and self._evals.round == k:  # metrics may have missed it
                    await self.bus.publish(keys.world_evals(self.run_id), self._evals)
            extra = self._check_lost()
            if self._now() - started > self.timeouts.board_s + extra:
                lacks = []
                if self.committed < k:
                    lacks.append(
                        f"metrics lacks {'; '.join(self._missing) or 'rows (metrics did not answer)'}"
                    )
                if not have_board:
                    lacks.append(f"no board of round {k}")
                raise RunFailed(f"round {k} not committed within {self.timeouts.board_s + extra:.0f} s: "
                                + " and ".join(lacks))  # fmt: skip

    async def _commit_hint(self, key: str, msg: m.RoundCommitted, k: int) -> None:
        """A RoundCommitted is a hint: the commit itself is read from metrics' state queryable
        (at most every 0.2 s), so a forged one cannot start the next round early."""
        if msg.round > k:
            self._reject(key, "future", f"RoundCommitted {msg.round} while round {k} commits")
            return
        if msg.round == k and self.committed < k and self._hint_due(("round", k)):
            await self._poll_metrics()

    def _hint_due(self, about: object) -> bool:
        """Whether a hint (a RoundCommitted or ExportsWritten, which anyone could forge) may make
        the world ask metrics now: the first hint of each round or of the exports at once, repeats
        of it at most every 0.2 s. (One limit for all hints held a round's commit back to the next
        1 s poll whenever the round before had committed less than 0.2 s earlier.)"""
        last, at = self._hinted
        if about == last and self._now() - at < 0.2:
            return False
        self._hinted = (about, self._now())
        return True

    async def _poll_metrics(self) -> m.MetricsState | None:
        replies = await query_typed(
            self.bus,
            keys.metrics_state(self.run_id),
            m.MetricsStateQuery(requester="world"),
            m.MetricsState,
            2.0,
        )
        if not replies:
            return None
        state = replies[0]
        self.committed = max(self.committed, state.committed)
        self._missing = state.missing
        return state

    async def _board_exists(self, k: int) -> bool:
        replies = await query_typed(
            self.bus, keys.board_history(self.run_id), m.BoardQuery(round=k), m.BoardHistory, 2.0
        )
        return any(reply.boards for reply in replies)

    async def _await_exports(self, sub: Subscription) -> None:
        started, polled = self._now(), self._now()
        while True:
            try:
                sample = await sub.get(1.0)
                if isinstance(sample.message, m.ExportsWritten) and self._hint_due("exports"):
                    state = await self._poll_metrics()  # a hint: metrics' state says whether it is so
                    if state is not None and state.exports_written:
                        return
            except TimeoutError:
                pass
            if self._now() - polled >= 1.0:
                polled = self._now()
                state = await self._poll_metrics()
                if state is not None and state.exports_written:
                    return
            extra = self._check_lost([keys.alive(self.run_id, "metrics")])
            if self._now() - started > self.timeouts.exports_s + extra:
                raise RunFailed(f"metrics wrote no exports within {self.timeouts.exports_s + extra:.0f} s")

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

    async def _recovery_point(self) -> int:
        """The last committed round, from metrics (0 on a fresh run): where this world starts."""
        deadline = self._now() + self.timeouts.join_s
        while True:
            state = await self._poll_metrics()
            if state is not None:
                self.committed = state.committed
                self.tokens_spent = state.tokens_through_committed
                return state.committed
            if self._now() > deadline:
                raise RunFailed(f"metrics did not answer {keys.metrics_state(self.run_id)} "
                                f"within {self.timeouts.join_s:.0f} s")  # fmt: skip
            await self._status("waiting", 0, "waiting for metrics")
            await asyncio.sleep(0.2)

    async def run(self) -> Phase:
        """The whole experiment ("done", or "stopped" on request at a commit); raises RunFailed
        with a clear message when it cannot finish."""
        rid, rounds = self.run_id, self.cfg.rounds
        served = [
            self.bus.serve(keys.world_config(rid), query_handler(m.ConfigQuery, self._on_config)),
            self.bus.serve(keys.world_stop(rid), query_handler(m.StopRequest, self._on_stop)),
        ]
        token = self.bus.token(keys.alive(rid, "world"))
        self._inbox = {
            robot: self.bus.subscribe(
                keys.robot_action(rid, robot),
                keys.robot_eval_action(rid, robot),
                keys.robot_joined(rid, robot),
            )
            for robot in self.order
        }
        policies = self.bus.subscribe(keys.robot_policy_all(rid), keys.robot_joined_all(rid))
        after = self.bus.subscribe(
            keys.board_round(rid),
            keys.metrics_committed(rid),
            keys.metrics_done(rid),
            keys.robot_joined_all(rid),
        )
        subs = [*self._inbox.values(), policies, after]
        presence = asyncio.create_task(self._watch_presence())
        try:
            first = await self._recovery_point() + 1
            # every round committed (a world restarted after the last commit): nothing to roll back
            self.restore_point = ("policy", first) if first <= rounds else ("round", rounds)
            if first > 1:
                log.warning("resuming run %s: rounds 1..%d committed, %d tokens spent", rid, first - 1,
                            self.tokens_spent)  # fmt: skip
            served.append(self.bus.serve(keys.world_claim(rid), query_handler(m.SlotClaim, self._on_claim)))
            await self._wait_for_participants()
            self.running = True
            await self.bus.publish(keys.world_restore(rid), self._restore_msg())
            if first <= rounds:
                await self._status("running", first - 1, f"boundary writing the policy of round {first}")
                await self._collect_policies(policies, first, announce=True)
            for k in range(first, rounds + 1):
                log.info("round %d starts", k)
                self.restore_point = ("policy", k)
                await self._status("running", k)
                finished = await self._run_round(k)
                if evaluates_after(self.cfg, k):  # greedy episodes with theta^k, part of round k
                    try:
                        self._evals = await run_evals(self, finished, k)
                    except EvalFailed as exc:
                        raise RunFailed(str(exc)) from None
                    await self.bus.publish(keys.world_evals(rid), self._evals)
                outcomes = []
                for robot_id in self.order:
                    outcome = finished.outcome(robot_id)
                    assert outcome is not None
                    outcomes.append(outcome_msg(outcome))
                log.info("round %d rollout done after %d ticks", k, finished.ticks)
                boundary_started = time.perf_counter()
                self.restore_point = ("round", k)
                end = m.RoundEnd(round=k, outcomes=outcomes, tokens_spent=self.tokens_spent)
                await self.bus.publish(keys.world_round_end(rid), end)
                await self._await_commit(after, finished, end)
                log.info("round %d committed, board %d published", k, k)
                if k < rounds:
                    self.restore_point = ("policy", k + 1)
                    await self._collect_policies(policies, k + 1, announce=False)
                    elapsed_ms = (time.perf_counter() - boundary_started) * 1000
                    self.boundary_ms.append(elapsed_ms)
                    log.info("boundary %d -> %d took %.1f ms", k, k + 1, elapsed_ms)
                if self.stop_requested and k < rounds:  # after the boundary the commit started:
                    self.running = False  # its LLM replies (paid for) are in the checkpoints
                    message = f"stopped after round {k} committed ({self.stop_requested}); resumable"
                    await self._status("stopped", k, message)
                    return "stopped"
            await self._await_exports(after)
            self.running = False
            await self._status("done", rounds, "all rounds complete, exports written")
            return "done"
        except RunFailed as exc:
            self.running = False
            await self._status("failed", 0, str(exc))
            raise
        finally:
            presence.cancel()
            for sub in subs:
                sub.close()
            for handle in served:
                handle.close()
            token.close()

    async def _wait_for_participants(self) -> None:
        deadline = self._now() + self.timeouts.join_s
        while not self._joined.is_set():
            missing = sorted(keys.alive_of(k).who for k in self._required() - self.alive)
            await self._status("waiting", 0, f"waiting for {', '.join(missing)}")
            if self._now() > deadline:
                raise RunFailed(
                    f"participants missing after {self.timeouts.join_s:.0f} s: {', '.join(missing)}"
                )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._joined.wait(), 1.0)


# -- the process: `python -m services.world` (what `crossllm serve world` executes) ----------
def serve(cfg: ExperimentConfig, run_id: str, connect: list[str], join_timeout_s: float = 120.0) -> int:
    async def body(bus: Bus) -> int:
        world = WorldService(bus, cfg, run_id)
        world.timeouts.join_s = join_timeout_s
        try:
            phase = await world.run()
        except RunFailed as exc:
            log.error("run %s failed: %s", run_id, exc)
            return runtime.EXIT_FAILED
        return runtime.finished("world", run_id, phase)

    return runtime.run_on_bus(connect, body, run_id, "world")


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@runtime.log_option
@click.option("--config", "config", envvar="CROSSLLM_CONFIG", default=None, help="Preset [CROSSLLM_CONFIG].")
@click.option("--config-file", envvar="CROSSLLM_CONFIG_FILE", type=click.Path(path_type=Path, dir_okay=False),
              help="TOML/JSON configuration [CROSSLLM_CONFIG_FILE].")  # fmt: skip
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Override one factor.")
@click.option("--join-timeout", envvar="CROSSLLM_JOIN_TIMEOUT", type=float, default=120.0, show_default=True)
@click.option("--robots", envvar="CROSSLLM_ROBOTS", type=click.IntRange(min=1, max=64), default=None,
              help="Roster of N generated robots [CROSSLLM_ROBOTS].")  # fmt: skip
def main(run_id: str, connect: str, log_level: str, config: str | None, config_file: Path | None,
         sets: tuple[str, ...], join_timeout: float, robots: int | None) -> None:  # fmt: skip
    """The world: owns poses, ticks and rounds; waits for its roster."""
    runtime.setup_logging(log_level)
    try:
        cfg = runtime.config_from_flags(config, config_file, sets, robots)
    except ConfigError as exc:
        runtime.fail_usage(str(exc))
    sys.exit(serve(cfg, run_id, runtime.endpoints(connect), join_timeout))


if __name__ == "__main__":
    main()
