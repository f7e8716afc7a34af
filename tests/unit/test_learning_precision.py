"""Mutation-testing kills for the survivors of the first full mutmut run over shared/learning.

Issue #13 item 3. Every expected value is a literal worked out by hand, or plain numpy / Python
float arithmetic written out here (never the code under test). The networks are tiny and mostly
zero, so their Q-values are their output biases and the expected targets and Adam steps can be
written down directly.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pytest

from shared import learning
from shared.learning import (
    Adam,
    Batch,
    DqnAgent,
    FastLearner,
    Learner,
    LearnerSpec,
    LearnerState,
    ReplayBuffer,
    double_dqn_spec,
    init_params,
)

F32 = np.float32
BACKENDS = ["fast", "reference", "torch"]


def _spec(backend: str = "fast", **kw: Any) -> LearnerSpec:
    base: dict[str, Any] = dict(
        state_dim=1, hidden=(1,), n_actions=2, double=True, beta=0.05, gamma=0.5, loss="smooth_l1",
        epsilon_decay=0.99, batch_size=1, buffer_capacity=4, learning_starts=1, dtype="float64",
    )  # fmt: skip
    base.update(kw)
    return LearnerSpec(backend=backend, **base)  # type: ignore[arg-type]


def _learner(spec: LearnerSpec, params: list[np.ndarray]) -> Learner:
    if spec.backend == "fast":
        return FastLearner(spec, params)
    if spec.backend == "torch":
        from shared.learning.torch_fast import TorchLearner

        return TorchLearner(spec, params)
    return learning.ReferenceLearner(spec, params)  # type: ignore[no-any-return]


def _zero_net(spec: LearnerSpec, out_bias: list[float]) -> list[np.ndarray]:
    """All weights and hidden biases zero: Q(s, .) = out_bias for every s."""
    d, h, n = spec.state_dim, spec.hidden[0], spec.n_actions
    assert spec.hidden == (h,)
    return [np.zeros((h, d)), np.zeros(h), np.zeros((n, h)), np.array(out_bias, dtype=np.float64)]


def _as_state(params: list[np.ndarray]) -> LearnerState:
    return LearnerState(
        online=params,
        target=params,
        exp_avg=[np.zeros_like(p) for p in params],
        exp_avg_sq=[np.zeros_like(p) for p in params],
        adam_step=0,
    )


def _one_batch(
    rewards: list[float], dones: list[float], next_priors: list[list[float]], dtype: Any = F32
) -> Batch:
    b = len(rewards)
    return Batch(
        states=np.zeros((b, 1), dtype=F32),
        actions=np.zeros(b, dtype=np.int64),
        rewards=np.array(rewards, dtype=dtype),
        next_states=np.zeros((b, 1), dtype=F32),
        next_priors=np.array(next_priors, dtype=F32),
        dones=np.array(dones, dtype=F32),
    )


# --------------------------------------------------------------------- validation messages


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_short_initial_parameter_list_is_named_params(backend: str) -> None:
    spec = _spec(backend)
    params = _zero_net(spec, [0.0, 0.0])
    with pytest.raises(ValueError, match=r"^params: expected 4 arrays, got 3$"):
        _learner(spec, params[:3])
    with pytest.raises(ValueError, match=r"^params\[2\]: shape \(1, 2\) != \(2, 1\)$"):
        _learner(spec, [*params[:2], np.zeros((1, 2)), params[3]])


@pytest.mark.parametrize("part", ["online", "target", "exp_avg", "exp_avg_sq"])
def test_a_bad_torch_checkpoint_part_is_named(part: str) -> None:
    spec = _spec("torch")
    learner = _learner(spec, _zero_net(spec, [0.0, 0.0]))
    state: dict[str, Any] = dict(learner.state_dict())
    state[part] = state[part][:3]
    with pytest.raises(ValueError, match=rf"^{part}: expected 4 arrays, got 3$"):
        learner.load_state_dict(state)  # type: ignore[arg-type]


def test_the_presets_pass_the_backend_on() -> None:
    assert double_dqn_spec("torch").backend == "torch"
    assert double_dqn_spec("reference").backend == "reference"
    assert double_dqn_spec().backend == "fast"


# ------------------------------------------------------------------------- Adam, float32


def _adam_f32(p: np.ndarray, m: np.ndarray, v: np.ndarray, g: np.ndarray, t: int, lr: float) -> None:
    """torch.optim.Adam's single-tensor step, every operation rounded to float32, in place."""
    m += (g - m) * F32(1.0 - 0.9)  # exp_avg.lerp_(grad, 1 - beta1)
    v *= F32(0.999)
    v += (g * F32(1.0 - 0.999)) * g  # addcmul_(grad, grad, 1 - beta2)
    step_size = lr / (1.0 - 0.9**t)
    denom = np.sqrt(v) / F32((1.0 - 0.999**t) ** 0.5) + F32(1e-8)
    p += (m * F32(-step_size)) / denom  # addcdiv_(m, denom, -step_size)


