"""Mutation-testing kills for shared/learning (issue #13 item 3).

Expected values are literals worked out by hand from SPEC section 5 and the docstrings.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from shared import learning
from shared.learning import (
    Batch,
    DqnAgent,
    FastLearner,
    Learner,
    LearnerSpec,
    ReplayBuffer,
    double_dqn_spec,
    init_params,
    vanilla_dqn_spec,
)
from shared.learning.network import check_params


def test_reference_learner_is_loaded_on_demand_and_other_names_fail_by_name() -> None:
    from shared.learning.reference import ReferenceLearner

    assert learning.ReferenceLearner is ReferenceLearner
    with pytest.raises(AttributeError, match=r"^module 'shared.learning' has no attribute 'Nope'$"):
        _ = learning.Nope
    assert not hasattr(learning, "referencelearner")
    assert not hasattr(learning, "REFERENCELEARNER")


def _spec(backend: str = "fast") -> LearnerSpec:
    # 2 -> 3 ReLU -> 2: param shapes [(3, 2), (3,), (2, 3), (2,)]
    return LearnerSpec(
        state_dim=2, hidden=(3,), n_actions=2, double=False, beta=0.0, gamma=0.9, loss="mse",
        epsilon_decay=0.99, batch_size=2, buffer_capacity=4, learning_starts=2, backend=backend,  # type: ignore[arg-type]
    )  # fmt: skip


def _batch() -> Batch:
    f = np.float32
    return Batch(
        states=np.array([[1.0, -1.0], [0.5, 2.0]], dtype=f),
        actions=np.array([0, 1], dtype=np.int64),
        rewards=np.array([1.0, -1.0], dtype=f),
        next_states=np.array([[0.0, 1.0], [1.0, 1.0]], dtype=f),
        next_priors=np.array([[1.0, 0.0], [0.0, 1.0]], dtype=f),
        dones=np.array([0.0, 1.0], dtype=f),
    )


def _learner(backend: str) -> Learner:
    spec = _spec(backend)
    params = init_params(spec, np.random.default_rng(5))
    if backend == "fast":
        return FastLearner(spec, params)
    return learning.ReferenceLearner(spec, params)  # type: ignore[no-any-return]


@pytest.mark.parametrize("backend", ["fast", "reference"])
@pytest.mark.parametrize("part", ["online", "target", "exp_avg", "exp_avg_sq"])
def test_a_bad_checkpoint_part_is_named(backend: str, part: str) -> None:
    learner = _learner(backend)
    state = learner.state_dict()
    short = dict(state)
    short[part] = state[part][:3]  # type: ignore[literal-required]
    with pytest.raises(ValueError, match=rf"^{part}: expected 4 arrays, got 3$"):
        learner.load_state_dict(short)  # type: ignore[arg-type]
    transposed = dict(state)
    transposed[part] = [np.zeros((2, 3), dtype=np.float32), *state[part][1:]]  # type: ignore[literal-required]
    with pytest.raises(ValueError, match=rf"^{part}\[0\]: shape \(2, 3\) != \(3, 2\)$"):
        learner.load_state_dict(transposed)  # type: ignore[arg-type]


@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_adam_moments_in_the_checkpoint_before_and_after_the_first_step(backend: str) -> None:
    learner = _learner(backend)
    before = learner.state_dict()
    assert before["adam_step"] == 0
    assert all(not m.any() for m in before["exp_avg"] + before["exp_avg_sq"])
    learner.train_step(_batch())
    after = learner.state_dict()
    assert after["adam_step"] == 1
    assert [m.shape for m in after["exp_avg"]] == [(3, 2), (3,), (2, 3), (2,)]
    assert any(m.any() for m in after["exp_avg"])
    # first Adam step from zero moments: m = (1 - 0.9) g, v = (1 - 0.999) g^2, so v = 0.1 m^2
    for m, v in zip(after["exp_avg"], after["exp_avg_sq"], strict=True):
        np.testing.assert_allclose(v, 0.1 * m.astype(np.float64) ** 2, rtol=1e-4, atol=1e-12)
    restored = _learner(backend)
    restored.load_state_dict(after)
    again = restored.state_dict()
    assert again["adam_step"] == 1
    for name in ("online", "target", "exp_avg", "exp_avg_sq"):
        for a, b in zip(again[name], after[name], strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"state_dim": 0}, "state_dim must be an int >= 1, got 0"),
        ({"state_dim": True}, "state_dim must be an int >= 1, got True"),
        ({"n_actions": 0}, "n_actions must be an int >= 1, got 0"),
        ({"hidden": ()}, "hidden must be a non-empty tuple of widths, got ()"),
        ({"hidden": [64]}, "hidden must be a non-empty tuple of widths, got [64]"),
        ({"hidden": (64, 0)}, "hidden width must be an int >= 1, got 0"),
        ({"double": 1}, "double must be a bool, got 1"),
        ({"beta": -0.1}, "beta must lie in [0.0, inf], got -0.1"),
        ({"beta": float("nan")}, "beta must be a finite number, got nan"),
        ({"beta": True}, "beta must be a finite number, got True"),
        ({"beta": "1"}, "beta must be a finite number, got '1'"),
        ({"gamma": 1.5}, "gamma must lie in [0.0, 1.0], got 1.5"),
        ({"loss": "huber"}, "loss must be one of ('smooth_l1', 'mse'), got 'huber'"),
        ({"lr": 0.0}, "lr must lie in (0.0, inf], got 0.0"),
        ({"batch_size": 0}, "batch_size must be an int >= 1, got 0"),
        ({"batch_size": 2.5}, "batch_size must be an int >= 1, got 2.5"),
        ({"buffer_capacity": 0}, "buffer_capacity must be an int >= 1, got 0"),
        ({"learning_starts": 0}, "learning_starts must be an int >= 1, got 0"),
        (
            {"learning_starts": 6000},
            "learning_starts (6000) exceeds buffer_capacity (5000): the learner would never update",
        ),
        ({"target_sync_every": 0}, "target_sync_every must be an int >= 1, got 0"),
        ({"epsilon_start": 1.5}, "epsilon_start must lie in [0.0, 1.0], got 1.5"),
        ({"epsilon_min": -0.1}, "epsilon_min must lie in [0.0, 1.0], got -0.1"),
        ({"epsilon_min": 0.5, "epsilon_start": 0.1}, "epsilon_min (0.5) exceeds epsilon_start (0.1)"),
        ({"epsilon_decay": 1.2}, "epsilon_decay must lie in (0.0, 1.0], got 1.2"),
        ({"epsilon_decay": 0.0}, "epsilon_decay must lie in (0.0, 1.0], got 0.0"),
        ({"backend": "gpu"}, "backend must be one of ('fast', 'reference', 'torch'), got 'gpu'"),
        ({"dtype": "float16"}, "dtype must be one of ('float32', 'float64'), got 'float16'"),
    ],
)
def test_spec_refusals_name_the_field_the_value_and_the_range(
    change: dict[str, object], message: str
) -> None:
    with pytest.raises(ValueError) as info:
        dataclasses.replace(double_dqn_spec(), **change)  # type: ignore[arg-type]
    assert str(info.value) == message


@pytest.mark.parametrize(
    "change",
    [
        {"state_dim": 1, "n_actions": 1, "hidden": (1,)},
        {"beta": 0.0, "gamma": 0.0},
        {"gamma": 1.0, "lr": 1e-9, "batch_size": 1, "target_sync_every": 1},
        {"learning_starts": 5000},  # = buffer_capacity
        {"buffer_capacity": 1, "learning_starts": 1},
        {"epsilon_min": 0.3, "epsilon_start": 0.3},
        {"epsilon_min": 0.0, "epsilon_start": 1.0, "epsilon_decay": 1.0},
        {"backend": "torch", "dtype": "float64"},
    ],
)
def test_spec_accepts_the_edges(change: dict[str, object]) -> None:
    spec = dataclasses.replace(double_dqn_spec(), **change)  # type: ignore[arg-type]
    assert all(getattr(spec, k) == v for k, v in change.items())


def test_the_two_presets() -> None:
    d, v = double_dqn_spec(), vanilla_dqn_spec("reference")
    assert (d.state_dim, d.double, d.beta, d.gamma, d.loss, d.epsilon_decay, d.backend) == (
        15, True, 0.05, 0.99, "smooth_l1", 0.997, "fast",
    )  # fmt: skip
    assert (v.state_dim, v.double, v.beta, v.gamma, v.loss, v.epsilon_decay, v.backend) == (
        5, False, 0.0, 0.95, "mse", 0.9995, "reference",
    )  # fmt: skip
    assert (d.n_actions, d.hidden, d.lr, d.batch_size, d.buffer_capacity, d.learning_starts) == (
        5, (64, 64), 1e-3, 32, 5000, 32,
    )  # fmt: skip
    assert (d.target_sync_every, d.epsilon_start, d.epsilon_min, d.dtype) == (100, 1.0, 0.05, "float32")


def test_checkpoint_refusals_of_the_agent_and_the_replay_buffer() -> None:
    agent = DqnAgent(double_dqn_spec(), 0)
    state = agent.state_dict()
    spec = dict(state["spec"])
    del spec["hidden"]  # an old checkpoint without the field: () does not match (64, 64)
    with pytest.raises(ValueError, match=r"^checkpoint spec .* does not match agent spec "):
        agent.load_state_dict({**state, "spec": spec})
    buffer = ReplayBuffer(4, 2, 2)
    good = buffer.state_dict()
    with pytest.raises(ValueError) as info:
        buffer.load_state_dict({**good, "size": 5})
    assert str(info.value) == "replay size/pos out of range: 5, 0"
    with pytest.raises(ValueError) as info:
        buffer.load_state_dict({**good, "pos": 4})
    assert str(info.value) == "replay size/pos out of range: 0, 4"
    with pytest.raises(ValueError) as info:
        buffer.load_state_dict({**good, "states": np.zeros((3, 2), dtype=np.float32)})
    assert str(info.value) == "replay states: shape (3, 2) != (4, 2)"
    buffer.load_state_dict({**good, "size": 4, "pos": 3})  # the edges are fine
    assert len(buffer) == 4


def test_backend_choice_dtypes_and_init_bounds() -> None:
    assert isinstance(DqnAgent(double_dqn_spec(), 0).learner, FastLearner)
    agent = DqnAgent(double_dqn_spec(), 0)
    assert agent.q_values([0.25] * 15).dtype == np.float32
    spec = _spec()
    params = init_params(spec, np.random.default_rng(0))
    assert [p.dtype for p in params] == [np.float32] * 4
    # nn.Linear's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)); fan_in 2 -> 0.70710678, fan_in 3 -> 0.57735027
    for p, bound in zip(params, [0.70710678, 0.70710678, 0.57735027, 0.57735027], strict=True):
        assert np.all(np.abs(p) <= bound)
    assert params[0].min() < 0.0 < params[0].max()
    assert [a.dtype for a in check_params(spec, [p.astype(np.float64) for p in params], "p")] == [
        np.float32
    ] * 4
    buffer = ReplayBuffer(1, 2, 2)  # capacity 1 is allowed
    assert buffer.state_dict()["next_priors"].dtype == np.float32
    with pytest.raises(ValueError) as info:
        ReplayBuffer(0, 2, 2)
    assert str(info.value) == "capacity must be >= 1, got 0"


def test_reference_learner_keeps_float64() -> None:
    spec = dataclasses.replace(_spec("reference"), dtype="float64")
    learner = learning.ReferenceLearner(spec, init_params(spec, np.random.default_rng(0)))
    assert learner.q_values(np.array([0.5, -0.5])).dtype == np.float64


def test_smooth_l1_gradient_is_clipped_to_minus_one() -> None:
    # one terminal row, reward 1000: TD error x = Q(s, a) - 1000 < -1, so dL/dQ_a = clip(x, -1, 1) = -1
    spec = dataclasses.replace(_spec(), loss="smooth_l1")
    learner = FastLearner(spec, init_params(spec, np.random.default_rng(0)))
    f = np.float32
    learner.train_step(
        Batch(
            states=np.array([[1.0, 0.0]], dtype=f),
            actions=np.array([1], dtype=np.int64),
            rewards=np.array([1000.0], dtype=f),
            next_states=np.array([[0.0, 0.0]], dtype=f),
            next_priors=np.array([[1.0, 0.0]], dtype=f),
            dones=np.array([1.0], dtype=f),
        )
    )
    # Adam's first moment of the output bias after one step: (1 - 0.9) * g = [0, -0.1]
    np.testing.assert_allclose(learner.state_dict()["exp_avg"][3], [0.0, -0.1], rtol=1e-6)


def test_a_float64_reference_learner_converts_float32_states() -> None:
    spec = dataclasses.replace(_spec("reference"), dtype="float64")
    learner = learning.ReferenceLearner(spec, init_params(spec, np.random.default_rng(0)))
    q = learner.q_values(np.array([0.5, -0.5], dtype=np.float32))  # cast to the network's float64
    assert q.dtype == np.float64
    assert q.shape == (2,)


def test_sampling_an_empty_buffer_is_refused_by_name() -> None:
    with pytest.raises(ValueError) as info:
        ReplayBuffer(4, 2, 2).sample(np.random.default_rng(0), 2)
    assert str(info.value) == "cannot sample from an empty replay buffer"
