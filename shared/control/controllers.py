"""Tick-level controllers (SPEC section 5): the regional rule (C3) and the DQN learners (C1/C2/C4).

A controller sees the active policy and the world's observation, returns the action, and learns
from the executed transition. The DQN state encoding follows the d_prev rule of SPEC section 5:
at selection both distance entries hold d_t; the stored next state holds d_{t+1} and d_t.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from contracts import messages as m
from shared.config import ExperimentConfig
from shared.control.encoding import encode_state, prior_one_hot
from shared.control.rewards import c4_reward, progress_reward
from shared.control.types import Choice, LearnOutcome, RoundStats
from shared.learning.agent import DqnAgent
from shared.learning.spec import LearnerSpec
from shared.policy.schema import ACTIONS, Policy, regional_action
from shared.world.rollout import Observation, Transition


class RuleController:
    """C3: the current policy's regional action is executed directly; nothing is learned."""

    blocking = False

    def begin_round(self) -> None:
        pass

    def choose(self, policy: Policy, obs: Observation) -> Choice:
        action = regional_action(policy, obs.distance, obs.angle_error)
        return Choice(action, action, None)

    def learn(self, policy: Policy, transition: Transition) -> LearnOutcome:
        return LearnOutcome(None, None)

    def round_stats(self) -> RoundStats:
        return RoundStats(None, None, None)

    def drain_tick_calls(self) -> list[m.LlmCallRow]:
        return []

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class DqnController:
    """C1/C2 vanilla DQN and C4 policy-conditioned Double DQN, per the learner spec."""

    blocking = False

    def __init__(self, cfg: ExperimentConfig, spec: LearnerSpec, rng: np.random.Generator) -> None:
        self.state_dim = spec.state_dim
        self.reward_kind = cfg.reward
        self.agent = DqnAgent(spec, rng)
        self._pending: tuple[np.ndarray, int] | None = None
        self._episode_reward = 0.0
        self._losses: list[float] = []

    def begin_round(self) -> None:
        self._pending = None
        self._episode_reward = 0.0
        self._losses = []

    def choose(self, policy: Policy, obs: Observation) -> Choice:
        d, e = obs.distance, obs.angle_error
        state = encode_state(self.state_dim, policy, d, e, prev_distance=d)
        prior = prior_one_hot(policy, d, e)
        epsilon = self.agent.epsilon
        index = self.agent.select_action(state, prior)
        self._pending = (state, index)
        return Choice(ACTIONS[index], regional_action(policy, d, e), epsilon)

    def learn(self, policy: Policy, transition: Transition) -> LearnOutcome:
        if self._pending is None:
            raise RuntimeError("learn() called without a preceding choose()")
        state, index = self._pending
        self._pending = None
        b = transition.before
        d1, e1 = transition.distance_next, transition.angle_error_next
        # d_prev still holds the pre-action distance when s_{t+1} is encoded (SPEC 5).
        next_state = encode_state(self.state_dim, policy, d1, e1, prev_distance=b.distance)
        next_prior = prior_one_hot(policy, d1, e1)
        if self.reward_kind == "c4":
            reward = c4_reward(
                policy, transition.action, b.distance, b.angle_error, d1, e1,
                transition.on_goal_next, transition.timeout_next,
            )  # fmt: skip
        else:
            reward = progress_reward(b.distance, d1, transition.on_goal_next, transition.timeout_next)
        loss = self.agent.observe(state, index, reward, next_state, next_prior, transition.done)
        self._episode_reward += reward
        if loss is not None:
            self._losses.append(loss)
        return LearnOutcome(reward, loss)

    def round_stats(self) -> RoundStats:
        mean_loss = float(np.mean(self._losses)) if self._losses else None
        return RoundStats(self._episode_reward, self.agent.epsilon, mean_loss)

    def drain_tick_calls(self) -> list[m.LlmCallRow]:
        return []

    def state_dict(self) -> Any:
        return self.agent.state_dict()

    def load_state_dict(self, state: Any) -> None:
        self.agent.load_state_dict(state)


def learner_spec(cfg: ExperimentConfig) -> LearnerSpec:
    """The learner hyper-parameters of a configuration's factors (SPEC section 5)."""
    return LearnerSpec(
        state_dim=cfg.state_dim,
        double=cfg.controller == "double_dqn",
        beta=cfg.beta,
        gamma=cfg.gamma,
        loss=cfg.loss,
        epsilon_decay=cfg.epsilon_decay,
        backend=cfg.learner_backend,
    )
