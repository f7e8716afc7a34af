"""Hyper-parameters of the tick-level DQN learners (SPEC section 5, paper section III-D).

One frozen dataclass holds every value a learner needs; the two presets are the paper's C4
Double DQN and its C1/C2 vanilla DQN. A single-factor ablation is `dataclasses.replace(spec, ...)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

LossName = Literal["smooth_l1", "mse"]
BackendName = Literal["fast", "reference", "torch"]
DtypeName = Literal["float32", "float64"]

LOSSES: tuple[LossName, ...] = ("smooth_l1", "mse")
BACKENDS: tuple[BackendName, ...] = ("fast", "reference", "torch")
DTYPES: tuple[DtypeName, ...] = ("float32", "float64")


@dataclass(frozen=True, kw_only=True)
class LearnerSpec:
    """Everything that defines a DQN learner; both backends implement the same spec."""

    state_dim: int
    """Input width: 15 for the policy-conditioned C4 state, 5 for the C1/C2 navigation state."""

    n_actions: int = 5
    """Output width: one Q-value per action category, in the order of `policy.schema.ACTIONS`."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden ReLU layer widths; the paper uses 15 -> 64 ReLU -> 64 ReLU -> 5."""

    double: bool
    """True: Double DQN target (online network selects with the prior, target evaluates).
    False: vanilla target r + gamma (1 - done) max_a Q_target(s', a)."""

    beta: float
    """Additive prior bias beta on the one-hot LLM action, used for action selection only
    (behaviour policy and the Double DQN argmax); 0.05 in C4, 0.0 for the vanilla DQN."""

    gamma: float
    """Discount factor: 0.99 in C4, 0.95 in C1/C2."""

    loss: LossName
    """TD loss averaged over the batch: "smooth_l1" (Huber, delta 1) in C4, "mse" in C1/C2."""

    lr: float = 1e-3
    """Adam learning rate (default betas (0.9, 0.999), eps 1e-8, like torch.optim.Adam)."""

    batch_size: int = 32
    """Mini-batch size, sampled uniformly with replacement from the replay buffer."""

    buffer_capacity: int = 5000
    """Replay ring-buffer capacity; the oldest transition is overwritten first."""

    learning_starts: int = 32
    """Updates begin once the replay buffer holds at least this many transitions."""

    target_sync_every: int = 100
    """Copy the online weights into the target network after every this many updates."""

    epsilon_start: float = 1.0
    """Initial exploration probability epsilon_0."""

    epsilon_min: float = 0.05
    """Exploration floor: epsilon <- max(epsilon_min, epsilon_decay * epsilon)."""

    epsilon_decay: float
    """Multiplicative epsilon decay after each update: 0.997 in C4, 0.9995 in C1/C2."""

    backend: BackendName = "fast"
    """Implementation: "fast" (hand-written numpy MLP and Adam), "reference" (torch autograd) or
    "torch" (hand-written forward, backward and Adam in torch ops; the reference's updates bit for
    bit). All compute the same math; the equivalence tests hold them to each other."""

    dtype: DtypeName = "float32"
    """Arithmetic precision of the networks and Adam. float32 is the production setting.
    float64 exists for the backend-equivalence tests: in float32 the two backends' different
    (correct) roundings eventually put some ReLU pre-activation on opposite sides of zero, and
    Adam's normalised steps then amplify that into visibly different weights within ~1000
    updates; in float64 that takes astronomically long, so the math itself can be compared."""

    def __post_init__(self) -> None:
        _require_int(self.state_dim, "state_dim", minimum=1)
        _require_int(self.n_actions, "n_actions", minimum=1)
        if not isinstance(self.hidden, tuple) or not self.hidden:
            raise ValueError(f"hidden must be a non-empty tuple of widths, got {self.hidden!r}")
        for width in self.hidden:
            _require_int(width, "hidden width", minimum=1)
        if not isinstance(self.double, bool):
            raise ValueError(f"double must be a bool, got {self.double!r}")
        _require_float(self.beta, "beta", lo=0.0, hi=math.inf)
        _require_float(self.gamma, "gamma", lo=0.0, hi=1.0)
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        _require_float(self.lr, "lr", lo=0.0, hi=math.inf, lo_open=True)
        _require_int(self.batch_size, "batch_size", minimum=1)
        _require_int(self.buffer_capacity, "buffer_capacity", minimum=1)
        _require_int(self.learning_starts, "learning_starts", minimum=1)
        if self.learning_starts > self.buffer_capacity:
            raise ValueError(
                f"learning_starts ({self.learning_starts}) exceeds buffer_capacity "
                f"({self.buffer_capacity}): the learner would never update"
            )
        _require_int(self.target_sync_every, "target_sync_every", minimum=1)
        _require_float(self.epsilon_start, "epsilon_start", lo=0.0, hi=1.0)
        _require_float(self.epsilon_min, "epsilon_min", lo=0.0, hi=1.0)
        if self.epsilon_min > self.epsilon_start:
            raise ValueError(f"epsilon_min ({self.epsilon_min}) exceeds epsilon_start ({self.epsilon_start})")
        _require_float(self.epsilon_decay, "epsilon_decay", lo=0.0, hi=1.0, lo_open=True)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")


def double_dqn_spec(backend: BackendName = "fast") -> LearnerSpec:
    """C4: 15-D policy-conditioned state, Double DQN with prior bias 0.05 (paper section III-D)."""
    return LearnerSpec(
        state_dim=15,
        double=True,
        beta=0.05,
        gamma=0.99,
        loss="smooth_l1",
        epsilon_decay=0.997,
        backend=backend,
    )


def vanilla_dqn_spec(backend: BackendName = "fast") -> LearnerSpec:
    """C1/C2: 5-D navigation state, vanilla DQN, MSE, gamma 0.95, decay 0.9995 (section IV-B)."""
    return LearnerSpec(
        state_dim=5,
        double=False,
        beta=0.0,
        gamma=0.95,
        loss="mse",
        epsilon_decay=0.9995,
        backend=backend,
    )


def _require_int(value: object, name: str, *, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def _require_float(value: object, name: str, *, lo: float, hi: float, lo_open: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if value < lo or value > hi or (lo_open and value == lo):
        bracket = "(" if lo_open else "["
        raise ValueError(f"{name} must lie in {bracket}{lo}, {hi}], got {value!r}")
