"""Replay ring buffer of the DQN learners (paper section III-D: capacity 5000, batch 32).

Transitions live in packed, preallocated float32 arrays (actions int64). Besides the usual
(s, a, r, s', done) each row keeps p', the one-hot LLM regional action at s', because the
Double DQN target selects a* = argmax_a Q(s', a) + beta p'_a.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

F32 = NDArray[np.float32]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class Batch:
    """A sampled mini-batch; row j is one stored transition."""

    states: F32
    """(B, state_dim) states s_j."""
    actions: I64
    """(B,) executed action indices a_j."""
    rewards: F32
    """(B,) rewards r_j."""
    next_states: F32
    """(B, state_dim) next states s'_j."""
    next_priors: F32
    """(B, n_actions) one-hot LLM regional action p'_j at s'_j."""
    dones: F32
    """(B,) 1.0 for a terminal transition (eta_j = 1), else 0.0."""


class ReplayState(TypedDict):
    """Checkpoint of a ReplayBuffer: plain numpy arrays and ints."""

    states: F32
    actions: I64
    rewards: F32
    next_states: F32
    next_priors: F32
    dones: F32
    size: int
    pos: int


class ReplayBuffer:
    """Fixed-capacity FIFO ring of transitions, sampled uniformly with replacement."""

    def __init__(self, capacity: int, state_dim: int, n_actions: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.state_dim = state_dim
        self.n_actions = n_actions
        self._states = np.zeros((capacity, state_dim), dtype=np.float32)
        self._actions = np.zeros(capacity, dtype=np.int64)
        self._rewards = np.zeros(capacity, dtype=np.float32)
        self._next_states = np.zeros((capacity, state_dim), dtype=np.float32)
        self._next_priors = np.zeros((capacity, n_actions), dtype=np.float32)
        self._dones = np.zeros(capacity, dtype=np.float32)
        self._size = 0
        self._pos = 0

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        state: ArrayLike,
        action: int,
        reward: float,
        next_state: ArrayLike,
        next_prior: ArrayLike,
        done: bool,
    ) -> None:
        """Store one transition, overwriting the oldest one once the ring is full."""
        i = self._pos
        self._states[i] = state
        self._actions[i] = action
        self._rewards[i] = reward
        self._next_states[i] = next_state
        self._next_priors[i] = next_prior
        self._dones[i] = 1.0 if done else 0.0
        self._pos = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> Batch:
        """Uniform indices with replacement, drawn like SB3's `ReplayBuffer.sample`."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self._size, size=batch_size)
        return Batch(
            states=self._states[idx],
            actions=self._actions[idx],
            rewards=self._rewards[idx],
            next_states=self._next_states[idx],
            next_priors=self._next_priors[idx],
            dones=self._dones[idx],
        )

    def state_dict(self) -> ReplayState:
        """A snapshot (copies) of the ring; later additions do not change it."""
        return ReplayState(
            states=self._states.copy(),
            actions=self._actions.copy(),
            rewards=self._rewards.copy(),
            next_states=self._next_states.copy(),
            next_priors=self._next_priors.copy(),
            dones=self._dones.copy(),
            size=self._size,
            pos=self._pos,
        )

    def load_state_dict(self, state: ReplayState) -> None:
        """Restore a snapshot taken from a buffer of the same capacity and widths."""
        for name, target in (
            ("states", self._states),
            ("actions", self._actions),
            ("rewards", self._rewards),
            ("next_states", self._next_states),
            ("next_priors", self._next_priors),
            ("dones", self._dones),
        ):
            source = np.asarray(state[name])  # type: ignore[literal-required]
            if source.shape != target.shape:
                raise ValueError(f"replay {name}: shape {source.shape} != {target.shape}")
            np.copyto(target, source)
        size, pos = int(state["size"]), int(state["pos"])
        if not (0 <= size <= self.capacity and 0 <= pos < self.capacity):
            raise ValueError(f"replay size/pos out of range: {size}, {pos}")
        self._size, self._pos = size, pos