def test_fast_adam_rounds_every_operation_in_float32() -> None:
    rng = np.random.default_rng(3)
    n = 200
    p = rng.standard_normal(n).astype(F32)
    expected, m, v = p.copy(), np.zeros(n, dtype=F32), np.zeros(n, dtype=F32)
    adam = Adam(n, 1e-3, dtype=np.float32)
    for t in (1, 2, 3):
        g = (rng.standard_normal(n) * 10.0 ** rng.integers(-3, 3, size=n)).astype(F32)
        adam.step(p, g)
        _adam_f32(expected, m, v, g, t, 1e-3)
        np.testing.assert_array_equal(adam.exp_avg, m)
        np.testing.assert_array_equal(adam.exp_avg_sq, v)
        np.testing.assert_array_equal(p, expected)
    assert p.dtype == adam.exp_avg.dtype == F32


def test_fast_float32_steps_are_plain_float32_numpy() -> None:
    """Vanilla MSE updates of 2 -> 3 ReLU -> 2: forward, backward and Adam all in float32.

    Several steps, because Adam's first step is about sign(g) and hides how g was rounded.
    """
    spec = LearnerSpec(
        state_dim=2, hidden=(3,), n_actions=2, double=False, beta=0.0, gamma=0.9, loss="mse",
        epsilon_decay=0.99, batch_size=5, buffer_capacity=5, learning_starts=5,
    )  # fmt: skip
    rng = np.random.default_rng(11)
    params = [rng.standard_normal(s).astype(F32) for s in ((3, 2), (3,), (2, 3), (2,))]
    tw1, tb1, tw2, tb2 = params  # the target network stays at the initial weights (no sync)
    learner = FastLearner(spec, params)
    flat = np.concatenate([p.ravel() for p in params])
    m, v = np.zeros(17, dtype=F32), np.zeros(17, dtype=F32)
    rows = np.arange(5)
    for t in (1, 2, 3, 4):
        batch = Batch(
            states=rng.standard_normal((5, 2)).astype(F32),
            actions=rng.integers(0, 2, size=5),
            rewards=rng.standard_normal(5).astype(F32),
            next_states=rng.standard_normal((5, 2)).astype(F32),
            next_priors=np.zeros((5, 2), dtype=F32),
            dones=np.array([0.0, 1.0, 0.0, 0.0, 0.0], dtype=F32),
        )
        loss = learner.train_step(batch)
        w1, b1 = flat[:6].reshape(3, 2), flat[6:9]
        w2, b2 = flat[9:15].reshape(2, 3), flat[15:]
        s = batch.states
        h = np.maximum(s @ w1.T + b1, F32(0.0))
        q = h @ w2.T + b2
        q_next = np.maximum(batch.next_states @ tw1.T + tb1, F32(0.0)) @ tw2.T + tb2
        y = batch.rewards + 0.9 * (1.0 - batch.dones) * q_next.max(axis=1)
        x = q[rows, batch.actions] - y
        g = np.zeros((5, 2), dtype=F32)
        g[rows, batch.actions] = 2.0 * x / F32(5)
        dw2, db2 = g.T @ h, np.sum(g, axis=0)
        gh = (g @ w2) * (h > 0.0)
        dw1, db1 = gh.T @ s, np.sum(gh, axis=0)
        grad = np.concatenate([dw1.ravel(), db1, dw2.ravel(), db2])
        assert flat.dtype == grad.dtype == F32
        _adam_f32(flat, m, v, grad, t, 1e-3)

        assert loss == pytest.approx(float(np.mean(x * x)), rel=1e-6)
        got = learner.params()
        assert [p.dtype for p in got] == [F32] * 4
        np.testing.assert_array_equal(np.concatenate([p.ravel() for p in got]), flat)
        # a one-ulp change of g rarely survives lr * m / sqrt(v) into p, but it shows in m and v
        state = learner.state_dict()
        np.testing.assert_array_equal(np.concatenate([a.ravel() for a in state["exp_avg"]]), m)
        np.testing.assert_array_equal(np.concatenate([a.ravel() for a in state["exp_avg_sq"]]), v)
    assert learner.adam.exp_avg.shape == (17,)  # 3*2 + 3 + 2*3 + 2 parameters, nothing more


