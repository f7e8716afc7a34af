"""The `torch` learner backend (issue #12 item 5): hand-written forward, backward and Adam in
torch ops, held to the reference backend (torch autograd + torch.optim.Adam) bit for bit, and to
the numpy `fast` backend within rounding; hand-computed targets, losses and the first Adam step;
checkpoints that round-trip and move between all three backends.

The reference runs the same kernels through autograd, so "equal" here means `np.array_equal`
of every parameter, target parameter, Adam moment and loss, in float32 and in float64.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from services.run_dir import write_run
from shared.config import resolve_config
from shared.control.controllers import learner_spec
from shared.experiment import run_experiment
from shared.learning import (
    Batch,
    DqnAgent,
    FastLearner,
    LearnerSpec,
    LearnerState,
    ReferenceLearner,
    ReplayBuffer,
    double_dqn_spec,
    init_params,
    vanilla_dqn_spec,
)
from shared.learning.network import Array, Learner
from shared.learning.spec import BackendName
from shared.learning.torch_fast import TorchLearner
from shared.llm.writers import StubPolicyWriter
from tests.helpers import Stream, drive
from tests.unit.test_learning import identity_params, make_batch, random_transition

PRESETS: dict[str, Callable[..., LearnerSpec]] = {"double": double_dqn_spec, "vanilla": vanilla_dqn_spec}
UPDATES = 250  # mini-batch updates per equivalence case: two target syncs (at 100 and 200)


def new_learner(backend: BackendName, spec: LearnerSpec, params: list[Array]) -> Learner:
    cls = {"fast": FastLearner, "reference": ReferenceLearner, "torch": TorchLearner}[backend]
    learner: Learner = cls(spec, params)
    return learner


def seeded_batches(spec: LearnerSpec, n: int, seed: int) -> list[Batch]:
    """n batches of 32 sampled from a replay of 400 random transitions (done in ~10%)."""
    data = np.random.default_rng(seed)
    replay = ReplayBuffer(spec.buffer_capacity, spec.state_dim, spec.n_actions)
    for _ in range(400):
        replay.add(*random_transition(data, spec.state_dim))
    return [replay.sample(data, spec.batch_size) for _ in range(n)]


def train(learner: Learner, spec: LearnerSpec, batches: list[Batch]) -> list[float]:
    """One update per batch, target synced every target_sync_every updates (as DqnAgent does)."""
    losses = []
    for k, batch in enumerate(batches, start=1):
        losses.append(learner.train_step(batch))
        if k % spec.target_sync_every == 0:
            learner.sync_target()
    return losses


def states_equal(a: LearnerState, b: LearnerState) -> bool:
    same = all(
        np.array_equal(x, y)
        for key in ("online", "target", "exp_avg", "exp_avg_sq")
        for x, y in zip(a[key], b[key], strict=True)
    )
    return same and a["adam_step"] == b["adam_step"]


def max_state_diff(a: LearnerState, b: LearnerState) -> float:
    return max(
        float(np.abs(x - y).max())
        for key in ("online", "target", "exp_avg", "exp_avg_sq")
        for x, y in zip(a[key], b[key], strict=True)
    )


def greedy(learner: Learner, spec: LearnerSpec, probes: np.ndarray) -> list[int]:
    """The behaviour policy's greedy choice argmax_a Q(s, a) + beta p_a on probe states."""
    out = []
    for s in probes:
        prior = Stream.prior(s)
        out.append(int(np.argmax(learner.q_values(s) + spec.beta * prior)))
    return out


# ------------------------------------------------------------- equality with the reference


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("name", PRESETS)
def test_updates_equal_the_reference_bit_for_bit(name: str, dtype: str) -> None:
    """Same initial weights, same 250 seeded batches: every loss, weight, target weight and Adam
    moment of the torch backend equals the reference's exactly, and so do Q-values and greedy
    actions on probe states."""
    spec = dataclasses.replace(PRESETS[name](), dtype=dtype)  # type: ignore[arg-type]
    params = init_params(spec, np.random.default_rng(7))
    batches = seeded_batches(spec, UPDATES, seed=11)
    ref, ours = new_learner("reference", spec, params), new_learner("torch", spec, params)
    ref_losses, our_losses = train(ref, spec, batches), train(ours, spec, batches)
    assert our_losses == ref_losses
    assert states_equal(ours.state_dict(), ref.state_dict())
    assert ours.state_dict()["adam_step"] == UPDATES
    assert not np.array_equal(ours.params()[0], params[0])  # it did learn
    probes = np.random.default_rng(5).uniform(-1, 1, (64, spec.state_dim)).astype(np.float32)
    for s in probes[:8]:
        assert np.array_equal(ours.q_values(s), ref.q_values(s))
    assert greedy(ours, spec, probes) == greedy(ref, spec, probes)
    assert np.array_equal(ours.td_target(batches[0]), ref.td_target(batches[0]))


