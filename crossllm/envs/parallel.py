"""The N-robot goal-reaching task as a PettingZoo `ParallelEnv` (see crossllm.envs)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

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
    from gymnasium import spaces
    from gymnasium.utils import seeding
except ImportError as exc:
    raise MissingEnvDependency("gymnasium") from exc
try:
    from pettingzoo import ParallelEnv
except ImportError as exc:
    raise MissingEnvDependency("pettingzoo") from exc

STATE_FIELDS = ("x", "y", "sin_heading", "cos_heading", "live")
"""Per robot, in roster order, of the global `state()`."""


class GoalNavParallelEnv(ParallelEnv):  # type: ignore[misc]  # pettingzoo ships no type hints
    """N robots, each driving to the goal patch; one `step` is one control tick of the world.

    Agents are the roster's robot_ids ("r1", "r2", ... ; the paper's three by default). Every live
    robot must get an action in each step; the robots act in roster order, then the tick advances
    (NetLogo's `tick`), exactly as `shared.experiment.run_rollout` does it. A robot that
    reaches the goal (terminated) or runs out of ticks (truncated, at T_max) leaves `agents`; the
    episode ends when none is left. Robots do not collide or block each other (SPEC 1).

    Spaces, reward, termination and info per robot are GoalNavEnv's (see its docstring).
    `state()` is the global state: per robot (roster order) x, y, sin h, cos h, live (1/0).
    `policy` is one policy for every robot or a mapping robot_id -> policy (each robot owns its
    LLM's policy); reset(options={"policy": ...}) installs new ones for the next episode.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012  (PettingZoo's convention)
        "render_modes": ["ansi"],
        "name": "crossllm_goalnav_v0",
        "is_parallelizable": True,
        "render_fps": 4,
    }

    def __init__(
        self,
        config: ExperimentConfig | WorldConfig | Mapping[str, Any] | None = None,
        *,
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
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.possible_agents: list[str] = self.task.robot_ids
        self.agents: list[str] = []
        low, high = self.task.observation_bounds()
        self.observation_spaces = {a: spaces.Box(low, high, dtype=np.float32) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        w, n = self.task.world, len(self.possible_agents)
        self.state_space = spaces.Box(
            np.tile(np.array([w.lo, w.lo, -1.0, -1.0, 0.0], dtype=np.float32), n),
            np.tile(np.array([w.hi, w.hi, 1.0, 1.0, 1.0], dtype=np.float32), n),
            dtype=np.float32,
        )
        self.policies: dict[str, Policy] = dict(self.task.policies)
        self._rng: np.random.Generator | None = None
        self._episode: NavEpisode | None = None
        self._round = 0

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None or self._rng is None:
            self._rng, _ = seeding.np_random(seed)
        if options and options.get("policy") is not None:
            self.policies = resolve_policies(
                options["policy"], self.possible_agents, "reset options['policy']"
            )
        self._round = 1 if seed is not None else self._round + 1  # a seed starts a new sequence
        self._episode = NavEpisode(self.task, self._round, self.task.start_poses(self._rng), self.policies)
        self.agents = list(self.possible_agents)
        ep = self._episode
        return {a: ep.observe(a) for a in self.agents}, {a: ep.info(a) for a in self.agents}

    def step(
        self, actions: Mapping[str, Any]
    ) -> tuple[
        dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]
    ]:
        ep = self._episode
        if ep is None or not self.agents:
            raise RuntimeError(
                "GoalNavParallelEnv.step: no live agents (the episode is over); call reset() first"
            )
        missing = [a for a in self.agents if a not in actions]
        stray = [a for a in actions if a not in self.agents]
        if missing or stray:
            raise ValueError(
                f"GoalNavParallelEnv.step: actions must cover exactly the live agents {self.agents}; "
                f"missing {missing}, not live {stray}"
            )
        indices = {
            a: action_index(actions[a], f"GoalNavParallelEnv.step: actions[{a!r}]") for a in self.agents
        }
        acting = list(self.agents)
        results = {a: ep.act(a, indices[a]) for a in acting}  # roster order, as the world's action phase
        ep.end_tick()
        rewards = {a: r.reward for a, r in results.items()}
        terminated = {a: r.terminated for a, r in results.items()}
        truncated = {a: r.truncated for a, r in results.items()}
        self.agents = [a for a in acting if not (terminated[a] or truncated[a])]
        return (
            {a: ep.observe(a) for a in acting},
            rewards,
            terminated,
            truncated,
            {a: ep.info(a) for a in acting},
        )

    def state(self) -> np.ndarray:
        if self._episode is None:
            raise RuntimeError("GoalNavParallelEnv.state: call reset() first")
        live = set(self.agents)
        rows = []
        for a in self.possible_agents:
            p = self._episode.rollout.pose(a)
            h = math.radians(p.heading)
            rows.extend([p.x, p.y, math.sin(h), math.cos(h), 1.0 if a in live else 0.0])
        return np.array(rows, dtype=np.float32)

    def render(self) -> str | None:
        if self.render_mode != "ansi" or self._episode is None:
            return None
        lines = []
        for a in self.possible_agents:
            info = self._episode.info(a)
            status = "live" if a in self.agents else ("at goal" if info.get("success") else "done")
            lines.append(
                f"round {info['round']} · tick {info['tick']} · {a} at ({info['x']:.2f}, {info['y']:.2f}) "
                f"heading {info['heading']:.1f} d = {info['distance']:.2f} ({status})"
            )
        return "\n".join(lines)

    def close(self) -> None:
        pass


def parallel_env(
    config: ExperimentConfig | WorldConfig | Mapping[str, Any] | None = None, **kwargs: Any
) -> GoalNavParallelEnv:
    """The N-robot task as a PettingZoo ParallelEnv (PettingZoo's `parallel_env()` convention).

    config: an ExperimentConfig (its world, goal, T_max, roster, reward and state_dim), its world
    part (a WorldConfig), or a mapping of config-file keys; keyword arguments override it:
    preset, n_robots, starts [(x, y) or (x, y, heading)], goal (x, y), max_ticks, world
    (WorldConfig or {min, max, topology}), topology ("box" | "torus"), reward ("c4" | "progress"),
    state_dim (5 | 15), policy, observation ("state" | "pose"), random_starts, random_headings,
    render_mode ("ansi").
    """
    return GoalNavParallelEnv(config, **kwargs)
