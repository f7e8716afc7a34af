"""The world service: owns poses, ticks and rounds; runs the lock-step and round protocols.

Per tick it sends every robot that needs one a Step (its previous transition, and its next
observation while it is active), waits for every reply, then executes the actions in roster order.
Robots are independent in the world, so this equals the in-process loop action for action. A
robot whose liveliness token disappears ends the run with a clear failure instead of a hang.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, TypeVar

import click

from crossllm.contracts import keys
from crossllm.contracts import messages as m
from crossllm.contracts.messages import Message
from crossllm.services import runtime
from crossllm.services.bus import Bus, Subscription, query_handler
from crossllm.services.run_dir import resolved_config_dict
from crossllm.shared.config import ConfigError, ExperimentConfig
from crossllm.shared.policy.schema import Action, Policy
from crossllm.shared.robot.agent import start_pose
from crossllm.shared.wire import observation_msg, outcome_msg, policy_of, transition_msg
from crossllm.shared.world.rollout import Rollout

log = logging.getLogger("crossllm.world")
Phase = Literal["waiting", "running", "done", "failed"]
M = TypeVar("M", bound=Message)


class RunFailed(RuntimeError):
    """The run cannot go on (a participant vanished or stopped answering)."""


class ParticipantLost(RuntimeError):
    """What the world's subscriptions fail with when a required participant's token goes away."""


@dataclass
class WorldTimeouts:
    join_s: float = 120.0  # robots, board and metrics to appear
    step_s: float = 60.0  # one tick's replies
    boundary_s: float = 1800.0  # one LLM boundary (real models can be slow)
    board_s: float = 60.0


@dataclass
class WorldService:
    bus: Bus
    cfg: ExperimentConfig
    run_id: str
    timeouts: WorldTimeouts = field(default_factory=WorldTimeouts)
    progress_every_s: float = 0.1
    boundary_ms: list[float] = field(default_factory=list)
    config_doc: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.order = [slot.robot_id for slot in self.cfg.robots]
        if not self.config_doc:  # what robots, board and metrics resolve their configuration from
            self.config_doc = resolved_config_dict(self.cfg)
        self.claims: dict[str, int] = {}  # instance id -> slot
        self.alive: set[str] = set()
        self.running = False
        self.policies: dict[str, Policy] = {}
        self._waiting: list[Subscription] = []
        self._joined = asyncio.Event()
        self._actions: dict[str, Subscription] = {}
        self._last_actions: dict[str, Action] = {}
        self.tokens_spent = 0

    # -- queries ----------------------------------------------------------------------------
    async def _on_config(self, key: str, request: m.ConfigQuery) -> Message:
        return m.ConfigReply(run_id=self.run_id, config=dict(self.config_doc))

    async def _on_claim(self, key: str, request: m.SlotClaim) -> Message:
        iid = request.instance_id
        if iid in self.claims:
            slot = self.claims[iid]
            return m.SlotAssignment(instance_id=iid, granted=True, slot=slot, robot_id=self.order[slot])
        taken = set(self.claims.values())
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
            free = [i for i in range(len(self.order)) if i not in taken]
            if not free:
                return m.SlotAssignment(instance_id=iid, granted=False, reason="every roster slot is taken")
            slot = free[0]
        self.claims[iid] = slot
        log.info("slot %d (%s) claimed by %s", slot, self.order[slot], iid)
        return m.SlotAssignment(instance_id=iid, granted=True, slot=slot, robot_id=self.order[slot])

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
                    if required <= self.alive:
                        self._joined.set()
                    continue
                self.alive.discard(change.key)
                if self.running and change.key in required:
                    who = keys.alive_of(change.key).who
                    for sub in self._waiting:
                        sub.fail(ParticipantLost(f"{who} disappeared"))
        finally:
            watch.close()

    async def _next(self, sub: Subscription, model: type[M], timeout: float, what: str) -> M:
        try:
            return await sub.receive(model, timeout)
        except TimeoutError:
            raise RunFailed(f"no {what} within {timeout:.0f} s") from None
        except ParticipantLost as lost:
            raise RunFailed(f"{lost} while waiting for {what}") from None

    async def _status(self, phase: Phase, round_index: int = 0, message: str = "") -> None:
        status = m.RunStatus(phase=phase, round=round_index, message=message)
        await self.bus.publish(keys.world_status(self.run_id), status)

    # -- protocol ---------------------------------------------------------------------------
    async def _collect_policies(self, sub: Subscription, round_index: int) -> None:
        waiting = set(self.order)
        while waiting:
            msg = await self._next(
                sub,
                m.PolicyReady,
                self.timeouts.boundary_s,
                f"policies for round {round_index} from {sorted(waiting)}",
            )
            if msg.round == round_index and msg.robot_id in waiting:
                self.policies[msg.robot_id] = policy_of(msg.policy)
                self.tokens_spent += msg.tokens
                waiting.discard(msg.robot_id)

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
        """Step (previous transition + observation) out, action back, execute; until terminal
        and the terminal transition is acknowledged."""
        k, inbox = rollout.round, self._actions[rid]
        pending: m.TransitionMsg | None = None
        while True:
            active = rollout.outcome(rid) is None and not rollout.settle_if_on_goal(rid)
            if not active and pending is None:
                return
            tick = rollout.robot_ticks(rid)
            obs = observation_msg(rollout.observe(rid)) if active else None
            await self.bus.publish(
                keys.robot_step(self.run_id, rid),
                m.Step(round=k, tick=tick, observation=obs, previous=pending),
            )
            while True:
                msg = await self._next(
                    inbox, m.ActionMsg, self.timeouts.step_s, f"{rid}'s action for round {k} tick {tick}"
                )
                if (msg.round, msg.tick) == (k, tick):
                    break
            if obs is None:
                return  # the terminal transition is acknowledged
            if msg.action is None:
                raise RunFailed(f"{rid} acknowledged round {k} tick {tick} without an action")
            action = Action(msg.action)
            self._last_actions[rid] = action
            pending = transition_msg(rollout.step(rid, action, self.policies[rid]))
            rollout.advance_robot(rid)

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
                    robot_id=rid, x=obs.pose.x, y=obs.pose.y, distance=obs.distance,
                    action=action.value if action else None, done=rollout.outcome(rid) is not None,
                )
            )  # fmt: skip
        await self.bus.publish(
            keys.telemetry_progress(self.run_id),
            m.TickProgress(round=rollout.round, tick=rollout.ticks, robots=robots),
        )

    async def run(self) -> None:
        """The whole experiment; raises RunFailed with a clear message when it cannot finish."""
        rid = self.run_id
        served = [
            self.bus.serve(keys.world_config(rid), query_handler(m.ConfigQuery, self._on_config)),
            self.bus.serve(keys.world_claim(rid), query_handler(m.SlotClaim, self._on_claim)),
        ]
        self._actions = {robot: self.bus.subscribe(keys.robot_action(rid, robot)) for robot in self.order}
        policies = self.bus.subscribe(keys.robot_policy_all(rid))
        boards = self.bus.subscribe(keys.board_round(rid))
        self._waiting = [*self._actions.values(), policies, boards]
        presence = asyncio.create_task(self._watch_presence())
        try:
            await self._wait_for_participants()
            self.running = True
            await self._status("running", 0, "initialisation boundary")
            await self.bus.publish(keys.world_boundary(rid), m.BoundaryStart(policy_round=1, tokens_spent=0))
            await self._collect_policies(policies, 1)
            for k in range(1, self.cfg.rounds + 1):
                log.info("round %d starts", k)
                await self._status("running", k)
                finished = await self._run_round(k)
                outcomes = []
                for robot_id in self.order:
                    outcome = finished.outcome(robot_id)
                    assert outcome is not None
                    outcomes.append(outcome_msg(outcome))
                log.info("round %d rollout done after %d ticks", k, finished.ticks)
                boundary_started = time.perf_counter()
                await self.bus.publish(
                    keys.world_round_end(rid),
                    m.RoundEnd(round=k, outcomes=outcomes, tokens_spent=self.tokens_spent),
                )
                await self._await_board(boards, k)
                log.info("board %d published", k)
                if k < self.cfg.rounds:
                    await self._collect_policies(policies, k + 1)
                    elapsed_ms = (time.perf_counter() - boundary_started) * 1000
                    self.boundary_ms.append(elapsed_ms)
                    log.info("boundary %d -> %d took %.1f ms", k, k + 1, elapsed_ms)
            self.running = False
            await self._status("done", self.cfg.rounds, "all rounds complete")
        except RunFailed as exc:
            self.running = False
            await self._status("failed", 0, str(exc))
            raise
        finally:
            presence.cancel()
            for sub in self._waiting:
                sub.close()
            for handle in served:
                handle.close()

    async def _wait_for_participants(self) -> None:
        deadline = asyncio.get_running_loop().time() + self.timeouts.join_s
        while not self._joined.is_set():
            missing = sorted(keys.alive_of(k).who for k in self._required() - self.alive)
            await self._status("waiting", 0, f"waiting for {', '.join(missing)}")
            if asyncio.get_running_loop().time() > deadline:
                raise RunFailed(
                    f"participants missing after {self.timeouts.join_s:.0f} s: {', '.join(missing)}"
                )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._joined.wait(), 1.0)

    async def _await_board(self, boards: Subscription, k: int) -> None:
        while True:
            board = await self._next(boards, m.BoardMsg, self.timeouts.board_s, f"board of round {k}")
            if board.round == k:
                return


# -- the process: `python -m crossllm.services.world` (what `crossllm serve world` executes) ----------
def serve(cfg: ExperimentConfig, run_id: str, connect: list[str], join_timeout_s: float = 120.0) -> int:
    async def body(bus: Bus) -> int:
        world = WorldService(bus, cfg, run_id)
        world.timeouts.join_s = join_timeout_s
        try:
            await world.run()
        except RunFailed as exc:
            log.error("run %s failed: %s", run_id, exc)
            return runtime.EXIT_FAILED
        log.info("run %s done", run_id)
        return runtime.EXIT_DONE

    return runtime.run_on_bus(connect, body)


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
