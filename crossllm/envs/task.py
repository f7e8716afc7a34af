"""The task both env adapters share: a resolved configuration and one episode over the world core.

Nothing here imports Gymnasium or PettingZoo. The world itself (NetLogo `fd`, turning, the goal
patch test, box or torus, tick accounting) is `shared.world`; the tick reward is
`shared.control.rewards` and the paper's DQN state is `shared.control.encoding`.
This module only resolves a configuration, keeps one `Rollout` and turns its transitions into
(observation, reward, terminated, truncated, info).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

from shared.config import (
    PAPER_GOAL,
    PAPER_MODELS,
    ConfigError,
    ExperimentConfig,
    WorldConfig,
    generated_roster,
    resolve_config,
)
from shared.control.encoding import FULL_DIM, encode_state
from shared.control.rewards import RewardKind, c4_reward, progress_reward
from shared.policy.schema import (
    ACTIONS,
    DEFAULT_POLICY,
    N_ACTIONS,
    POLICY_FIELDS,
    POLICY_RANGES,
    Policy,
    regional_action,
    sanitize_policy,
)
from shared.robot.agent import start_pose
from shared.world.geometry import Pose, WorldSpec, distance_to, patch_of, towards
from shared.world.rollout import Outcome, Rollout, Transition

ObservationKind = Literal["state", "pose"]
OBSERVATIONS: tuple[ObservationKind, ...] = ("state", "pose")
POSE_DIM = 8
"""Width of the `pose` observation: x, y, sin h, cos h, goal dx, goal dy, d, e/180."""

PolicyArg = Policy | Mapping[str, Any]
PoliciesArg = PolicyArg | Mapping[str, PolicyArg]


def _policy(value: PolicyArg, where: str) -> Policy:
    """A Policy, or a mapping of policy fields (missing ones keep DEFAULT_POLICY); never clamped."""
    if isinstance(value, Policy):
        return value
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: a policy is a Policy or a mapping of its fields, got {value!r}")
    unknown = sorted(str(k) for k in value if k not in POLICY_FIELDS)
    if unknown:
        raise ConfigError(f"{where}: unknown policy fields {unknown}; fields are {list(POLICY_FIELDS)}")
    policy, report = sanitize_policy(value)
    bad = [name for name in report.defaulted if name in value] + list(report.clamped)
    if bad:
        ranges = {name: POLICY_RANGES.get(name, "an action name") for name in bad}
        raise ConfigError(f"{where}: invalid policy fields {ranges} (got {dict(value)})")
    return policy


def resolve_policies(value: PoliciesArg | None, robot_ids: Sequence[str], where: str) -> dict[str, Policy]:
    """One policy for every robot, or a mapping robot_id -> policy (robots left out keep the default)."""
    if value is None:
        return dict.fromkeys(robot_ids, DEFAULT_POLICY)
    if isinstance(value, Mapping) and value and all(k in robot_ids for k in value):
        per_robot = {rid: _policy(p, f"{where}[{rid!r}]") for rid, p in value.items()}
        return {rid: per_robot.get(rid, DEFAULT_POLICY) for rid in robot_ids}
    if isinstance(value, Mapping) and any(k not in POLICY_FIELDS for k in value):
        raise ConfigError(
            f"{where}: keys {sorted(map(str, value))} are neither all robot ids {list(robot_ids)} "
            f"nor policy fields {list(POLICY_FIELDS)}"
        )
    policy = _policy(value, where)  # a mapping of policy fields, or a Policy
    return dict.fromkeys(robot_ids, policy)


def _start_slots(starts: Any, models: Sequence[str]) -> list[dict[str, Any]]:
    if isinstance(starts, str | bytes) or not isinstance(starts, Sequence) or not starts:
        raise ConfigError(f"starts: give a non-empty list of (x, y) or (x, y, heading), got {starts!r}")
    slots = []
    for i, start in enumerate(starts):
        ok = isinstance(start, Sequence) and len(start) in (2, 3)
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in start)
        if not ok or not all(math.isfinite(v) for v in start):
            raise ConfigError(
                f"starts[{i}]: expected (x, y) or (x, y, heading) of finite numbers, got {start!r}"
            )
        slot: dict[str, Any] = {"robot_id": f"r{i + 1}", "start": (float(start[0]), float(start[1]))}
        slot["model"] = models[i % len(models)]
        if len(start) == 3:
            slot["heading"] = float(start[2])
        slots.append(slot)
    return slots


def resolve_task_config(
    config: ExperimentConfig | WorldConfig | Mapping[str, Any] | None = None,
    *,
    preset: str | None = None,
    n_robots: int | None = None,
    starts: Sequence[Sequence[float]] | None = None,
    goal: tuple[int, int] | None = None,
    max_ticks: int | None = None,
    world: WorldConfig | Mapping[str, Any] | None = None,
    topology: str | None = None,
    reward: str | None = None,
    state_dim: int | None = None,
) -> ExperimentConfig:
    """The project's ExperimentConfig with the keyword arguments layered over `config`.

    `config` is a full ExperimentConfig, its world part (WorldConfig), or a mapping with the keys of
    a config file; `preset` names one of shared.config.PRESETS (C4 when nothing names one).
    Everything is validated by ExperimentConfig itself (goal inside the world, starts inside and off
    the goal patch); a bad value raises ConfigError saying what and where.
    """
    if isinstance(config, ExperimentConfig):
        if preset is not None:
            raise ConfigError(f"give config or preset={preset!r}, not both (the config is already resolved)")
        values: dict[str, Any] = config.model_dump()
        if not values["roster"]:  # the paper's roster; an explicit empty one is refused (N = 0)
            del values["roster"]
    elif isinstance(config, WorldConfig):
        values = {"world": config.model_dump()}
    elif isinstance(config, Mapping):
        values = dict(config)
    elif config is None:
        values = {}
    else:
        raise ConfigError(
            f"config: expected an ExperimentConfig, a WorldConfig or a mapping, got {type(config).__name__}"
        )
    if world is not None:
        values["world"] = world.model_dump() if isinstance(world, WorldConfig) else dict(world)
    if topology is not None:
        values["world"] = {**dict(values.get("world") or {}), "topology": topology}
    for key, value in (
        ("goal", goal),
        ("max_ticks", max_ticks),
        ("reward", reward),
        ("state_dim", state_dim),
    ):
        if value is not None:
            values[key] = value
    where = "crossllm.envs"
    if n_robots is not None:
        if isinstance(n_robots, bool) or not isinstance(n_robots, int) or n_robots < 1:
            raise ConfigError(f"n_robots: expected a whole number >= 1, got {n_robots!r}")
        if starts is not None and len(starts) != n_robots:
            raise ConfigError(f"n_robots = {n_robots} but {len(starts)} starts were given")
    # the roster goes in with the world and goal, validated together in one resolve
    if starts is not None:
        values["roster"] = _start_slots(starts, PAPER_MODELS)
    elif n_robots is not None:
        try:
            world_cfg = WorldConfig.model_validate(values.get("world") or {})
        except ValidationError as exc:
            raise ConfigError(f"{where}: world: {exc.errors()[0]['msg']}") from exc
        goal_xy = values.get("goal", PAPER_GOAL)
        if not (isinstance(goal_xy, Sequence) and len(goal_xy) == 2):
            raise ConfigError(f"{where}: goal: expected [x, y], got {goal_xy!r}")
        world_part = None if world_cfg == WorldConfig() else world_cfg  # N = 3: the paper's starts
        generated = generated_roster(n_robots, (int(goal_xy[0]), int(goal_xy[1])), world_part)
        values["roster"] = [slot.model_dump() for slot in generated]
    elif not values.get("roster"):
        where = f"{where} (the paper's starts; give starts= or n_robots= for this world and goal)"
    return resolve_config(preset, values, where=where)


TASK_OPTIONS = frozenset(
    name for name, p in inspect.signature(resolve_task_config).parameters.items() if p.kind is p.KEYWORD_ONLY
)
"""The keyword arguments that layer over the configuration (preset, n_robots, starts, goal, ...)."""


@dataclass(frozen=True)
class NavTask:
    """A resolved task: the configuration, the robots' policies and the observation kind."""

    config: ExperimentConfig
    policies: Mapping[str, Policy]
    observation: ObservationKind = "state"
    random_starts: bool = False
    """Each reset draws every start position uniformly in the world (off the goal patch)."""
    random_headings: bool = False
    """Each reset draws every start heading uniformly in [0, 360) instead of facing the goal."""

    def __post_init__(self) -> None:
        if self.observation not in OBSERVATIONS:
            raise ConfigError(f"observation: expected one of {list(OBSERVATIONS)}, got {self.observation!r}")
        for name in ("random_starts", "random_headings"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: expected True or False, got {getattr(self, name)!r}")

    @property
    def world(self) -> WorldSpec:
        return self.config.world_spec

    @property
    def goal(self) -> tuple[int, int]:
        return self.config.goal

    @property
    def max_ticks(self) -> int:
        return self.config.max_ticks

    @property
    def reward_kind(self) -> RewardKind:
        return self.config.reward

    @property
    def robot_ids(self) -> list[str]:
        return [slot.robot_id for slot in self.config.robots]

    @property
    def obs_dim(self) -> int:
        return self.config.state_dim if self.observation == "state" else POSE_DIM

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the observation Box; every observation lies inside it."""
        w = self.world
        d_max = math.hypot(w.size, w.size)  # no two points of the world are farther apart
        if self.observation == "state":
            # nav: d/100, e/180, near, aligned, d_prev/100; policy fields / their range maxima; prior
            low = [0.0, -1.0, 0.0, 0.0, 0.0] + [0.0] * (FULL_DIM - 5)
            high = [d_max / 100.0, 1.0, 1.0, 1.0, d_max / 100.0] + [1.0] * (FULL_DIM - 5)
            low, high = low[: self.obs_dim], high[: self.obs_dim]
        else:
            low = [w.lo, w.lo, -1.0, -1.0, -w.size, -w.size, 0.0, -1.0]
            high = [w.hi, w.hi, 1.0, 1.0, w.size, w.size, d_max, 1.0]
        return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)

    def start_poses(
        self, rng: np.random.Generator | None, only: Sequence[str] | None = None
    ) -> list[tuple[str, Pose]]:
        """Configured starts (facing the goal unless a heading is set), or drawn ones with `rng`;
        `only` keeps those robots (drawn in roster order, one draw set per robot kept)."""
        cfg, w, (gx, gy) = self.config, self.world, self.goal
        out = []
        for slot in cfg.robots:
            if only is not None and slot.robot_id not in only:
                continue
            pose = start_pose(cfg, slot)
            if self.random_starts and rng is not None:
                while True:  # rejection: the goal patch is one of (max - min + 1)^2 patches
                    x, y = (float(v) for v in rng.uniform(w.lo, w.hi, size=2))
                    if w.contains(x, y) and (patch_of(x), patch_of(y)) != (gx, gy):
                        break
                pose = Pose(x, y, towards(w, x, y, gx, gy) or 0.0)
            if self.random_headings and rng is not None:
                pose = Pose(pose.x, pose.y, float(rng.uniform(0.0, 360.0)) % 360.0)
            out.append((slot.robot_id, pose))
        return out


def make_task(
    config: ExperimentConfig | WorldConfig | Mapping[str, Any] | None = None,
    *,
    policy: PoliciesArg | None = None,
    observation: ObservationKind = "state",
    random_starts: bool = False,
    random_headings: bool = False,
    **overrides: Any,
) -> NavTask:
    """`resolve_task_config(config, **overrides)` plus the env-only options (see the envs README)."""
    unknown = sorted(set(overrides) - TASK_OPTIONS)
    if unknown:
        known = sorted(TASK_OPTIONS | {"config", "policy", "observation", "random_starts", "random_headings"})
        raise ConfigError(
            f"unknown env options {unknown}; options are {known} (and render_mode; robot for GoalNavEnv)"
        )
    cfg = resolve_task_config(config, **overrides)
    ids = [slot.robot_id for slot in cfg.robots]
    return NavTask(cfg, resolve_policies(policy, ids, "policy"), observation, random_starts, random_headings)


def tick_reward(kind: RewardKind, policy: Policy, t: Transition) -> float:
    """The DQN's tick reward of the configuration (paper Table I, or C1/C2's progress reward)."""
    b = t.before
    if kind == "c4":
        return c4_reward(
            policy, t.action, b.distance, b.angle_error, t.distance_next, t.angle_error_next,
            t.on_goal_next, t.timeout_next,
        )  # fmt: skip
    return progress_reward(b.distance, t.distance_next, t.on_goal_next, t.timeout_next)


@dataclass(frozen=True)
class RobotStep:
    """One robot's share of an env step."""

    reward: float
    terminated: bool
    truncated: bool
    transition: Transition | None  # None: the robot was already on the goal and executed nothing


