"""What every tick-level controller is and returns: the Controller protocol and its value types.

The rule, DQN and tick-LLM controllers all implement `Controller`; this module imports none of
them, so each controller module (and the factory that picks one) imports only this.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from contracts import messages as m
from shared.policy.schema import Action, Policy
from shared.world.rollout import Observation, Transition


@dataclass(frozen=True)
class Choice:
    """The action to execute, the LLM's regional recommendation, and the epsilon used."""

    action: Action
    llm_action: Action
    epsilon: float | None


@dataclass(frozen=True)
class LearnOutcome:
    """What learning from one transition produced: the reward and the loss (None without a learner,
    and the loss also None while the learner is warming up)."""

    reward: float | None
    loss: float | None


@dataclass(frozen=True)
class RoundStats:
    """DQN round feedback for the board and records.csv; None without a learner."""

    episode_reward: float | None
    epsilon: float | None
    mean_loss: float | None


class Controller(Protocol):
    """Picks a robot's tick actions and learns from the executed transitions."""

    @property
    def blocking(self) -> bool:
        """True when choose() may block on I/O (a tick-level LLM call): a service runs it off its
        event loop."""
        ...

    def begin_round(self) -> None: ...
    def choose(self, policy: Policy, obs: Observation) -> Choice: ...
    def learn(self, policy: Policy, transition: Transition) -> LearnOutcome: ...
    def round_stats(self) -> RoundStats: ...
    def drain_tick_calls(self) -> list[m.LlmCallRow]:
        """The rows (with their transcripts) of the tick-level LLM calls made since the
        last drain; always [] for controllers that make none."""
        ...

    def state_dict(self) -> Any: ...
    def load_state_dict(self, state: Any) -> None: ...
