"""The reference learner: torch nn.Sequential, autograd and torch.optim.Adam, written plainly.

It is the yardstick the fast backend is tested against; read this file to check the math.
Targets (paper section III-D), computed without gradient:
  vanilla:    y = r + gamma (1 - done) max_a Q^-(s', a)
  Double DQN: a* = argmax_a [Q(s', a) + beta p'_a];  y = r + gamma (1 - done) Q^-(s', a*)
The prior bias only selects a*; it is never added to the target value.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike
from torch import nn

from shared.learning.buffer import Batch
from shared.learning.network import Array, LearnerState, check_params, layer_sizes
from shared.learning.spec import LearnerSpec

torch.set_num_threads(1)  # two shared cores; tiny matrices gain nothing from threads

_TORCH_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def build_q_network(spec: LearnerSpec, params: Sequence[Array]) -> nn.Sequential:
    """state_dim -> 64 ReLU -> 64 ReLU -> n_actions, weights copied from `params`."""
    layers: list[nn.Module] = []
    for fan_in, fan_out in layer_sizes(spec):
        layers += [nn.Linear(fan_in, fan_out, dtype=_TORCH_DTYPES[spec.dtype]), nn.ReLU()]
    net = nn.Sequential(*layers[:-1])  # no ReLU after the output layer
    _copy_into(net, params)
    return net


class ReferenceLearner:
    """Online and target networks with Adam, stepped by autograd."""

    def __init__(self, spec: LearnerSpec, params: Sequence[Array]) -> None:
        self.spec = spec
        self._dtype = _TORCH_DTYPES[spec.dtype]
        self.online = build_q_network(spec, check_params(spec, params, "params"))
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=spec.lr)

    @torch.no_grad()
    def q_values(self, state: Array) -> Array:
        q = self.online(self._tensor(state).reshape(1, -1))
        out: Array = q[0].numpy().copy()
        return out

    @torch.no_grad()
    def _target(self, batch: Batch) -> torch.Tensor:
        rewards, dones = self._tensor(batch.rewards), self._tensor(batch.dones)
        next_states = self._tensor(batch.next_states)
        q_next_target = self.target(next_states)
        if self.spec.double:
            # eq. (Double DQN selection): a* = argmax_a Q(s', a; phi) + beta p'_a
            scores = self.online(next_states) + self.spec.beta * self._tensor(batch.next_priors)
            a_star = scores.argmax(dim=1, keepdim=True)
            # eq. (Double DQN target): the target network evaluates a*, no bias added
            bootstrap = q_next_target.gather(1, a_star).squeeze(1)
        else:
            bootstrap = q_next_target.max(dim=1).values
        y: torch.Tensor = rewards + self.spec.gamma * (1.0 - dones) * bootstrap
        return y

    def td_target(self, batch: Batch) -> Array:
        return self._target(batch).numpy().copy()

    def train_step(self, batch: Batch) -> float:
        y = self._target(batch)
        q = self.online(self._tensor(batch.states))
        q_sa = q.gather(1, torch.as_tensor(batch.actions).unsqueeze(1)).squeeze(1)
        # eq. (loss): mean over the batch of l_H(Q(s_j, a_j) - y_j), or of the squared residual
        loss_fn = F.smooth_l1_loss if self.spec.loss == "smooth_l1" else F.mse_loss
        loss = loss_fn(q_sa, y)
        self.optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        self.optimizer.step()
        return float(loss.item())

    def sync_target(self) -> None:
        self.target.load_state_dict(self.online.state_dict())

    def params(self) -> list[Array]:
        return [p.detach().numpy().copy() for p in self.online.parameters()]

    def state_dict(self) -> LearnerState:
        exp_avg: list[Array] = []
        exp_avg_sq: list[Array] = []
        adam_step = 0
        for p in self.online.parameters():
            st = self.optimizer.state.get(p, {})
            if st:
                exp_avg.append(st["exp_avg"].numpy().copy())
                exp_avg_sq.append(st["exp_avg_sq"].numpy().copy())
                adam_step = int(st["step"].item())
            else:
                exp_avg.append(torch.zeros_like(p).numpy())
                exp_avg_sq.append(torch.zeros_like(p).numpy())
        return LearnerState(
            online=self.params(),
            target=[p.detach().numpy().copy() for p in self.target.parameters()],
            exp_avg=exp_avg,
            exp_avg_sq=exp_avg_sq,
            adam_step=adam_step,
        )

    def load_state_dict(self, state: LearnerState) -> None:
        spec = self.spec
        _copy_into(self.online, check_params(spec, state["online"], "online"))
        _copy_into(self.target, check_params(spec, state["target"], "target"))
        exp_avg = check_params(spec, state["exp_avg"], "exp_avg")
        exp_avg_sq = check_params(spec, state["exp_avg_sq"], "exp_avg_sq")
        self.optimizer.state.clear()
        if state["adam_step"] > 0:
            for p, m, v in zip(self.online.parameters(), exp_avg, exp_avg_sq, strict=True):
                self.optimizer.state[p] = {
                    "step": torch.tensor(float(state["adam_step"])),
                    "exp_avg": torch.from_numpy(m),
                    "exp_avg_sq": torch.from_numpy(v),
                }

    def _tensor(self, a: ArrayLike) -> torch.Tensor:
        return torch.as_tensor(a, dtype=self._dtype)


@torch.no_grad()
def _copy_into(net: nn.Module, params: Sequence[Array]) -> None:
    tensors = list(net.parameters())
    if len(tensors) != len(params):
        raise ValueError(f"expected {len(tensors)} parameter arrays, got {len(params)}")
    for t, p in zip(tensors, params, strict=True):
        t.copy_(torch.from_numpy(np.ascontiguousarray(p)))
