"""The Q-network's parameter layout and the interface both learner backends implement.

Paper eq. (network): R^15 -> 64 ReLU -> 64 ReLU -> R^5 (R^5 input for the vanilla DQN).
Parameters are a flat list [W_1, b_1, W_2, b_2, W_3, b_3] with W stored (out, in) like
torch's nn.Linear, so the list is also `list(nn.Sequential(...).parameters())` order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from typing import Any, Protocol, TypedDict

import numpy as np
from numpy.typing import NDArray

from shared.learning.buffer import Batch
from shared.learning.spec import LearnerSpec

F32 = NDArray[np.float32]
Array = NDArray[np.floating[Any]]
"""A learner-side array: float32, or float64 when `LearnerSpec.dtype` says so."""


def layer_sizes(spec: LearnerSpec) -> list[tuple[int, int]]:
    """(fan_in, fan_out) per linear layer: state_dim -> hidden... -> n_actions."""
    widths = [spec.state_dim, *spec.hidden, spec.n_actions]
    return list(pairwise(widths))


def param_shapes(spec: LearnerSpec) -> list[tuple[int, ...]]:
    """Shapes of [W_1, b_1, W_2, b_2, ...], W as (out, in)."""
    shapes: list[tuple[int, ...]] = []
    for fan_in, fan_out in layer_sizes(spec):
        shapes += [(fan_out, fan_in), (fan_out,)]
    return shapes


def init_params(spec: LearnerSpec, rng: np.random.Generator) -> list[F32]:
    """torch nn.Linear's default initialisation, drawn from `rng` so both backends agree.

    nn.Linear uses kaiming_uniform_(a=sqrt(5)) for W, i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)),
    and the same bound for b. Draw order: W_1, b_1, W_2, b_2, ...
    """
    params: list[F32] = []
    for fan_in, fan_out in layer_sizes(spec):
        bound = 1.0 / math.sqrt(fan_in)
        params.append(rng.uniform(-bound, bound, size=(fan_out, fan_in)).astype(np.float32))
        params.append(rng.uniform(-bound, bound, size=fan_out).astype(np.float32))
    return params


class LearnerState(TypedDict):
    """Checkpoint of a learner, identical for both backends (so they can load each other's)."""

    online: list[Array]
    """Online network parameters, `param_shapes` order."""
    target: list[Array]
    """Target network parameters."""
    exp_avg: list[Array]
    """Adam first moments m, one per parameter (zeros before the first step)."""
    exp_avg_sq: list[Array]
    """Adam second moments v."""
    adam_step: int
    """Number of Adam steps taken (drives the bias corrections)."""


class Learner(Protocol):
    """Online + target Q-networks and their optimiser; what `DqnAgent` drives."""

    def q_values(self, state: Array) -> Array:
        """Q(s, .) of the online network for one state, shape (n_actions,)."""
        ...

    def td_target(self, batch: Batch) -> Array:
        """The TD target y_j of every row (no gradient), shape (B,)."""
        ...

    def train_step(self, batch: Batch) -> float:
        """One Adam update on the batch; returns the loss before the update."""
        ...

    def sync_target(self) -> None:
        """phi^- <- phi."""
        ...

    def params(self) -> list[Array]:
        """Copies of the online parameters."""
        ...

    def state_dict(self) -> LearnerState: ...

    def load_state_dict(self, state: LearnerState) -> None: ...


def check_params(spec: LearnerSpec, params: Sequence[Array], what: str) -> list[Array]:
    """Validate shapes and return copies in the spec's dtype."""
    shapes = param_shapes(spec)
    if len(params) != len(shapes):
        raise ValueError(f"{what}: expected {len(shapes)} arrays, got {len(params)}")
    out: list[Array] = []
    for i, (p, shape) in enumerate(zip(params, shapes, strict=True)):
        arr = np.array(p, dtype=spec.dtype, copy=True)
        if arr.shape != shape:
            raise ValueError(f"{what}[{i}]: shape {arr.shape} != {shape}")
        out.append(arr)
    return out
