"""The torch learner: the reference learner's exact arithmetic, without autograd or nn.Module.

`reference.py` builds an autograd graph, runs `loss.backward()` and `torch.optim.Adam` on
every step; for a 15 -> 64 -> 64 -> 5 network that framework bookkeeping costs far more than
the arithmetic. This backend issues the same torch kernels the reference ends up calling, on
preallocated tensors, with the backward written out:

  forward    h_i = relu(addmm(b_i, h_{i-1}, W_i^T))        (what nn.Linear + nn.ReLU run)
  loss grad  dL/dQ(s_j, a_j) = clip(x_j, -1, 1) / B (smooth L1) or 2 x_j / B (MSE)
  backward   dW_i = g^T h_{i-1}, db_i = sum_j g_j, g <- (g W_i) * 1[h_{i-1} > 0]
  Adam       torch.optim.Adam's single-tensor update, on one flat parameter vector

Because every kernel, operand layout and operation order is the reference's, the updates are
the reference's bit for bit in float32 and float64 (tests/unit/test_learning_torch.py), so a
run is interchangeable with a reference run, and checkpoints move freely between all backends.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import accumulate

import numpy as np
import torch

from shared.learning.buffer import Batch
from shared.learning.network import Array, LearnerState, check_params, param_shapes
from shared.learning.spec import LearnerSpec

torch.set_num_threads(1)  # two shared cores; tiny matrices gain nothing from threads

_TORCH_DTYPES = {"float32": torch.float32, "float64": torch.float64}


class _Buffers:
    """Preallocated tensors for one batch size `b`, with numpy views of the input ones.

    The online network runs once over [s; s'] (rows :b and b:), so its activations are 2b rows;
    the backward reads their first b rows. Row j of an addmm does not depend on the other rows
    (checked bit for bit against the reference's separate passes by the equivalence tests).
    """

    def __init__(self, spec: LearnerSpec, b: int, dtype: torch.dtype) -> None:
        widths = [*spec.hidden, spec.n_actions]
        d, n = spec.state_dim, spec.n_actions
        self.both = torch.zeros((2 * b, d), dtype=dtype)  # [s; s']
        self.states, self.next_states = self.both[:b], self.both[b:]
        self.next_priors = torch.zeros((b, n), dtype=dtype)
        self.rewards = torch.zeros(b, dtype=dtype)
        self.discount = torch.zeros(b, dtype=dtype)  # gamma (1 - done)
        self.actions = torch.zeros((b, 1), dtype=torch.int64)
        self.taken = torch.zeros((b, n), dtype=torch.bool)  # one-hot of a_j
        self.np_both = self.both.numpy()
        self.np_next_priors = self.next_priors.numpy()
        self.np_rewards = self.rewards.numpy()
        self.np_discount = self.discount.numpy()
        self.np_actions = self.actions.numpy()[:, 0]
        self.np_taken = self.taken.numpy()
        self.rows = np.arange(b)
        # online activations over [s; s'], their s rows (kept for the backward) and s' rows
        self.acts2 = [torch.zeros((2 * b, w), dtype=dtype) for w in widths]
        self.acts = [a[:b] for a in self.acts2]
        self.next_online = self.acts2[-1][b:]
        self.next_target = [torch.zeros((b, w), dtype=dtype) for w in widths]
        # target and loss
        self.scores = torch.zeros((b, n), dtype=dtype)
        self.a_star = torch.zeros((b, 1), dtype=torch.int64)
        self.bootstrap2 = torch.zeros((b, 1), dtype=dtype)
        self.bootstrap = self.bootstrap2[:, 0]
        self.y = torch.zeros(b, dtype=dtype)
        self.q_sa2 = torch.zeros((b, 1), dtype=dtype)
        self.q_sa = self.q_sa2[:, 0]
        self.residual = torch.zeros(b, dtype=dtype)
        self.dx = torch.zeros((b, 1), dtype=dtype)
        self.dx1 = self.dx[:, 0]
        self.norm = torch.tensor(1.0 / b, dtype=dtype)  # the mean's 1/B, and MSE's 2/B
        self.norm2 = torch.tensor(2.0 / b, dtype=dtype)
        # backward: dL/d(output of layer i), one per layer, and their transposes
        self.grads = [torch.zeros((b, w), dtype=dtype) for w in widths]
        self.grads_t = [g.t() for g in self.grads]
        self.inputs = [self.states, *self.acts[:-1]]  # input of layer i (s rows)


class TorchLearner:
    """Online and target MLPs as flat torch vectors, with a hand-written backward and Adam."""

    def __init__(self, spec: LearnerSpec, params: Sequence[Array]) -> None:
        self.spec = spec
        self._dtype = _TORCH_DTYPES[spec.dtype]
        self._shapes = param_shapes(spec)
        self._offsets = list(accumulate((math.prod(s) for s in self._shapes), initial=0))
        size = self._offsets[-1]
        self._n_layers = len(self._shapes) // 2
        self._flat = torch.zeros(size, dtype=self._dtype)
        self._target_flat = torch.zeros(size, dtype=self._dtype)
        self._grad_flat = torch.zeros(size, dtype=self._dtype)
        self._exp_avg = torch.zeros(size, dtype=self._dtype)
        self._exp_avg_sq = torch.zeros(size, dtype=self._dtype)
        self._denom = torch.zeros(size, dtype=self._dtype)
        self._online = self._split(self._flat)  # views: writing them writes the flat vector
        self._target = self._split(self._target_flat)
        self._grads = self._split(self._grad_flat)
        # W^T as the (in, out) transposed views nn.Linear hands to addmm
        self._online_wt = [self._online[2 * i].t() for i in range(self._n_layers)]
        self._target_wt = [self._target[2 * i].t() for i in range(self._n_layers)]
        self.adam_step = 0
        self.lr = spec.lr
        self.beta1, self.beta2, self.eps = 0.9, 0.999, 1e-8  # torch.optim.Adam's defaults
        # Python scalars cost a tensor allocation per op; 0-dim tensors of the same value do not
        self._beta = self._scalar(spec.beta)
        self._beta2_t = self._scalar(self.beta2)
        self._eps_t = self._scalar(self.eps)
        self._bc2_sqrt = self._scalar(1.0)
        self._zero = self._scalar(0.0)
        self._buffers: dict[int, _Buffers] = {}
        widths = [*spec.hidden, spec.n_actions]
        self._one_state = torch.zeros((1, spec.state_dim), dtype=self._dtype)
        self._np_one_state = self._one_state.numpy()[0]
        self._one_acts = [torch.zeros((1, w), dtype=self._dtype) for w in widths]
        self._np_one_q = self._one_acts[-1].numpy()[0]
        self._set(self._online, check_params(spec, params, "params"))
        self.sync_target()

    def _scalar(self, value: float) -> torch.Tensor:
        return torch.tensor(value, dtype=self._dtype)

    # ------------------------------------------------------------------ forward

    def _forward(
        self,
        weights_t: list[torch.Tensor],
        params: list[torch.Tensor],
        x: torch.Tensor,
        out: list[torch.Tensor],
    ) -> torch.Tensor:
        """nn.Sequential(Linear, ReLU, ..., Linear) into the preallocated `out` (one per layer)."""
        h = x
        last = self._n_layers - 1
        for i in range(self._n_layers):
            h = torch.addmm(params[2 * i + 1], h, weights_t[i], out=out[i])  # F.linear's kernel
            if i < last:
                h.relu_()
        return h

    def q_values(self, state: Array) -> Array:
        np.copyto(self._np_one_state, state)
        self._forward(self._online_wt, self._online, self._one_state, self._one_acts)
        q: Array = self._np_one_q.copy()
        return q

    def _load(self, batch: Batch) -> _Buffers:
        """Copy the sampled batch into the preallocated tensors (numpy views of their memory)."""
        b = len(batch.actions)
        buf = self._buffers.get(b)
        if buf is None:
            buf = self._buffers[b] = _Buffers(self.spec, b, self._dtype)
        np.copyto(buf.np_both[:b], batch.states)
        np.copyto(buf.np_both[b:], batch.next_states)
        np.copyto(buf.np_rewards, batch.rewards)
        # gamma (1 - done), elementwise in the learner dtype like reference.py's torch ops
        np.subtract(1.0, batch.dones, out=buf.np_discount)
        buf.np_discount *= buf.np_discount.dtype.type(self.spec.gamma)
        np.copyto(buf.np_actions, batch.actions)
        if self.spec.double:
            np.copyto(buf.np_next_priors, batch.next_priors)
        return buf

    def _target_into(self, buf: _Buffers, online_done: bool) -> torch.Tensor:
        """y into buf.y (no gradient), as reference.py's `_target` computes it.

        `online_done`: buf.acts2 already holds the online pass over [s; s'].
        """
        q_next_target = self._forward(self._target_wt, self._target, buf.next_states, buf.next_target)
        if self.spec.double:
            if not online_done:
                self._forward(self._online_wt, self._online, buf.both, buf.acts2)
            # eq. (Double DQN selection): a* = argmax_a Q(s', a; phi) + beta p'_a
            torch.mul(buf.next_priors, self._beta, out=buf.scores)
            torch.add(buf.next_online, buf.scores, out=buf.scores)
            torch.argmax(buf.scores, dim=1, keepdim=True, out=buf.a_star)
            # eq. (Double DQN target): the target network evaluates a*, no bias added
            torch.gather(q_next_target, 1, buf.a_star, out=buf.bootstrap2)
        else:
            torch.amax(q_next_target, dim=1, out=buf.bootstrap)
        # y = r + (gamma (1 - done)) bootstrap, in the reference's operation order
        torch.mul(buf.discount, buf.bootstrap, out=buf.y)
        buf.y.add_(buf.rewards)
        return buf.y

    @torch.no_grad()
    def td_target(self, batch: Batch) -> Array:
        out: Array = self._target_into(self._load(batch), online_done=False).numpy().copy()
        return out

    # ----------------------------------------------------------------- training

    @torch.no_grad()
    def train_step(self, batch: Batch) -> float:
        buf = self._load(batch)
        buf.np_taken.fill(False)
        buf.np_taken[buf.rows, buf.np_actions] = True
        if self.spec.double:  # one online pass over [s; s'] serves the loss and a* selection
            self._forward(self._online_wt, self._online, buf.both, buf.acts2)
        else:
            self._forward(self._online_wt, self._online, buf.states, buf.acts)
        y = self._target_into(buf, online_done=True)
        torch.gather(buf.acts[-1], 1, buf.actions, out=buf.q_sa2)
        q_sa = buf.q_sa
        # eq. (loss): mean over the batch of l_H(Q(s_j, a_j) - y_j), or of the squared residual
        if self.spec.loss == "smooth_l1":
            # F.smooth_l1_loss(q_sa, y) without its Python wrapper; the binding takes the
            # reduction as an int (1 = mean) although the stub says str
            loss = torch._C._nn.smooth_l1_loss(q_sa, y, 1, 1.0)  # type: ignore[arg-type]
        else:
            loss = torch._C._nn.mse_loss(q_sa, y, 1)  # type: ignore[arg-type]  # F.mse_loss, mean
        # dL/dQ(s_j, a_j), as torch's smooth_l1 / mse backward kernels compute it (norm = 1/B)
        torch.sub(q_sa, y, out=buf.residual)
        if self.spec.loss == "smooth_l1":
            torch.clamp(buf.residual, -1.0, 1.0, out=buf.dx1)
            buf.dx.mul_(buf.norm)
        else:
            torch.mul(buf.residual, buf.norm2, out=buf.dx1)
        torch.where(buf.taken, buf.dx, self._zero, out=buf.grads[-1])  # gather's backward
        self._backward(buf)
        self._adam()
        return float(loss.item())

    def _backward(self, buf: _Buffers) -> None:
        """Gradients into the flat gradient vector, with the kernels autograd runs for addmm/relu."""
        for i in reversed(range(self._n_layers)):
            inp = buf.inputs[i]
            torch.mm(buf.grads_t[i], inp, out=self._grads[2 * i])  # dW_i = g^T h_{i-1}
            torch.sum(buf.grads[i], dim=0, out=self._grads[2 * i + 1])  # db_i = sum_j g_j
            if i > 0:
                g_in = buf.grads[i - 1]
                torch.mm(buf.grads[i], self._online[2 * i], out=g_in)  # dL/dh_{i-1} = g W_i
                # ReLU': zero where the output h_{i-1} = relu(z) is zero
                torch.ops.aten.threshold_backward.grad_input(g_in, inp, 0.0, grad_input=g_in)

    def _adam(self) -> None:
        """torch.optim.Adam's single-tensor step (no weight decay, no amsgrad), flat."""
        self.adam_step += 1
        t = float(self.adam_step)  # torch keeps the step in a float tensor
        m, v, grad, denom = self._exp_avg, self._exp_avg_sq, self._grad_flat, self._denom
        m.lerp_(grad, 1 - self.beta1)
        v.mul_(self._beta2_t).addcmul_(grad, grad, value=1 - self.beta2)
        step_size = self.lr / (1 - self.beta1**t)
        self._bc2_sqrt.fill_((1 - self.beta2**t) ** 0.5)
        torch.sqrt(v, out=denom)
        denom.div_(self._bc2_sqrt).add_(self._eps_t)
        self._flat.addcdiv_(m, denom, value=-step_size)

    def sync_target(self) -> None:
        self._target_flat.copy_(self._flat)

    # -------------------------------------------------------------- checkpoints

    def params(self) -> list[Array]:
        return [p.numpy().copy() for p in self._online]

    def state_dict(self) -> LearnerState:
        return LearnerState(
            online=self.params(),
            target=[p.numpy().copy() for p in self._target],
            exp_avg=[a.numpy().copy() for a in self._split(self._exp_avg)],
            exp_avg_sq=[a.numpy().copy() for a in self._split(self._exp_avg_sq)],
            adam_step=self.adam_step,
        )

    def load_state_dict(self, state: LearnerState) -> None:
        spec = self.spec
        online = check_params(spec, state["online"], "online")
        target = check_params(spec, state["target"], "target")
        exp_avg = check_params(spec, state["exp_avg"], "exp_avg")
        exp_avg_sq = check_params(spec, state["exp_avg_sq"], "exp_avg_sq")
        adam_step = int(state["adam_step"])
        if adam_step < 0:
            raise ValueError(f"adam_step must be >= 0, got {adam_step}")
        self._set(self._online, online)
        self._set(self._target, target)
        self._set(self._split(self._exp_avg), exp_avg)
        self._set(self._split(self._exp_avg_sq), exp_avg_sq)
        self.adam_step = adam_step

    def _split(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Per-parameter views into a flat vector laid out like `param_shapes`."""
        bounds = zip(self._offsets[:-1], self._offsets[1:], self._shapes, strict=True)
        return [flat[lo:hi].view(shape) for lo, hi, shape in bounds]

    @staticmethod
    def _set(views: list[torch.Tensor], arrays: list[Array]) -> None:
        for view, arr in zip(views, arrays, strict=True):
            view.copy_(torch.from_numpy(np.ascontiguousarray(arr)))