@pytest.mark.parametrize("name", PRESETS)
def test_agent_run_equals_the_reference_in_the_closed_loop(name: str) -> None:
    """DqnAgent with backend torch vs reference, float32 (production): 180 steps of a closed loop
    where the actions shape the data: identical actions, losses and checkpoints."""
    results = []
    for backend in ("torch", "reference"):
        agent = DqnAgent(PRESETS[name](backend=backend), 3)
        actions, losses = drive(agent, Stream(agent.spec.state_dim, 21), 180)
        results.append((agent, actions, losses))
    (ours, our_actions, our_losses), (ref, ref_actions, ref_losses) = results
    assert our_actions == ref_actions
    assert our_losses == ref_losses
    assert sum(loss is not None for loss in our_losses) == 180 - 31
    assert states_equal(ours.learner.state_dict(), ref.learner.state_dict())


@pytest.mark.parametrize(("dtype", "tol"), [("float64", 1e-9), ("float32", 1e-4)])
@pytest.mark.parametrize("name", PRESETS)
def test_updates_match_the_fast_backend_within_rounding(name: str, dtype: str, tol: float) -> None:
    """numpy `fast` rounds differently (its own matmul and sums); in float64 the two stay within
    1e-9 (observed ~1e-15), in float32 within 1e-4 over 250 updates (observed ~1e-6)."""
    spec = dataclasses.replace(PRESETS[name](), dtype=dtype)  # type: ignore[arg-type]
    params = init_params(spec, np.random.default_rng(8))
    batches = seeded_batches(spec, UPDATES, seed=12)
    fast, ours = new_learner("fast", spec, params), new_learner("torch", spec, params)
    fast_losses, our_losses = train(fast, spec, batches), train(ours, spec, batches)
    np.testing.assert_allclose(our_losses, fast_losses, rtol=1e-6 if dtype == "float32" else 1e-12)
    assert max_state_diff(ours.state_dict(), fast.state_dict()) <= tol
    probes = np.random.default_rng(6).uniform(-1, 1, (64, spec.state_dim)).astype(np.float32)
    assert greedy(ours, spec, probes) == greedy(fast, spec, probes)


@pytest.mark.parametrize(
    "mutation",
    ["prior ignored in the target argmax", "Adam eps 1e-4, not 1e-8", "no target sync"],
)
def test_the_equality_check_catches_a_wrong_rule(mutation: str) -> None:
    """The comparison above can fail: one changed rule in the torch backend breaks it."""
    spec = dataclasses.replace(double_dqn_spec(), dtype="float64")
    params = init_params(spec, np.random.default_rng(7))
    batches = seeded_batches(spec, 120, seed=11)
    ref, ours = new_learner("reference", spec, params), TorchLearner(spec, params)
    if mutation == "prior ignored in the target argmax":
        ours._beta.fill_(0.0)
    elif mutation == "Adam eps 1e-4, not 1e-8":
        ours._eps_t.fill_(1e-4)
    else:
        ours.sync_target = lambda: None  # type: ignore[method-assign]
    train(ref, spec, batches)
    train(ours, spec, batches)
    assert max_state_diff(ours.state_dict(), ref.state_dict()) > 1e-6


# ---------------------------------------------------------------------- hand-computed values