def action_index(action: Any, where: str) -> int:
    """An action as its index in ACTIONS; a bool, a float or an out-of-range value is an error."""
    try:
        is_int = np.issubdtype(np.asarray(action).dtype, np.integer) and np.ndim(action) == 0
    except TypeError:
        is_int = False
    if isinstance(action, bool) or not is_int or not 0 <= int(action) < N_ACTIONS:
        raise ValueError(f"{where}: an action is an integer in [0, {N_ACTIONS}), got {action!r}")
    return int(action)


class NavEpisode:
    """One episode (a round in the paper's words) of every robot of a task, over one Rollout."""

    def __init__(
        self,
        task: NavTask,
        round_index: int,
        starts: Sequence[tuple[str, Pose]],
        policies: Mapping[str, Policy],
    ) -> None:
        self.task = task
        self.policies = dict(policies)
        self.rollout = Rollout(task.world, task.goal, task.max_ticks, round_index, list(starts))
        gx, gy = task.goal
        # d_prev of the paper's state: at reset it equals the current distance (SPEC 5)
        self._prev = {rid: distance_to(task.world, p.x, p.y, gx, gy) for rid, p in starts}
        self._last: dict[str, Transition] = {}

    def observe(self, robot_id: str) -> np.ndarray:
        obs = self.rollout.observe(robot_id)
        d, e = obs.distance, obs.angle_error
        if self.task.observation == "state":
            return encode_state(
                self.task.config.state_dim, self.policies[robot_id], d, e, self._prev[robot_id]
            )
        w, (gx, gy), p = self.task.world, self.task.goal, obs.pose
        bearing = towards(w, p.x, p.y, gx, gy)  # the shortest (wrapped on a torus) vector to the goal
        dx, dy = (
            (0.0, 0.0)
            if bearing is None
            else (d * math.sin(math.radians(bearing)), d * math.cos(math.radians(bearing)))
        )
        h = math.radians(p.heading)
        return np.array([p.x, p.y, math.sin(h), math.cos(h), dx, dy, d, e / 180.0], dtype=np.float32)

    def info(self, robot_id: str) -> dict[str, Any]:
        obs = self.rollout.observe(robot_id)
        policy = self.policies[robot_id]
        out: dict[str, Any] = {
            "round": obs.round,
            "tick": obs.tick,
            "x": obs.pose.x,
            "y": obs.pose.y,
            "heading": obs.pose.heading,
            "distance": obs.distance,
            "angle_error": obs.angle_error,
            "regional_action": regional_action(policy, obs.distance, obs.angle_error).position,
        }
        last = self._last.get(robot_id)
        if last is not None:
            out.update(action=last.action.position, turn_deg=last.turn_deg, forward=last.forward)
        outcome: Outcome | None = self.rollout.outcome(robot_id)
        if outcome is not None:
            out.update(success=outcome.success, finish_tick=outcome.finish_tick)
        return out

    def act(self, robot_id: str, index: int) -> RobotStep:
        """The world's action phase for one live robot (as shared.experiment.run_rollout does it)."""
        if self.rollout.settle_if_on_goal(robot_id):  # on the goal at the start of its turn
            return RobotStep(0.0, True, False, None)
        policy = self.policies[robot_id]
        action = ACTIONS[index]
        t = self.rollout.step(robot_id, action, self.rollout.policy_motion(robot_id, action, policy))
        self._prev[robot_id] = t.before.distance
        self._last[robot_id] = t
        terminated = t.on_goal_next
        return RobotStep(
            tick_reward(self.task.reward_kind, policy, t), terminated, t.timeout_next and not terminated, t
        )

    def end_tick(self) -> None:
        """NetLogo's `tick` after every live robot has acted."""
        self.rollout.advance_tick()