def test_fast_float32_outputs_stay_float32() -> None:
    spec = _spec("fast", dtype="float32")
    learner = FastLearner(spec, _zero_net(spec, [0.25, 0.5]))
    y = learner.td_target(_one_batch([1.0], [0.0], [[1.0, 0.0]]))
    assert y.dtype == F32
    # a* = argmax(0.25 + 0.05, 0.5) = 1; y = 1 + 0.5 * 0.5
    np.testing.assert_array_equal(y, np.array([1.25], dtype=F32))
    assert [t.dtype for t in learner.state_dict()["target"]] == [F32] * 4


@pytest.mark.parametrize("backend", BACKENDS)
def test_q_values_come_back_in_the_spec_dtype(backend: str) -> None:
    spec = _spec(backend, dtype="float32")
    learner = _learner(spec, _zero_net(spec, [0.25, 0.5]))
    q = learner.q_values(np.array([1.0 / 3.0]))  # a float64 state
    assert q.dtype == F32
    np.testing.assert_array_equal(q, np.array([0.25, 0.5], dtype=F32))


# ------------------------------------------------- float64: targets, losses and Adam exactly


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("q1", "a_star"), [(0.95 - 3e-10, 0), (0.95 + 3e-10, 1)])
def test_float64_double_dqn_selection_resolves_a_near_tie_in_float64(
    backend: str, q1: float, a_star: int
) -> None:
    # Q(s', .) = (1.0, q1), p' = (0, 1), beta 0.05: score_1 = q1 + 0.05 sits 3e-10 from 1.0,
    # ten times closer than float32 can resolve; a float64 learner must still see the side.
    assert (q1 + 0.05 > 1.0) == (a_star == 1)
    spec = _spec(backend)
    learner = _learner(spec, _zero_net(spec, [1.0, q1]))
    y = learner.td_target(_one_batch([0.0], [0.0], [[0.0, 1.0]]))
    # y = r + gamma (1 - done) Q^-(s', a*), target = online, gamma 0.5
    expected = 0.5 * (1.0 if a_star == 0 else q1)
    assert y.dtype == np.float64
    np.testing.assert_array_equal(y, [expected])


