"""GoalNavEnv: one robot of the goal-reaching task as a Gymnasium `Env` (see crossllm.envs)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, SupportsFloat

import numpy as np

from crossllm.envs._deps import MissingEnvDependency
from crossllm.envs.task import (
    NavEpisode,
    NavTask,
    ObservationKind,
    PoliciesArg,
    action_index,
    make_task,
    resolve_policies,
)
from shared.config import ConfigError, ExperimentConfig, WorldConfig
from shared.policy.schema import N_ACTIONS, Policy

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:
    raise MissingEnvDependency("gymnasium") from exc


class GoalNavEnv(gym.Env[np.ndarray, np.int64]):
    """One robot driving to the goal patch of the paper's NetLogo world.

    Built like `parallel_env` (same keyword arguments, same world core) plus `robot`, the roster
    index or robot_id of the robot this env drives (default the first, r1 = start (49, 40)).

    - action_space: Discrete(5), the paper's action set in its order: 0 FORWARD, 1 FORWARD_SMALL,
      2 TURN_ONLY, 3 TURN_AND_FORWARD, 4 TURN_AND_FORWARD_SMALL; distances and turn limits come
      from the robot's policy (default DEFAULT_POLICY: delta 1.5, delta_near 0.5, omega 30).
    - observation_space: Box(float32). `observation="state"` (default): the paper's DQN state s_t,
      width `state_dim` (15 for C4: nav 5 + policy 5 + LLM-prior one-hot 5; 5 for C1/C2).
      `observation="pose"`: [x, y, sin h, cos h, goal dx, goal dy, d, e/180] in world units.
    - reward: the configuration's tick reward (`reward="c4"`, paper Table I: -0.01 per tick,
      shaping terms, +1 on arrival, -1 on timeout; or `"progress"`, C1/C2's).
    - terminated: the robot's patch is the goal patch. truncated: T_max ticks without arriving.
    - info: round, tick, x, y, heading, distance, angle_error, regional_action (the policy's
      regional-rule action index: the LLM prior), after a step action/turn_deg/forward, and at the
      end success and finish_tick (the paper's T_i^k).
    - reset(options={"policy": {...}}) installs a new policy for the next episode (a round boundary
      in the paper's words); other option keys are ignored.
    """

    metadata: dict[str, Any] = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012  (Gymnasium's)

    def __init__(
        self,
        config: ExperimentConfig | WorldConfig | Mapping[str, Any] | None = None,
        *,
        robot: int | str = 0,
        render_mode: str | None = None,
        policy: PoliciesArg | None = None,
        observation: ObservationKind = "state",
        random_starts: bool = False,
        random_headings: bool = False,
        **overrides: Any,
    ) -> None:
        self.task: NavTask = make_task(
            config,
            policy=policy,
            observation=observation,
            random_starts=random_starts,
            random_headings=random_headings,
            **overrides,
        )
        ids = self.task.robot_ids
        if isinstance(robot, str) and robot in ids:
            self.robot_id = robot
        elif isinstance(robot, int) and not isinstance(robot, bool) and 0 <= robot < len(ids):
            self.robot_id = ids[robot]
        else:
            raise ConfigError(f"robot: expected an index in [0, {len(ids)}) or one of {ids}, got {robot!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        low, high = self.task.observation_bounds()
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.policy: Policy = self.task.policies[self.robot_id]
        self._episode: NavEpisode | None = None
        self._done = True
        self._round = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options and options.get("policy") is not None:
            self.policy = resolve_policies(options["policy"], [self.robot_id], "reset options['policy']")[
                self.robot_id
            ]
        self._round = 1 if seed is not None else self._round + 1  # a seed starts a new sequence
        starts = self.task.start_poses(self.np_random, only=[self.robot_id])
        self._episode = NavEpisode(self.task, self._round, starts, {self.robot_id: self.policy})
        self._done = False
        return self._episode.observe(self.robot_id), self._episode.info(self.robot_id)

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        episode = self._episode
        if episode is None or self._done:
            raise RuntimeError("GoalNavEnv.step: the episode is over (or never began); call reset() first")
        index = action_index(action, "GoalNavEnv.step")
        result = episode.act(self.robot_id, index)
        episode.end_tick()
        self._done = result.terminated or result.truncated
        info = episode.info(self.robot_id)
        return episode.observe(self.robot_id), result.reward, result.terminated, result.truncated, info

    def render(self) -> str | None:  # ansi only: a text line
        if self.render_mode != "ansi" or self._episode is None:
            return None
        info = self._episode.info(self.robot_id)
        gx, gy = self.task.goal
        return (
            f"round {info['round']} · tick {info['tick']} · {self.robot_id} at ({info['x']:.2f}, "
            f"{info['y']:.2f}) heading {info['heading']:.1f} · goal ({gx}, {gy}) d = {info['distance']:.2f}"
        )


ENV_ID = "crossllm/GoalNav-v0"
"""`gymnasium.make(ENV_ID, **kwargs)` builds a GoalNavEnv (registered when this module loads)."""
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="crossllm.envs.gym_env:GoalNavEnv")
