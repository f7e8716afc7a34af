"""One round's rollout bookkeeping as the world keeps it: poses, the tick counter, terminal flags.

Tick accounting (SPEC section 1, paper section III-A): a control tick is one pass of the action
phase for every active robot, and the counter advances after that phase. An arrival or timeout
detected after an executed action is recorded as `ticks + 1`; a turtle already on the goal patch at
the start of its turn executes nothing and is recorded with the current `ticks`. Timeout:
phi_{t+1} = 1[t + 1 >= T_max], y = 0, T = T_max. [decision] When arrival and timeout coincide, the
turtle is on the goal patch, so the record is a success at T = T_max (the DQN still sees both flags).

The world owns the physics, the robot its policy: a step executes the motion the robot commands
(`action_motion` of its action, its policy and the observed angle error, computed on its side).
Platforms (issue #11): a robot with an Actuator in the WorldSpec has its commanded motion capped at
the platform's limits (a no-op for a policy the sanitizer already clamped), and, on a noisy
platform, the executed move perturbed by two standard-normal draws (z_turn, z_step) from
`numpy.random.default_rng([seed, slot, round, *noise_tag, tick])`: stateless, so a replayed round or
another process draws the same. The Transition keeps the commanded turn_deg / forward (SPEC 10);
its `after` pose is where the executed move took the robot. A robot without a noisy platform draws
nothing (the paper's runs are unchanged).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from shared.policy.schema import Action, Policy
from shared.world.geometry import (
    Actuator,
    Motion,
    Pose,
    WorldSpec,
    action_motion,
    angle_error,
    cap_motion,
    distance_to,
    execute,
    noisy_motion,
    on_patch,
)

NOISE_TAG_TRAIN = 1101
"""Stream tag of the actuation noise of training rounds."""
NOISE_TAG_EVAL = 1102
"""Stream tag for evaluation rollouts (pass `noise_tag=(NOISE_TAG_EVAL, episode)`)."""


def noise_draws(seed: int, slot: int, round_index: int, tag: Sequence[int], tick: int) -> tuple[float, float]:
    """(z_turn, z_step): the two standard-normal draws of one executed action on a noisy platform."""
    z = np.random.default_rng([seed, slot, round_index, *tag, tick]).standard_normal(2)
    return float(z[0]), float(z[1])


@dataclass(frozen=True)
class Observation:
    """What a robot senses before it acts at tick `tick`."""

    robot_id: str
    round: int
    tick: int
    pose: Pose
    distance: float
    angle_error: float


@dataclass(frozen=True)
class Transition:
    """The result of one executed action (one row of ticks.csv, reward aside)."""

    before: Observation
    action: Action
    turn_deg: float
    forward: float
    after: Pose
    distance_next: float
    angle_error_next: float
    on_goal_next: bool
    timeout_next: bool

    @property
    def done(self) -> bool:
        """eta = 1 for a terminal transition: arrival or timeout."""
        return self.on_goal_next or self.timeout_next


@dataclass(frozen=True)
class Outcome:
    """y_i^k and T_i^k of one robot-round plus its final state."""

    robot_id: str
    success: bool
    finish_tick: int
    final_pose: Pose
    final_distance: float


@dataclass
class _Turtle:
    robot_id: str
    pose: Pose
    outcome: Outcome | None = None
    ticks: int = 0  # the global tick counter as this turtle sees it


@dataclass
class Rollout:
    """The world's state during round `round`: every turtle starts at its start pose."""

    world: WorldSpec
    goal: tuple[int, int]
    max_ticks: int
    round: int
    starts: Sequence[tuple[str, Pose]]
    noise_tag: int | tuple[int, ...] = NOISE_TAG_TRAIN
    """Actuation-noise stream tag(s): training rounds use NOISE_TAG_TRAIN; an evaluation rollout
    passes its own (e.g. (NOISE_TAG_EVAL, episode)) so it never draws the training stream."""
    _turtles: dict[str, _Turtle] = field(default_factory=dict)
    _actuators: dict[str, Actuator] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._turtles = {rid: _Turtle(rid, pose) for rid, pose in self.starts}
        self._actuators = dict(self.world.actuators)

    @property
    def ticks(self) -> int:
        """The global tick counter (every turtle's counter advances with each full pass)."""
        return max((t.ticks for t in self._turtles.values()), default=0)

    def robot_ticks(self, robot_id: str) -> int:
        return self._turtles[robot_id].ticks

    @property
    def robot_ids(self) -> list[str]:
        return list(self._turtles)

    def active(self) -> list[str]:
        """Robots still acting, in roster order."""
        return [rid for rid, t in self._turtles.items() if t.outcome is None]

    @property
    def finished(self) -> bool:
        return not self.active()

    def outcome(self, robot_id: str) -> Outcome | None:
        return self._turtles[robot_id].outcome

    def pose(self, robot_id: str) -> Pose:
        return self._turtles[robot_id].pose

    def observe(self, robot_id: str) -> Observation:
        turtle = self._turtles[robot_id]
        pose = turtle.pose
        gx, gy = self.goal
        return Observation(
            robot_id=robot_id,
            round=self.round,
            tick=turtle.ticks,
            pose=pose,
            distance=distance_to(self.world, pose.x, pose.y, gx, gy),
            angle_error=angle_error(self.world, pose, gx, gy),
        )

    def _finish(self, turtle: _Turtle, success: bool, tick: int) -> None:
        gx, gy = self.goal
        p = turtle.pose
        turtle.outcome = Outcome(turtle.robot_id, success, tick, p, distance_to(self.world, p.x, p.y, gx, gy))

    def settle_if_on_goal(self, robot_id: str) -> bool:
        """Start of a turn: a turtle already on the goal patch executes nothing, T = ticks."""
        turtle = self._turtles[robot_id]
        if turtle.outcome is None and on_patch(turtle.pose, *self.goal):
            self._finish(turtle, True, turtle.ticks)
            return True
        return turtle.outcome is not None

    def step(self, robot_id: str, action: Action, motion: Motion) -> Transition:
        """Execute one action of an active robot: the motion it commands for it (the robot computes
        it from its own policy, `policy_motion`), capped at its platform, noise added."""
        turtle = self._turtles[robot_id]
        if turtle.outcome is not None:
            raise ValueError(f"robot {robot_id} is terminal in round {self.round}")
        if turtle.ticks >= self.max_ticks:
            raise ValueError(f"round {self.round} is past T_max = {self.max_ticks}")
        before = self.observe(robot_id)
        executed = motion
        actuator = self._actuators.get(robot_id)
        if actuator is not None:
            motion = executed = cap_motion(motion, actuator)
            if actuator.noisy:
                executed = self._noisy(actuator, motion, turtle.ticks)
        after = execute(self.world, before.pose, executed)
        turtle.pose = after
        gx, gy = self.goal
        arrived = on_patch(after, gx, gy)
        timeout = turtle.ticks + 1 >= self.max_ticks  # phi_{t+1} = 1[t + 1 >= T_max]
        if arrived:
            self._finish(turtle, True, turtle.ticks + 1)
        elif timeout:
            self._finish(turtle, False, self.max_ticks)
        return Transition(
            before=before,
            action=action,
            turn_deg=motion.turn_deg,
            forward=motion.forward,
            after=after,
            distance_next=distance_to(self.world, after.x, after.y, gx, gy),
            angle_error_next=angle_error(self.world, after, gx, gy),
            on_goal_next=arrived,
            timeout_next=timeout,
        )

    def policy_motion(self, robot_id: str, action: Action, policy: Policy) -> Motion:
        """The motion robot `robot_id` commands for `action` with `policy` at its current
        observation: the robot's side of a step, for the places that play both (in-process runs,
        the gym adapters)."""
        return action_motion(action, policy, self.observe(robot_id).angle_error)

    def _noisy(self, actuator: Actuator, motion: Motion, tick: int) -> Motion:
        tag = (self.noise_tag,) if isinstance(self.noise_tag, int) else tuple(self.noise_tag)
        z_turn, z_step = noise_draws(self.world.seed, actuator.slot, self.round, tag, tick)
        return noisy_motion(motion, actuator, z_turn, z_step)

    def advance_tick(self) -> None:
        """NetLogo's `tick` after the action phase of every active robot."""
        for turtle in self._turtles.values():
            turtle.ticks += 1

    def restart_robot(self, robot_id: str) -> None:
        """Put one robot back at its start, as at tick 0 of the round (its round is replayed)."""
        start = dict(self.starts)[robot_id]
        self._turtles[robot_id] = _Turtle(robot_id, start)

    def advance_robot(self, robot_id: str) -> None:
        """One robot's share of `tick`. Robots do not interact in the world (SPEC 1), so the
        world may run each robot's action phases on its own: its counter then equals the global
        tick at every one of its actions, and the records are the same as in lock-step."""
        self._turtles[robot_id].ticks += 1