@pytest.mark.parametrize("backend", BACKENDS)
def test_float64_rewards_are_kept_in_float64(backend: str) -> None:
    spec = _spec(backend)
    learner = _learner(spec, _zero_net(spec, [1.0, 2.0]))
    y = learner.td_target(_one_batch([0.1], [1.0], [[0.0, 1.0]], dtype=np.float64))
    np.testing.assert_array_equal(y, [0.1])  # terminal: y = r, and 0.1 is not a float32


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("loss", ["smooth_l1", "mse"])
def test_first_adam_step_with_gradients_below_eps(backend: str, loss: str) -> None:
    """Batch of 3 (1/3, 2/3 are no float32), terminal rows, Q = 0, lr 0.25.

    Only the output bias has a gradient: g = sum_j c x_j / 3 with x_j = 0 - r_j, c = 1 (Huber,
    |x| < 1) or 2 (MSE). The first Adam step is -lr m_hat / (sqrt(v_hat) + eps) with m_hat = g,
    sqrt(v_hat) = |g|, so |g| ~ 1e-9 < eps = 1e-8 makes the step depend on g's exact value.
    """
    spec = _spec(backend, n_actions=1, loss=loss, lr=0.25, batch_size=3)
    learner = _learner(spec, _zero_net(spec, [0.0]))
    r = [2.0**-30, 2.0**-29, 3 * 2.0**-30]
    learner.train_step(_one_batch(r, [1.0, 1.0, 1.0], [[0.0]] * 3))
    c = 1.0 if loss == "smooth_l1" else 2.0
    g = sum(c * (0.0 - rj) / 3.0 for rj in r)
    step = -0.25 * g / (abs(g) + 1e-8)
    w1, b1, w2, b2 = learner.params()
    assert not w1.any() and not b1.any() and not w2.any()  # no gradient reaches them
    np.testing.assert_allclose(b2, [step], rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_loading_a_checkpoint_does_not_alias_it(backend: str) -> None:
    spec = _spec(backend, dtype="float32")
    params = [p.astype(F32) for p in _zero_net(spec, [0.25, 0.5])]
    first = _learner(spec, params)
    first.train_step(_one_batch([1.0], [0.0], [[1.0, 0.0]]))
    state = first.state_dict()
    kept = {k: [a.copy() for a in state[k]] for k in ("online", "target", "exp_avg", "exp_avg_sq")}
    second = _learner(spec, params)
    second.load_state_dict(state)
    second.train_step(_one_batch([-1.0], [0.0], [[0.0, 1.0]]))
    for k, arrays in kept.items():
        for a, b in zip(state[k], arrays, strict=True):  # type: ignore[literal-required]
            np.testing.assert_array_equal(a, b)


def test_reference_target_network_is_frozen() -> None:
    spec = _spec("reference")
    ref = learning.ReferenceLearner(spec, _zero_net(spec, [0.0, 0.0]))
    assert all(p.requires_grad for p in ref.online.parameters())
    assert not any(p.requires_grad for p in ref.target.parameters())


def test_torch_backend_runs_without_resize_warnings() -> None:
    """Every preallocated output has the shape its kernel writes (torch warns on a resize)."""
    spec = _spec("torch", state_dim=3, hidden=(4,), n_actions=2, batch_size=2, dtype="float32")
    rng = np.random.default_rng(2)
    learner = _learner(spec, init_params(spec, rng))
    batch = Batch(
        states=rng.standard_normal((2, 3)).astype(F32),
        actions=np.array([1, 0], dtype=np.int64),
        rewards=np.array([1.0, -1.0], dtype=F32),
        next_states=rng.standard_normal((2, 3)).astype(F32),
        next_priors=np.array([[1.0, 0.0], [0.0, 1.0]], dtype=F32),
        dones=np.array([0.0, 1.0], dtype=F32),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        learner.q_values(np.zeros(3, dtype=F32))
        learner.td_target(batch)
        learner.train_step(batch)
        learner.train_step(batch)


# --------------------------------------------------------------------------- network init


def test_init_params_draws_w_then_b_uniform_in_plus_minus_one_over_sqrt_fan_in() -> None:
    spec = _spec("fast", state_dim=2, hidden=(3,), n_actions=2)
    got = init_params(spec, np.random.default_rng(7))
    r = np.random.default_rng(7)
    b_in, b_hid = 1.0 / math.sqrt(2), 1.0 / math.sqrt(3)
    expected = [
        r.uniform(-b_in, b_in, size=(3, 2)),
        r.uniform(-b_in, b_in, size=3),
        r.uniform(-b_hid, b_hid, size=(2, 3)),
        r.uniform(-b_hid, b_hid, size=2),
    ]
    for a, e in zip(got, expected, strict=True):
        assert a.dtype == F32
        np.testing.assert_array_equal(a, e.astype(F32))


# ------------------------------------------------------------------------------ replay


def test_replay_keeps_its_widths_and_stores_float32() -> None:
    rb = ReplayBuffer(3, 2, 4)
    assert (rb.capacity, rb.state_dim, rb.n_actions) == (3, 2, 4)
    third = 1.0 / 3.0
    rb.add([0.0, 1.0], 2, 0.1, [third, -third], [0.0, 0.0, 1.0, 0.0], True)
    batch = rb.sample(np.random.default_rng(0), 2)
    assert batch.states.dtype == batch.rewards.dtype == batch.next_states.dtype == F32
    assert batch.next_priors.dtype == batch.dones.dtype == F32
    assert batch.actions.dtype == np.int64
    np.testing.assert_array_equal(batch.rewards, np.array([0.1, 0.1], dtype=F32))
    np.testing.assert_array_equal(batch.next_states, np.array([[third, -third]] * 2, dtype=F32))
    np.testing.assert_array_equal(batch.dones, [1.0, 1.0])
    state = rb.state_dict()
    for name in ("states", "rewards", "next_states", "next_priors", "dones"):
        assert state[name].dtype == F32, name
    assert float(state["rewards"][0]) == float(F32(0.1)) != 0.1


# ------------------------------------------------------------------------------- agent


class _FixedDraw:
    """A generator stand-in whose `random()` returns one value and that must not explore."""

    def __init__(self, u: float) -> None:
        self.u = u

    def random(self) -> float:
        return self.u

    def integers(self, *_: Any, **__: Any) -> int:
        raise AssertionError("explored")


def _agent(spec: LearnerSpec, out_bias: list[float], hidden_path: bool = False) -> DqnAgent:
    agent = DqnAgent(spec, 0)
    params = _zero_net(spec, out_bias)
    if hidden_path:  # Q(s) = relu(s) for a 1 -> 1 -> 1 network
        params = [np.ones((1, 1)), np.zeros(1), np.ones((1, 1)), np.zeros(1)]
    agent.learner.load_state_dict(_as_state(params))
    return agent


@pytest.mark.parametrize(("epsilon", "u"), [(0.0, 0.0), (0.5, 0.5)])
def test_exploration_needs_a_draw_strictly_below_epsilon(epsilon: float, u: float) -> None:
    # P(u < epsilon) = epsilon for u ~ U[0, 1); epsilon 0 is purely greedy even when u = 0.0
    spec = _spec("fast", epsilon_start=epsilon, epsilon_min=0.0, beta=0.0)
    agent = _agent(spec, [0.0, 1.0])
    agent.rng = _FixedDraw(u)  # type: ignore[assignment]
    assert agent.select_action([0.0], [1.0, 0.0]) == 1


def test_a_prior_bias_of_one_is_applied() -> None:
    spec = _spec("fast", beta=1.0, epsilon_start=0.0, epsilon_min=0.0)
    agent = _agent(spec, [0.3, 0.0])
    assert agent.select_action([0.0], [0.0, 1.0]) == 1  # 0.3 < 0.0 + 1.0
    assert agent.select_action([0.0], [1.0, 0.0]) == 0


def test_selection_adds_the_prior_in_the_learner_dtype() -> None:
    # float32: q_1 + 0.05 rounds to exactly q_0 = 1.0 (a tie: lowest index), as in the
    # learner's own a* selection; in float64 q_1 + 0.05 would exceed 1.0
    q1 = 0.9500000476837158  # the float32 just above 0.95
    assert F32(q1) == q1 and F32(q1) + F32(0.05) == F32(1.0) and q1 + 0.05 > 1.0
    spec = _spec("fast", dtype="float32", epsilon_start=0.0, epsilon_min=0.0)
    agent = _agent(spec, [1.0, q1])
    assert agent.select_action([0.0], [0.0, 1.0]) == 0
    assert agent.select_action([0.0], np.array([0.0, 1.0])) == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_agent_q_values_see_the_state_at_replay_precision(backend: str) -> None:
    # the replay buffer stores float32 states, so the agent acts on float32 states too:
    # 2**24 + 1 is no float32 and rounds to 2**24, even in a float64 learner
    spec = _spec(backend, n_actions=1)
    agent = _agent(spec, [0.0], hidden_path=True)
    np.testing.assert_array_equal(agent.q_values([16777217.0]), [16777216.0])


def test_a_checkpoint_without_a_backend_entry_loads() -> None:
    spec = _spec("fast", dtype="float32")
    agent = DqnAgent(spec, 1)
    for i in range(3):
        agent.observe([float(i)], i % 2, 1.0, [float(i + 1)], [1.0, 0.0], False)
    state = agent.state_dict()
    del state["spec"]["backend"]
    other = DqnAgent(spec, 2)
    other.load_state_dict(state)
    assert other.updates == 3
    for a, b in zip(other.params(), agent.params(), strict=True):
        np.testing.assert_array_equal(a, b)
    assert other.rng.random() == agent.rng.random()


def test_an_agent_draws_from_the_generator_it_is_given() -> None:
    shared = np.random.default_rng(3)
    agent = DqnAgent(_spec("fast"), shared)
    assert agent.rng is shared


def test_observe_stores_the_next_prior_and_the_done_flag() -> None:
    spec = _spec("fast", dtype="float32", learning_starts=2)
    agent = DqnAgent(spec, 0)
    assert agent.observe([0.5], 1, -1.0, [0.25], [0.0, 1.0], True) is None
    state = agent.replay.state_dict()
    np.testing.assert_array_equal(state["next_priors"][0], [0.0, 1.0])
    np.testing.assert_array_equal(state["dones"][:1], [1.0])
    np.testing.assert_array_equal(state["next_states"][0], [0.25])
    assert (state["actions"][0], state["rewards"][0], state["size"], state["pos"]) == (1, -1.0, 1, 1)


def test_empty_and_just_wrapped_rings_round_trip() -> None:
    empty = ReplayBuffer(2, 1, 2)
    other = ReplayBuffer(2, 1, 2)
    other.load_state_dict(empty.state_dict())  # size 0, pos 0
    assert len(other) == 0
    with pytest.raises(ValueError, match=r"^cannot sample from an empty replay buffer$"):
        other.sample(np.random.default_rng(0), 1)
    full = ReplayBuffer(2, 1, 2)
    for k in range(2):
        full.add([float(k)], k, float(k), [0.0], [1.0, 0.0], False)
    state = full.state_dict()
    assert (state["size"], state["pos"]) == (2, 0)  # wrapped: the next add overwrites row 0
    other.load_state_dict(state)
    assert len(other) == 2
    other.add([9.0], 1, 9.0, [0.0], [0.0, 1.0], True)
    np.testing.assert_array_equal(other.state_dict()["states"][:, 0], [9.0, 1.0])