def test_double_dqn_target_by_hand() -> None:
    """Q(s', .) = s'[:5]; Q^-(s', .) = s'[:5] + [10, 20, 30, 40, 50]; s' = [1, 1.02, 0, 0, 0]."""
    spec = double_dqn_spec(backend="torch")
    learner = TorchLearner(spec, identity_params(spec))
    zeros = [np.zeros_like(p) for p in identity_params(spec)]
    learner.load_state_dict(
        LearnerState(
            online=identity_params(spec),
            target=identity_params(spec, [10.0, 20.0, 30.0, 40.0, 50.0]),
            exp_avg=zeros,
            exp_avg_sq=zeros,
            adam_step=0,
        )
    )
    batch = make_batch(
        states=[[0.0]] * 4,
        actions=[0, 0, 0, 0],
        rewards=[0.5, 0.5, 0.5, -1.0],
        next_states=[[1.0, 1.02, 0.0, 0.0, 0.0]] * 4,
        next_priors=[0, 1, None, 0],
        dones=[False, False, False, True],
    )
    y = learner.td_target(batch)
    # row 0: online + 0.05 prior = [1.05, 1.02, ...] -> a* = 0, evaluated by the target at 11.0
    assert y[0] == pytest.approx(0.5 + 0.99 * 11.0, rel=1e-6)
    # rows 1, 2: a* = 1 (prior agrees / no prior) -> 21.02; row 3: done masks the bootstrap
    assert y[1] == pytest.approx(0.5 + 0.99 * 21.02, rel=1e-6)
    assert y[2] == pytest.approx(0.5 + 0.99 * 21.02, rel=1e-6)
    assert y[3] == pytest.approx(-1.0, abs=1e-7)
    # vanilla: max_a Q^-(s', a) = max [11, 21.02, 30, 40, 50] = 50, the prior ignored
    vanilla = dataclasses.replace(spec, double=False, gamma=0.95)
    v_learner = TorchLearner(vanilla, identity_params(vanilla))
    v_learner.load_state_dict(learner.state_dict())
    assert v_learner.td_target(batch)[0] == pytest.approx(0.5 + 0.95 * 50.0, rel=1e-6)


@pytest.mark.parametrize(
    ("loss", "expected_loss", "grad_b0", "grad_w00"),
    [("smooth_l1", 0.8125, 0.75, 1.75), ("mse", 2.125, 2.5, 6.5)],
)
def test_loss_and_first_adam_step_by_hand(
    loss: str, expected_loss: float, grad_b0: float, grad_w00: float
) -> None:
    """Q(s_j, 0) = 1 and 3, terminal, y = 0.5 and 1.0: residuals 0.5 and 2.0.
    smooth L1 = (0.125 + 1.5) / 2; MSE = (0.25 + 4) / 2. dL/db_out[0] = mean(clip(x)) = 0.75 or
    mean(2x) = 2.5; dL/dW_out[0, 0] = mean(clip(x) h_0) = (0.5 + 3) / 2 or (1 + 12) / 2.
    Adam's first step moves each parameter by lr g / (|g| + eps)."""
    spec = dataclasses.replace(double_dqn_spec(backend="torch"), loss=loss)  # type: ignore[arg-type]
    learner = TorchLearner(spec, identity_params(spec))
    batch = make_batch(
        states=[[1.0], [3.0]],
        actions=[0, 0],
        rewards=[0.5, 1.0],
        next_states=[[0.0], [0.0]],
        next_priors=[None, None],
        dones=[True, True],
    )
    assert learner.train_step(batch) == pytest.approx(expected_loss, rel=1e-6)
    b_out, w_out = learner.params()[-1], learner.params()[-2]
    assert b_out[0] == pytest.approx(-1e-3 * grad_b0 / (grad_b0 + 1e-8), rel=1e-6)
    assert np.all(b_out[1:] == 0.0)  # the other actions had no gradient
    assert w_out[0, 0] == pytest.approx(1.0 - 1e-3 * grad_w00 / (grad_w00 + 1e-8), rel=1e-6)
    assert learner.state_dict()["adam_step"] == 1


def test_batch_sizes_other_than_the_spec_get_their_own_buffers() -> None:
    spec = vanilla_dqn_spec(backend="torch")
    params = init_params(spec, np.random.default_rng(0))
    ours, ref = TorchLearner(spec, params), ReferenceLearner(spec, params)
    small = seeded_batches(dataclasses.replace(spec, batch_size=3), 2, seed=1)
    big = seeded_batches(spec, 2, seed=2)
    for batch in (small[0], big[0], small[1], big[1]):
        assert ours.train_step(batch) == ref.train_step(batch)
    assert states_equal(ours.state_dict(), ref.state_dict())


# ------------------------------------------------------------------------------ checkpoints


def test_state_dict_round_trip_continues_identically() -> None:
    spec = double_dqn_spec(backend="torch")
    agent = DqnAgent(spec, 0)
    stream = Stream(15, 5)
    drive(agent, stream, 300)
    saved, saved_stream = agent.state_dict(), copy.deepcopy(stream)
    actions, losses = drive(agent, stream, 150)  # the original goes on; the snapshot must not
    restored = DqnAgent(spec, 999)
    restored.load_state_dict(saved)
    assert saved["learner"]["adam_step"] == 300 - 31
    actions2, losses2 = drive(restored, saved_stream, 150)
    assert (actions2, losses2) == (actions, losses)
    assert states_equal(restored.learner.state_dict(), agent.learner.state_dict())
    assert restored.rng.bit_generator.state == agent.rng.bit_generator.state


