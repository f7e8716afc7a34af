"""The fast backends against the float64 reference over long runs (the module fixture reference_runs
takes ~12 s idle and overruns the 30 s unit bound on a loaded machine), and the equivalence check
catching a changed rule."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest

import shared.learning.fast as fast_module
from shared.learning import (
    DqnAgent,
    LearnerSpec,
    double_dqn_spec,
)
from shared.learning.network import Array
from tests.helpers import EQUIV_STEPS, EQUIV_TOL_F64, PRESETS, max_param_diff, run_agent

_PAPER_DOUBLE_TARGET = fast_module.double_dqn_target


@pytest.fixture(scope="module")
def reference_runs() -> dict[str, tuple[DqnAgent, list[int]]]:
    """Reference-backend float64 runs, shared by the equivalence and the mutation tests."""
    return {
        name: run_agent(dataclasses.replace(make(backend="reference"), dtype="float64"), EQUIV_STEPS)
        for name, make in PRESETS.items()
    }


def equivalent(spec: LearnerSpec, reference: tuple[DqnAgent, list[int]], tol: float) -> tuple[bool, float]:
    ref_agent, ref_actions = reference
    agent, actions = run_agent(spec, EQUIV_STEPS)
    diff = max_param_diff(agent, ref_agent)
    return actions == ref_actions and diff <= tol, diff


@pytest.mark.parametrize("name", PRESETS)
def test_fast_and_reference_backends_are_equivalent(
    name: str, reference_runs: dict[str, tuple[DqnAgent, list[int]]]
) -> None:
    """Same seed, same closed-loop stream, 2,000 steps: same actions, same weights.

    Compared in float64, where the two backends' different (both correct) roundings stay
    at ~1e-14. In float32 they drift apart after ~1,000 updates: a ReLU pre-activation
    within rounding of zero lands on opposite sides in the two backends, the gradients of
    that unit then differ by O(1), and Adam's normalised steps carry it on (see below).
    """
    spec = dataclasses.replace(PRESETS[name](backend="fast"), dtype="float64")
    ok, diff = equivalent(spec, reference_runs[name], EQUIV_TOL_F64)
    assert ok, f"max abs weight diff {diff:.3g}"
    assert reference_runs[name][0].updates == EQUIV_STEPS - 31


def _target_without_prior(
    q_next_online: Array,
    q_next_target: Array,
    next_priors: Array,
    rewards: Array,
    dones: Array,
    gamma: float,
    beta: float,
) -> Array:
    return _PAPER_DOUBLE_TARGET(
        q_next_online, q_next_target, np.zeros_like(next_priors), rewards, dones, gamma, beta
    )


def _target_with_bias_in_value(
    q_next_online: Array,
    q_next_target: Array,
    next_priors: Array,
    rewards: Array,
    dones: Array,
    gamma: float,
    beta: float,
) -> Array:
    a_star = np.argmax(q_next_online + beta * next_priors, axis=1)
    biased = (q_next_target + beta * next_priors)[np.arange(len(a_star)), a_star]
    y: Array = rewards + gamma * (1.0 - dones) * biased
    return y


@pytest.mark.parametrize("variant", [_target_without_prior, _target_with_bias_in_value])
def test_equivalence_check_catches_a_rule_change(
    variant: Callable[..., Array],
    reference_runs: dict[str, tuple[DqnAgent, list[int]]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(fast_module, "double_dqn_target", variant)
    spec = dataclasses.replace(double_dqn_spec(backend="fast"), dtype="float64")
    ok, diff = equivalent(spec, reference_runs["double"], EQUIV_TOL_F64)
    assert not ok
    assert diff > 1e-3
