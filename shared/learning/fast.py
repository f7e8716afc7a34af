"""The fast learner: the reference learner's math with a hand-written numpy MLP and Adam.

Same targets, loss and optimiser as `reference.py`, no autograd: for networks this small,
framework dispatch costs more than the arithmetic. All parameters live in one flat vector (with
per-layer views), so Adam and the target sync are a handful of vector operations.
Tests hold this backend to the reference one (tests/unit/test_learning.py, and over 2,000 steps
in float64 tests/integration/test_learning_equivalence.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import accumulate
from typing import Any

import numpy as np

from shared.learning.buffer import Batch
from shared.learning.network import Array, LearnerState, check_params, param_shapes
from shared.learning.spec import LearnerSpec


def dqn_target(q_next_target: Array, rewards: Array, dones: Array, gamma: float) -> Array:
    """Vanilla DQN: y = r + gamma (1 - done) max_a Q^-(s', a)."""
    bootstrap = q_next_target.max(axis=1)
    y: Array = rewards + gamma * (1.0 - dones) * bootstrap
    return y


def double_dqn_target(
    q_next_online: Array,
    q_next_target: Array,
    next_priors: Array,
    rewards: Array,
    dones: Array,
    gamma: float,
    beta: float,
) -> Array:
    """Double DQN with the LLM prior (paper section III-D).

    a* = argmax_a [Q(s', a; phi) + beta p'_a]  (selection: online network, prior-biased)
    y  = r + gamma (1 - done) Q^-(s', a*)       (evaluation: target network, no bias)
    """
    a_star = np.argmax(q_next_online + beta * next_priors, axis=1)
    bootstrap = q_next_target[np.arange(len(a_star)), a_star]
    y: Array = rewards + gamma * (1.0 - dones) * bootstrap
    return y


class Adam:
    """torch.optim.Adam's update (single-tensor path, no weight decay) on one flat vector.

    m <- m + (1 - b1)(g - m);   v <- b2 v + (1 - b2) g^2
    p <- p - (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)
    eps is added after the bias-corrected sqrt(v), exactly where torch adds it.
    """

    def __init__(
        self,
        size: int,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        dtype: type[np.floating[Any]] = np.float32,
    ) -> None:
        self.lr = lr
        self.beta1, self.beta2 = betas
        self.eps = eps
        self._f = dtype  # scalars are rounded to the vector dtype, as torch does
        self.exp_avg = np.zeros(size, dtype=dtype)
        self.exp_avg_sq = np.zeros(size, dtype=dtype)
        self.step_count = 0
        self._tmp = np.empty(size, dtype=dtype)
        self._denom = np.empty(size, dtype=dtype)

    def step(self, param: Array, grad: Array) -> None:
        """Update `param` in place from `grad` (both flat, same size and dtype)."""
        m, v, tmp, denom, f = self.exp_avg, self.exp_avg_sq, self._tmp, self._denom, self._f
        self.step_count += 1
        t = self.step_count
        np.subtract(grad, m, out=tmp)  # torch: exp_avg.lerp_(grad, 1 - beta1)
        tmp *= f(1.0 - self.beta1)
        m += tmp
        v *= f(self.beta2)  # torch: exp_avg_sq.mul_(beta2).addcmul_(grad, grad, 1 - beta2)
        np.multiply(grad, f(1.0 - self.beta2), out=tmp)
        tmp *= grad
        v += tmp
        step_size = self.lr / (1.0 - self.beta1**t)
        bias_correction2_sqrt = (1.0 - self.beta2**t) ** 0.5
        np.sqrt(v, out=denom)  # torch: (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
        denom /= f(bias_correction2_sqrt)
        denom += f(self.eps)
        np.multiply(m, f(-step_size), out=tmp)  # torch: param.addcdiv_(m, denom, -step_size)
        tmp /= denom
        param += tmp


class FastLearner:
    """Online and target MLPs with a hand-written forward, backward and Adam."""

    def __init__(self, spec: LearnerSpec, params: Sequence[Array]) -> None:
        self.spec = spec
        self._dtype: type[np.floating[Any]] = np.float32 if spec.dtype == "float32" else np.float64
        self._shapes = param_shapes(spec)
        self._offsets = list(accumulate((math.prod(s) for s in self._shapes), initial=0))
        size = self._offsets[-1]
        self._flat = np.zeros(size, dtype=self._dtype)
        self._target_flat = np.zeros(size, dtype=self._dtype)
        self._grad_flat = np.zeros(size, dtype=self._dtype)
        self._online = self._split(self._flat)  # views: writing them writes the flat vector
        self._target = self._split(self._target_flat)
        self._grads = self._split(self._grad_flat)
        self._n_layers = len(self._shapes) // 2
        self.adam = Adam(size, spec.lr, dtype=self._dtype)
        self._set(self._online, check_params(spec, params, "params"))
        self.sync_target()

    def _forward(self, params: list[Array], x: Array) -> list[Array]:
        """[x, h_1, ..., h_L, q]: the input of every layer, then the network output."""
        acts = [x]
        for i in range(self._n_layers):
            z = acts[-1] @ params[2 * i].T
            z += params[2 * i + 1]
            if i < self._n_layers - 1:
                np.maximum(z, 0.0, out=z)  # ReLU
            acts.append(z)
        return acts

    def q_values(self, state: Array) -> Array:
        h = np.asarray(state, dtype=self._dtype)
        for i in range(self._n_layers):
            h = self._online[2 * i] @ h
            h += self._online[2 * i + 1]
            if i < self._n_layers - 1:
                np.maximum(h, 0.0, out=h)
        return h

    def td_target(self, batch: Batch) -> Array:
        q_next_online = None
        if self.spec.double:
            q_next_online = self._forward(self._online, self._cast(batch.next_states))[-1]
        return self._target_from(q_next_online, batch)

    def train_step(self, batch: Batch) -> float:
        b = len(batch.actions)
        states, next_states = self._cast(batch.states), self._cast(batch.next_states)
        if self.spec.double:  # one online pass over [s; s'] serves the loss and a* selection
            acts = self._forward(self._online, np.concatenate((states, next_states)))
            y = self._target_from(acts[-1][b:], batch)
        else:
            acts = self._forward(self._online, states)
            y = self._target_from(None, batch)
        rows = np.arange(b)
        x = acts[-1][rows, batch.actions] - y  # TD residual Q(s_j, a_j) - y_j
        # eq. (loss), mean over the batch, and its gradient w.r.t. Q(s_j, a_j)
        if self.spec.loss == "smooth_l1":
            abs_x = np.abs(x)
            loss = np.mean(np.where(abs_x < 1.0, 0.5 * x * x, abs_x - 0.5))
            dx = np.clip(x, -1.0, 1.0) / self._dtype(b)
        else:
            loss = np.mean(x * x)
            dx = 2.0 * x / self._dtype(b)
        g = np.zeros((b, self.spec.n_actions), dtype=self._dtype)
        g[rows, batch.actions] = dx
        self._backward(acts, g, b)
        self.adam.step(self._flat, self._grad_flat)
        return float(loss)

    def _target_from(self, q_next_online: Array | None, batch: Batch) -> Array:
        """y without gradient; `q_next_online` is None for the vanilla (max) target."""
        q_next_target = self._forward(self._target, self._cast(batch.next_states))[-1]
        rewards, dones, gamma = self._cast(batch.rewards), self._cast(batch.dones), self.spec.gamma
        if q_next_online is None:
            return dqn_target(q_next_target, rewards, dones, gamma)
        priors = self._cast(batch.next_priors)
        return double_dqn_target(q_next_online, q_next_target, priors, rewards, dones, gamma, self.spec.beta)

    def _backward(self, acts: list[Array], g: Array, b: int) -> None:
        """Gradients from the first `b` rows into `self._grads`: dW = g^T h, db = sum_j g."""
        for i in reversed(range(self._n_layers)):
            inp = acts[i][:b]
            np.matmul(g.T, inp, out=self._grads[2 * i])
            np.sum(g, axis=0, out=self._grads[2 * i + 1])
            if i > 0:
                g = g @ self._online[2 * i]
                g *= inp > 0.0  # ReLU'(z), read off its output h = relu(z)

    def sync_target(self) -> None:
        np.copyto(self._target_flat, self._flat)

    def params(self) -> list[Array]:
        return [p.copy() for p in self._online]

    def state_dict(self) -> LearnerState:
        return LearnerState(
            online=self.params(),
            target=[p.copy() for p in self._target],
            exp_avg=[a.copy() for a in self._split(self.adam.exp_avg)],
            exp_avg_sq=[a.copy() for a in self._split(self.adam.exp_avg_sq)],
            adam_step=self.adam.step_count,
        )

    def load_state_dict(self, state: LearnerState) -> None:
        spec = self.spec
        self._set(self._online, check_params(spec, state["online"], "online"))
        self._set(self._target, check_params(spec, state["target"], "target"))
        self._set(self._split(self.adam.exp_avg), check_params(spec, state["exp_avg"], "exp_avg"))
        self._set(
            self._split(self.adam.exp_avg_sq),
            check_params(spec, state["exp_avg_sq"], "exp_avg_sq"),
        )
        self.adam.step_count = int(state["adam_step"])

    def _split(self, flat: Array) -> list[Array]:
        """Per-parameter views into a flat vector laid out like `param_shapes`."""
        bounds = zip(self._offsets[:-1], self._offsets[1:], self._shapes, strict=True)
        return [flat[lo:hi].reshape(shape) for lo, hi, shape in bounds]

    def _cast(self, a: Array) -> Array:
        return a.astype(self._dtype, copy=False)  # a no-op in float32

    @staticmethod
    def _set(views: list[Array], arrays: list[Array]) -> None:
        for view, arr in zip(views, arrays, strict=True):
            np.copyto(view, arr)
