"""The DQN learners (SPEC section 5, paper section III-D): targets, losses, Adam, replay,
epsilon schedule, backend equivalence, and checkpoint round trips.

Hand-built networks: `identity_params` wires Q(s, a) = relu(s_a) + b_out[a] for a < 5, so Q-values
are read straight off the input and every expectation below is computed by hand.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch

from shared.learning import (
    Adam,
    Batch,
    DqnAgent,
    FastLearner,
    LearnerSpec,
    LearnerState,
    ReferenceLearner,
    ReplayBuffer,
    double_dqn_spec,
    init_params,
    param_shapes,
    vanilla_dqn_spec,
)
from shared.learning.network import Array, Learner
from shared.learning.spec import BackendName
from tests.helpers import PRESETS, Stream, drive, max_param_diff, run_agent

BACKENDS: tuple[BackendName, ...] = ("fast", "reference")


# ---------------------------------------------------------------------------- helpers


def identity_params(spec: LearnerSpec, out_bias: list[float] | None = None) -> list[Array]:
    """Q(s, a) = relu(s[a]) + out_bias[a]: identity on the first n_actions units of each layer."""
    params = [np.zeros(shape, dtype=np.float32) for shape in param_shapes(spec)]
    for w in params[0::2]:
        for i in range(spec.n_actions):
            w[i, i] = 1.0
    if out_bias is not None:
        params[-1][:] = out_bias
    return params


def make_learner(
    spec: LearnerSpec, backend: BackendName, online: list[Array], target: list[Array] | None = None
) -> Learner:
    learner: Learner = FastLearner(spec, online) if backend == "fast" else ReferenceLearner(spec, online)
    if target is not None:
        zeros = [np.zeros_like(p) for p in online]
        learner.load_state_dict(
            LearnerState(online=online, target=target, exp_avg=zeros, exp_avg_sq=zeros, adam_step=0)
        )
    return learner


def make_batch(
    states: list[list[float]],
    actions: list[int],
    rewards: list[float],
    next_states: list[list[float]],
    next_priors: list[int | None],
    dones: list[bool],
    state_dim: int = 15,
) -> Batch:
    def pad(rows: list[list[float]]) -> np.ndarray:
        out = np.zeros((len(rows), state_dim), dtype=np.float32)
        for j, row in enumerate(rows):
            out[j, : len(row)] = row
        return out

    priors = np.zeros((len(next_priors), 5), dtype=np.float32)
    for j, p in enumerate(next_priors):
        if p is not None:
            priors[j, p] = 1.0
    return Batch(
        states=pad(states),
        actions=np.array(actions, dtype=np.int64),
        rewards=np.array(rewards, dtype=np.float32),
        next_states=pad(next_states),
        next_priors=priors,
        dones=np.array(dones, dtype=np.float32),
    )


# ------------------------------------------------------------------------------- spec


def test_presets_match_the_paper() -> None:
    c4, vanilla = double_dqn_spec(), vanilla_dqn_spec()
    assert (c4.state_dim, c4.double, c4.beta, c4.gamma, c4.loss) == (15, True, 0.05, 0.99, "smooth_l1")
    assert c4.epsilon_decay == 0.997
    assert (vanilla.state_dim, vanilla.double, vanilla.beta) == (5, False, 0.0)
    assert (vanilla.gamma, vanilla.loss, vanilla.epsilon_decay) == (0.95, "mse", 0.9995)
    for spec in (c4, vanilla):
        assert (spec.lr, spec.batch_size, spec.buffer_capacity) == (1e-3, 32, 5000)
        assert (spec.learning_starts, spec.target_sync_every, spec.hidden) == (32, 100, (64, 64))
        assert (spec.epsilon_start, spec.epsilon_min, spec.backend) == (1.0, 0.05, "fast")


@pytest.mark.parametrize(
    "change",
    [
        {"gamma": 1.5},
        {"loss": "huber"},
        {"state_dim": 0},
        {"hidden": ()},
        {"beta": -0.1},
        {"lr": 0.0},
        {"epsilon_min": 0.5, "epsilon_start": 0.1},
        {"epsilon_decay": 1.2},
        {"learning_starts": 6000},
        {"backend": "gpu"},
        {"double": 1},
        {"batch_size": 2.5},
    ],
)
def test_spec_rejects_nonsense(change: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(double_dqn_spec(), **change)  # type: ignore[arg-type]


def test_init_params_follow_torch_linear_default_and_are_shared_by_backends() -> None:
    spec = double_dqn_spec()
    params = init_params(spec, np.random.default_rng(0))
    assert [p.shape for p in params] == [(64, 15), (64,), (64, 64), (64,), (5, 64), (5,)]
    torch_net = torch.nn.Sequential(torch.nn.Linear(15, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64))
    assert [tuple(p.shape) for p in torch_net.parameters()] == [p.shape for p in params[:4]]
    for p, fan_in in zip(params, [15, 15, 64, 64, 64, 64], strict=True):
        assert p.dtype == np.float32
        assert np.abs(p).max() <= 1 / math.sqrt(fan_in)
        assert np.abs(p).max() > 0.8 / math.sqrt(fan_in)  # the full range is used
    fast = DqnAgent(spec, 3)
    ref = DqnAgent(dataclasses.replace(spec, backend="reference"), 3)
    for x, y in zip(fast.params(), ref.params(), strict=True):
        assert np.array_equal(x, y)


# ---------------------------------------------------------------------------- targets


@pytest.mark.parametrize("backend", BACKENDS)
def test_double_dqn_target_uses_the_prior_for_selection_only(backend: BackendName) -> None:
    spec = double_dqn_spec()
    # online Q(s', .) = s'[:5]; target Q^-(s', .) = s'[:5] + [10, 20, 30, 40, 50]
    online = identity_params(spec)
    target = identity_params(spec, [10.0, 20.0, 30.0, 40.0, 50.0])
    learner = make_learner(spec, backend, online, target)
    s_next = [1.0, 1.02, 0.0, 0.0, 0.0]
    batch = make_batch(
        states=[[0.0]] * 4,
        actions=[0, 0, 0, 0],
        rewards=[0.5, 0.5, 0.5, -1.0],
        next_states=[s_next] * 4,
        next_priors=[0, 1, None, 0],
        dones=[False, False, False, True],
    )
    y = learner.td_target(batch)
    # row 0: online+prior [1.05, 1.02, 0, 0, 0] -> a* = 0 (the prior flips the plain argmax 1);
    # the target evaluates a* = 0 at 11.0, without the +0.05 bias.
    assert y[0] == pytest.approx(0.5 + 0.99 * 11.0, rel=1e-6)
    assert y[0] != pytest.approx(0.5 + 0.99 * 11.05, rel=1e-6)  # bias not in the value
    assert y[0] != pytest.approx(0.5 + 0.99 * 21.02, rel=1e-6)  # prior was used to select
    assert y[0] != pytest.approx(0.5 + 0.99 * 50.0, rel=1e-6)  # not the target's own max
    # row 1: prior on action 1 agrees with the plain argmax
    assert y[1] == pytest.approx(0.5 + 0.99 * 21.02, rel=1e-6)
    # row 2: no prior -> plain online argmax 1
    assert y[2] == pytest.approx(0.5 + 0.99 * 21.02, rel=1e-6)
    # row 3: done masks the bootstrap
    assert y[3] == pytest.approx(-1.0, abs=1e-7)


@pytest.mark.parametrize("backend", BACKENDS)
def test_vanilla_target_is_the_target_networks_max(backend: BackendName) -> None:
    spec = dataclasses.replace(double_dqn_spec(), double=False, gamma=0.95)
    learner = make_learner(
        spec, backend, identity_params(spec), identity_params(spec, [10.0, 20.0, 30.0, 40.0, 50.0])
    )
    batch = make_batch(
        states=[[0.0]] * 2,
        actions=[0, 0],
        rewards=[0.5, 0.5],
        next_states=[[1.0, 1.02, 0.0, 0.0, 0.0]] * 2,
        next_priors=[0, 0],
        dones=[False, True],
    )
    y = learner.td_target(batch)
    assert y[0] == pytest.approx(0.5 + 0.95 * 50.0, rel=1e-6)  # max_a Q^-, prior ignored
    assert y[1] == pytest.approx(0.5, abs=1e-7)


# ------------------------------------------------------------------------ loss, Adam


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    ("loss", "expected_loss", "grad_b0"), [("smooth_l1", 0.8125, 0.75), ("mse", 2.125, 2.5)]
)
def test_loss_values_and_first_adam_step(
    backend: BackendName, loss: str, expected_loss: float, grad_b0: float
) -> None:
    spec = dataclasses.replace(double_dqn_spec(), loss=loss)  # type: ignore[arg-type]
    learner = make_learner(spec, backend, identity_params(spec))
    # Q(s_j, 0) = 1 and 3; terminal, so y = r = 0.5 and 1.0: residuals x = 0.5 and 2.0.
    batch = make_batch(
        states=[[1.0], [3.0]],
        actions=[0, 0],
        rewards=[0.5, 1.0],
        next_states=[[0.0], [0.0]],
        next_priors=[None, None],
        dones=[True, True],
    )
    # smooth L1: (0.5 * 0.5^2 + (2.0 - 0.5)) / 2 = 0.8125;  MSE: (0.25 + 4) / 2 = 2.125
    assert learner.train_step(batch) == pytest.approx(expected_loss, rel=1e-6)
    # dL/db_out[0] = mean(clip(x, -1, 1)) = 0.75 or mean(2x) = 2.5; Adam's first step is
    # lr * m_hat / (sqrt(v_hat) + eps) = lr * g / (|g| + eps). Other outputs had zero gradient.
    b_out = learner.params()[-1]
    assert b_out[0] == pytest.approx(-1e-3 * grad_b0 / (grad_b0 + 1e-8), rel=1e-6)
    assert np.all(b_out[1:] == 0.0)
    # dL/dW_out[0, 0] = mean(clip(x) * h_0) = (0.5 * 1 + 1 * 3) / 2 for smooth L1
    g_w = (0.5 * 1 + 1.0 * 3) / 2 if loss == "smooth_l1" else (1.0 * 1 + 4.0 * 3) / 2
    w_out = learner.params()[-2]
    assert w_out[0, 0] == pytest.approx(1.0 - 1e-3 * g_w / (g_w + 1e-8), rel=1e-6)


def test_adam_matches_a_hand_computation_and_torch() -> None:
    grads = [np.array([0.5, -2.0, 0.0], dtype=np.float32), np.array([1.0, 1.0, 0.0], np.float32)]
    lr, b1, b2, eps = 1e-3, 0.9, 0.999, 1e-8
    # by hand, in float64: m, v, bias corrections, eps after sqrt(v_hat)
    expected = np.array([0.1, 0.2, 0.3])
    m = np.zeros(3)
    v = np.zeros(3)
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g.astype(np.float64) ** 2
        expected = expected - lr / (1 - b1**t) * m / (np.sqrt(v) / math.sqrt(1 - b2**t) + eps)
    # step 2, element 0: m = 0.145, v = 0.00124975 -> -lr (0.145 / 0.19) / sqrt(0.00124975 / 0.001999)
    assert expected[0] == pytest.approx(
        0.1 - 1e-3 * 0.5 / 0.5 - 1e-3 * (0.145 / 0.19) / math.sqrt(0.00124975 / 0.001999), rel=1e-9
    )
    ours = np.array([0.1, 0.2, 0.3], dtype=np.float32)
    adam = Adam(3, lr)
    theirs = torch.nn.Parameter(torch.tensor([0.1, 0.2, 0.3]))
    opt = torch.optim.Adam([theirs], lr=lr)
    for g in grads:
        adam.step(ours, g)
        theirs.grad = torch.from_numpy(g.copy())
        opt.step()
    assert adam.step_count == 2
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-7)
    np.testing.assert_allclose(ours, theirs.detach().numpy(), rtol=0, atol=1e-7)
    assert ours[2] == np.float32(0.3)  # zero gradient: m = 0, no move


# ----------------------------------------------------------------------------- replay


def test_replay_ring_wraps_and_samples_like_sb3() -> None:
    buf = ReplayBuffer(capacity=3, state_dim=2, n_actions=5)
    for i in range(5):
        prior = np.eye(5, dtype=np.float32)[i % 5]
        buf.add([i, -i], i % 5, 0.1 * i, [i + 1, -i - 1], prior, done=(i == 4))
    assert len(buf) == 3
    stored = buf.state_dict()
    assert stored["pos"] == 2
    assert stored["states"][:, 0].tolist() == [3.0, 4.0, 2.0]  # 0, 1 overwritten in order
    idx = np.random.default_rng(7).integers(0, 3, size=6)
    batch = buf.sample(np.random.default_rng(7), 6)
    order = np.array([3, 4, 2])[idx]
    assert batch.states[:, 0].tolist() == order.tolist()
    assert batch.actions.tolist() == (order % 5).tolist()
    np.testing.assert_allclose(batch.rewards, 0.1 * order, rtol=1e-6)
    assert batch.next_states[:, 0].tolist() == (order + 1).tolist()
    assert np.argmax(batch.next_priors, axis=1).tolist() == (order % 5).tolist()
    assert batch.dones.tolist() == (order == 4).astype(float).tolist()
    assert batch.states.dtype == np.float32 and batch.actions.dtype == np.int64
    # snapshot semantics and round trip
    buf.add([9, 9], 0, 0.0, [9, 9], np.zeros(5), done=False)
    assert stored["states"][:, 0].tolist() == [3.0, 4.0, 2.0]
    other = ReplayBuffer(capacity=3, state_dim=2, n_actions=5)
    other.load_state_dict(stored)
    assert len(other) == 3
    assert other.sample(np.random.default_rng(7), 6).states.tolist() == batch.states.tolist()


# ------------------------------------------------------------------- agent schedule


def random_transition(
    rng: np.random.Generator, d: int
) -> tuple[np.ndarray, int, float, np.ndarray, np.ndarray, bool]:
    prior = np.eye(5, dtype=np.float32)[rng.integers(5)]
    return (
        rng.standard_normal(d).astype(np.float32),
        int(rng.integers(5)),
        float(rng.standard_normal()),
        rng.standard_normal(d).astype(np.float32),
        prior,
        bool(rng.random() < 0.1),
    )


def test_epsilon_schedule_and_target_sync() -> None:
    agent = DqnAgent(double_dqn_spec(), 0)
    data = np.random.default_rng(1)
    for _ in range(31):
        assert agent.observe(*random_transition(data, 15)) is None
    assert (agent.epsilon, agent.updates) == (1.0, 0)
    assert isinstance(agent.observe(*random_transition(data, 15)), float)  # 32nd: first update
    assert agent.updates == 1
    assert agent.epsilon == pytest.approx(0.997, rel=1e-12)
    for _ in range(98):
        agent.observe(*random_transition(data, 15))
    assert agent.updates == 99
    assert agent.epsilon == pytest.approx(0.997**99, rel=1e-12)

    def target_equals_online() -> bool:
        state = agent.learner.state_dict()
        return all(np.array_equal(t, o) for t, o in zip(state["target"], state["online"], strict=True))

    assert not target_equals_online()
    agent.observe(*random_transition(data, 15))  # update 100 syncs
    assert agent.updates == 100 and target_equals_online()
    synced = agent.learner.state_dict()["target"]
    agent.observe(*random_transition(data, 15))
    assert not target_equals_online()
    assert all(
        np.array_equal(a, b) for a, b in zip(agent.learner.state_dict()["target"], synced, strict=True)
    )

    floor = DqnAgent(dataclasses.replace(double_dqn_spec(), epsilon_decay=0.5, learning_starts=1), 0)
    eps = []
    for _ in range(6):
        floor.observe(*random_transition(data, 15))
        eps.append(floor.epsilon)
    assert eps == [0.5, 0.25, 0.125, 0.0625, 0.05, 0.05]


@pytest.mark.parametrize("backend", BACKENDS)
def test_select_action_prior_bias_and_one_generator(backend: BackendName) -> None:
    greedy = dataclasses.replace(
        double_dqn_spec(backend=backend),
        epsilon_start=0.0,
        epsilon_min=0.0,
    )
    agent = DqnAgent(greedy, 0)
    p = identity_params(greedy)
    zeros = [np.zeros_like(a) for a in p]
    agent.learner.load_state_dict(
        LearnerState(online=p, target=p, exp_avg=zeros, exp_avg_sq=zeros, adam_step=0)
    )
    state = np.zeros(15, dtype=np.float32)
    state[:2] = [1.0, 1.02]
    onehot = np.eye(5, dtype=np.float32)
    assert agent.select_action(state, onehot[0]) == 0  # 1.0 + 0.05 > 1.02
    assert agent.select_action(state, np.zeros(5)) == 1
    state[:2] = [1.0, 1.0]
    assert agent.select_action(state, np.zeros(5)) == 0  # ties: first max wins
    no_bias = DqnAgent(dataclasses.replace(greedy, beta=0.0), 0)
    no_bias.learner.load_state_dict(agent.learner.state_dict())
    state[:2] = [1.0, 1.02]
    assert no_bias.select_action(state, onehot[0]) == 1

    # epsilon = 1: u = rng.random(), then rng.integers(5), from the generator that drew the weights
    explorer = DqnAgent(double_dqn_spec(backend=backend), 42)
    mirror = np.random.default_rng(42)
    init_params(double_dqn_spec(), mirror)
    for _ in range(20):
        assert mirror.random() < 1.0
        assert explorer.select_action(state, onehot[0]) == int(mirror.integers(5))


# ---------------------------------------------------------------------- equivalence

EQUIV_STEPS_F32 = 500
EQUIV_TOL_F32 = 1e-4  # observed ~1e-6 over 500 steps; see the note in the float32 test


@pytest.mark.parametrize("name", PRESETS)
def test_fast_and_reference_agree_in_float32_over_a_short_horizon(name: str) -> None:
    """The production dtype: 500 steps agree to 1e-4 (observed ~1e-6). Not a longer run: one
    ReLU sign flip from float32 rounding is expected every ~1,000 updates and then the runs
    diverge (both remain correct implementations of the same math)."""
    fast_agent, fast_actions = run_agent(PRESETS[name](backend="fast"), EQUIV_STEPS_F32)
    ref_agent, ref_actions = run_agent(PRESETS[name](backend="reference"), EQUIV_STEPS_F32)
    assert fast_actions == ref_actions
    assert max_param_diff(fast_agent, ref_agent) <= EQUIV_TOL_F32


# ------------------------------------------------------------------------ checkpoints


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_state_dict_round_trip_continues_identically(backend: BackendName) -> None:
    spec = double_dqn_spec(backend=backend)
    agent = DqnAgent(spec, 0)
    stream = Stream(15, 5)
    drive(agent, stream, 500)
    saved = agent.state_dict()
    saved_stream = copy.deepcopy(stream)
    actions, losses = drive(agent, stream, 200)  # the original goes on; the snapshot must not

    restored = DqnAgent(spec, 999)
    restored.load_state_dict(saved)
    actions2, losses2 = drive(restored, saved_stream, 200)
    assert actions2 == actions
    assert losses2 == losses
    assert (restored.epsilon, restored.updates) == (agent.epsilon, agent.updates)
    assert restored.rng.bit_generator.state == agent.rng.bit_generator.state
    a, b = agent.state_dict(), restored.state_dict()
    for key in ("online", "target", "exp_avg", "exp_avg_sq"):
        for x, y in zip(a["learner"][key], b["learner"][key], strict=True):
            assert np.array_equal(x, y), key
    assert a["learner"]["adam_step"] == b["learner"]["adam_step"] == 669
    assert np.array_equal(a["replay"]["states"], b["replay"]["states"])


def test_checkpoints_are_portable_between_backends() -> None:
    fast_agent = DqnAgent(double_dqn_spec(), 0)
    drive(fast_agent, Stream(15, 5), 200)
    ref_agent = DqnAgent(double_dqn_spec(backend="reference"), 1)
    ref_agent.load_state_dict(fast_agent.state_dict())
    for x, y in zip(fast_agent.params(), ref_agent.params(), strict=True):
        assert np.array_equal(x, y)
    stream = Stream(15, 9)
    s = stream.state
    assert np.allclose(fast_agent.q_values(s), ref_agent.q_values(s), atol=1e-6)
    t = random_transition(np.random.default_rng(3), 15)
    loss_fast, loss_ref = fast_agent.observe(*t), ref_agent.observe(*t)
    assert loss_fast == pytest.approx(loss_ref, rel=1e-5)
    assert max_param_diff(fast_agent, ref_agent) < 1e-6
    with pytest.raises(ValueError, match="spec"):
        DqnAgent(vanilla_dqn_spec(), 0).load_state_dict(fast_agent.state_dict())