@pytest.mark.parametrize("other", ["reference", "fast"])
def test_checkpoints_move_between_torch_and_the_other_backends(other: BackendName) -> None:
    """torch -> other and other -> torch mid-training: the loaded weights and Adam moments are
    the saved ones; continuing on the same transitions agrees exactly with the reference and
    within rounding with fast."""
    pairs: tuple[tuple[BackendName, BackendName], ...] = (("torch", other), (other, "torch"))
    for source, dest in pairs:
        a = DqnAgent(double_dqn_spec(backend=source), 0)
        drive(a, Stream(15, 5), 120)
        b = DqnAgent(double_dqn_spec(backend=dest), 1)
        b.load_state_dict(a.state_dict())
        assert states_equal(b.learner.state_dict(), a.learner.state_dict())
        stream = Stream(15, 9)
        a_actions, a_losses = drive(a, copy.deepcopy(stream), 40)
        b_actions, b_losses = drive(b, stream, 40)
        assert a_actions == b_actions
        if other == "reference":
            assert a_losses == b_losses
            assert states_equal(a.learner.state_dict(), b.learner.state_dict())
        else:
            assert max_state_diff(a.learner.state_dict(), b.learner.state_dict()) < 1e-5


def test_bad_checkpoints_are_refused_with_the_field_named() -> None:
    spec = double_dqn_spec(backend="torch")
    learner = TorchLearner(spec, init_params(spec, np.random.default_rng(0)))
    state = learner.state_dict()
    wrong = dict(state, exp_avg=state["exp_avg"][:-1])
    with pytest.raises(ValueError, match="exp_avg: expected 6 arrays"):
        learner.load_state_dict(wrong)  # type: ignore[arg-type]
    wrong = dict(state, online=[*state["online"][:2], np.zeros((3, 3)), *state["online"][3:]])
    with pytest.raises(ValueError, match=r"online\[2\]: shape"):
        learner.load_state_dict(wrong)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="adam_step"):
        learner.load_state_dict(dict(state, adam_step=-1))  # type: ignore[arg-type]
    assert states_equal(learner.state_dict(), state)  # refused loads leave it untouched


# ---------------------------------------------------------------------- selection and runs


def test_learner_backend_torch_is_selectable_in_the_configuration() -> None:
    cfg = resolve_config("C4", overrides=[("learner_backend", "torch")])
    spec = learner_spec(cfg)
    assert spec.backend == "torch"
    assert isinstance(DqnAgent(spec, 0).learner, TorchLearner)
    with pytest.raises(ValueError, match="learner_backend"):
        resolve_config("C4", overrides=[("learner_backend", "gpu")])
    with pytest.raises(ValueError, match="backend must be one of"):
        dataclasses.replace(spec, backend="gpu")  # type: ignore[arg-type]


RUN_OVERRIDES = [("rounds", 3), ("max_ticks", 300), ("seed", 3)]
EXPORTS = ("records.csv", "ticks.csv", "llm_calls.jsonl", "llm_transcripts.jsonl")


def _run(tmp: Path, backend: str) -> Path:
    cfg = resolve_config("C4", overrides=[*RUN_OVERRIDES, ("learner_backend", backend)])
    out = tmp / backend
    write_run(out, run_experiment(cfg, StubPolicyWriter(seed=cfg.seed), "torch-eq"))
    return out


def test_a_whole_c4_run_on_torch_is_the_reference_run_byte_for_byte(tmp_path: Path) -> None:
    """In-process C4 (K = 3, T_max = 300, N = 3, stub LLM): every export of the torch run equals
    the reference run's byte for byte. Against numpy `fast` the robots' steps are the same here
    (ticks.csv equal) but each round's mean_loss differs in the 7th-8th digit: float32 rounding
    of a different matmul; tests/unit/test_learning.py explains why such runs diverge eventually."""
    runs = {backend: _run(tmp_path, backend) for backend in ("torch", "reference", "fast")}
    for name in EXPORTS:
        assert (runs["torch"] / name).read_bytes() == (runs["reference"] / name).read_bytes(), name
    assert (runs["torch"] / "ticks.csv").read_bytes() == (runs["fast"] / "ticks.csv").read_bytes()
    ours = list(csv.DictReader((runs["torch"] / "records.csv").open()))
    fast = list(csv.DictReader((runs["fast"] / "records.csv").open()))
    assert len(ours) == len(fast) == 9  # 3 robots x 3 rounds
    for a, b in zip(ours, fast, strict=True):
        differing = {k for k in a if a[k] != b[k]}
        assert differing <= {"mean_loss"}, differing
        assert float(a["mean_loss"]) == pytest.approx(float(b["mean_loss"]), rel=1e-5)
