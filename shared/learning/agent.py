"""The tick-level DQN agent of one robot (paper section III-D, SPEC section 5).

`DqnAgent` owns one numpy Generator for everything stochastic (epsilon draws, uniform random
actions, batch sampling), the replay buffer, a learner backend, epsilon and the update counter.
Its `state_dict` captures all of it, so a restored agent continues byte-identically.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, TypedDict

import numpy as np
from numpy.typing import ArrayLike

from shared.learning.buffer import ReplayBuffer, ReplayState
from shared.learning.fast import FastLearner
from shared.learning.network import Array, Learner, LearnerState, init_params
from shared.learning.spec import LearnerSpec


class AgentState(TypedDict):
    """Checkpoint of a DqnAgent: plain numpy arrays, ints, floats and dicts."""

    spec: dict[str, Any]
    """The spec as a dict (`dataclasses.asdict`), checked on load; the backend may differ."""
    learner: LearnerState
    replay: ReplayState
    epsilon: float
    updates: int
    rng_state: dict[str, Any]
    """`Generator.bit_generator.state` of the agent's generator."""


class DqnAgent:
    """Epsilon-greedy action selection with the prior bias, replay, and one update per step."""

    def __init__(self, spec: LearnerSpec, seed_or_rng: int | np.random.Generator) -> None:
        self.spec = spec
        if isinstance(seed_or_rng, np.random.Generator):
            self.rng = seed_or_rng
        else:
            self.rng = np.random.default_rng(seed_or_rng)
        # Both backends draw the same initial weights from the same generator.
        params = init_params(spec, self.rng)
        self.learner: Learner
        if spec.backend == "fast":
            self.learner = FastLearner(spec, params)
        elif spec.backend == "torch":
            from shared.learning.torch_fast import TorchLearner  # torch only when asked for

            self.learner = TorchLearner(spec, params)
        else:
            from shared.learning.reference import ReferenceLearner  # torch only when asked for

            self.learner = ReferenceLearner(spec, params)
        self.replay = ReplayBuffer(spec.buffer_capacity, spec.state_dim, spec.n_actions)
        self._epsilon = spec.epsilon_start
        self._updates = 0

    @property
    def epsilon(self) -> float:
        """The exploration probability the next `select_action` uses."""
        return self._epsilon

    @property
    def updates(self) -> int:
        """Number of mini-batch updates so far."""
        return self._updates

    def q_values(self, state: ArrayLike) -> Array:
        """Online Q(s, .) without the prior bias."""
        return self.learner.q_values(np.asarray(state, dtype=np.float32))

    def params(self) -> list[Array]:
        """Copies of the online network parameters."""
        return self.learner.params()

    def select_action(self, state: ArrayLike, prior: ArrayLike) -> int:
        """eq. (behaviour policy): uniform with prob. epsilon, else argmax_a Q(s, a) + beta p_a.

        One `rng.random()` per call, plus one `rng.integers` when exploring; ties go to the
        lowest action index.
        """
        if self.rng.random() < self._epsilon:
            return int(self.rng.integers(self.spec.n_actions))
        q = self.q_values(state)
        if self.spec.beta != 0.0:
            q = q + self.spec.beta * np.asarray(prior, dtype=q.dtype)
        return int(np.argmax(q))

    def observe(
        self,
        state: ArrayLike,
        action: int,
        reward: float,
        next_state: ArrayLike,
        next_prior: ArrayLike,
        done: bool,
    ) -> float | None:
        """Store the transition, then one update once the buffer holds learning_starts of them.

        Returns the update's loss, or None when no update ran. After each update epsilon
        decays (eq. epsilon schedule) and the target syncs every target_sync_every updates.
        """
        self.replay.add(state, action, reward, next_state, next_prior, done)
        if len(self.replay) < self.spec.learning_starts:
            return None
        batch = self.replay.sample(self.rng, self.spec.batch_size)
        loss = self.learner.train_step(batch)
        # eq. (epsilon schedule): epsilon <- max(0.05, 0.997 epsilon) after each update
        self._epsilon = max(self.spec.epsilon_min, self.spec.epsilon_decay * self._epsilon)
        self._updates += 1
        if self._updates % self.spec.target_sync_every == 0:
            self.learner.sync_target()
        return loss

    def state_dict(self) -> AgentState:
        """A deep snapshot: later steps of this agent do not change it."""
        return AgentState(
            spec=_spec_dict(self.spec),
            learner=self.learner.state_dict(),
            replay=self.replay.state_dict(),
            epsilon=self._epsilon,
            updates=self._updates,
            rng_state=copy.deepcopy(dict(self.rng.bit_generator.state)),
        )

    def load_state_dict(self, state: AgentState) -> None:
        """Restore a snapshot taken from an agent with the same spec (any backend)."""
        ours, theirs = _spec_dict(self.spec), dict(state["spec"])
        ours.pop("backend")
        theirs.pop("backend", None)
        theirs["hidden"] = tuple(theirs.get("hidden", ()))  # a serialiser may make it a list
        if ours != theirs:
            raise ValueError(f"checkpoint spec {theirs} does not match agent spec {ours}")
        self.learner.load_state_dict(state["learner"])
        self.replay.load_state_dict(state["replay"])
        self._epsilon = float(state["epsilon"])
        self._updates = int(state["updates"])
        self.rng.bit_generator.state = copy.deepcopy(state["rng_state"])


def _spec_dict(spec: LearnerSpec) -> dict[str, Any]:
    return dataclasses.asdict(spec)
