"""Per-model "personalities" of the stub LLM: what policy a model likes to write and how.

The paper pairs robot i with Llama-3.3-70B-Instruct, Phi-4 and Llama-3.1-70B-Instruct (SPEC
section 1). [decision] The stub gives those three distinct, sensible navigating habits; any other
model name gets a personality derived from a stable hash of the name, so any roster works.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np

from shared.policy.schema import Action, Policy

OutputStyle = Literal["bare", "fenced", "prefixed"]
OUTPUT_STYLES: tuple[OutputStyle, ...] = ("bare", "fenced", "prefixed")


@dataclass(frozen=True)
class Personality:
    """How one model writes policies: its preferred theta and its habits."""

    label: str
    """A short description used in the text fields, e.g. "aggressive sprinter"."""
    preferred: Policy
    """The policy this model gravitates to (init centre, target of its mutation bias)."""
    init_noise: float
    """Std of the initialisation jitter, as a fraction of each numeric range."""
    mutation_scale: float
    """Std of a SMALL_MUTATION step, as a fraction of each numeric range."""
    exploration_scale: float
    """EXPLORE_NEW moves this fraction of the way to a fresh random point in range (0..1)."""
    pull: float
    """Fraction of the gap to `preferred` a mutation closes: the model's bias."""
    action_flip_prob: float
    """Chance that a SMALL_MUTATION changes one regional action."""
    blend_prob: float
    """HYBRID_WITH_BEST: chance a numeric field is averaged rather than picked from one side."""
    decimals: int
    """Numbers the model writes are rounded to this many decimals."""
    style: OutputStyle
    """bare JSON, a ```json fence with prose around it, or a "Here is ..." prefix."""
    indent: int | None
    """JSON indentation of the reply (None = one line)."""


# The three paper models: aggressive long steps, cautious short ones, and a balanced middle.
PAPER_PERSONALITIES: Mapping[str, Personality] = MappingProxyType(
    {
        "Llama-3.3-70B-Instruct": Personality(
            label="aggressive sprinter",
            preferred=Policy(
                step_size=2.6,
                near_step_size=0.6,
                max_turn_deg=45.0,
                align_threshold_deg=15.0,
                near_distance=4.0,
                far_misaligned=Action.TURN_AND_FORWARD,
                far_aligned=Action.FORWARD,
                near_misaligned=Action.TURN_AND_FORWARD_SMALL,
                near_aligned=Action.FORWARD_SMALL,
            ),
            init_noise=0.05,
            mutation_scale=0.07,
            exploration_scale=0.95,
            pull=0.10,
            action_flip_prob=0.15,
            blend_prob=0.3,
            decimals=2,
            style="fenced",
            indent=2,
        ),
        "Phi-4": Personality(
            label="cautious planner",
            preferred=Policy(
                step_size=1.2,
                near_step_size=0.3,
                max_turn_deg=20.0,
                align_threshold_deg=6.0,
                near_distance=7.0,
                far_misaligned=Action.TURN_ONLY,
                far_aligned=Action.FORWARD,
                near_misaligned=Action.TURN_ONLY,
                near_aligned=Action.FORWARD_SMALL,
            ),
            init_noise=0.03,
            mutation_scale=0.04,
            exploration_scale=0.7,
            pull=0.05,
            action_flip_prob=0.08,
            blend_prob=0.7,
            decimals=3,
            style="bare",
            indent=None,
        ),
        "Llama-3.1-70B-Instruct": Personality(
            label="balanced navigator",
            preferred=Policy(
                step_size=1.8,
                near_step_size=0.5,
                max_turn_deg=30.0,
                align_threshold_deg=10.0,
                near_distance=5.0,
                far_misaligned=Action.TURN_AND_FORWARD,
                far_aligned=Action.FORWARD,
                near_misaligned=Action.TURN_ONLY,
                near_aligned=Action.TURN_AND_FORWARD_SMALL,
            ),
            init_noise=0.04,
            mutation_scale=0.055,
            exploration_scale=0.85,
            pull=0.08,
            action_flip_prob=0.12,
            blend_prob=0.5,
            decimals=2,
            style="prefixed",
            indent=2,
        ),
    }
)

_LABELS = (
    "bold explorer",
    "steady walker",
    "careful aligner",
    "quick turner",
    "methodical planner",
)


def _name_rng(model: str) -> np.random.Generator:
    digest = hashlib.blake2b(f"crossllm-stub-personality:{model}".encode(), digest_size=8).digest()
    return np.random.default_rng(int.from_bytes(digest, "big"))


def _pick(rng: np.random.Generator, options: tuple[Action, ...]) -> Action:
    return options[int(rng.integers(len(options)))]


def derived_personality(model: str) -> Personality:
    """A sensible navigator drawn from a stable hash of the model name (same name, same habits)."""
    rng = _name_rng(model)
    preferred = Policy(
        step_size=round(float(rng.uniform(1.0, 2.8)), 2),
        near_step_size=round(float(rng.uniform(0.2, 0.8)), 2),
        max_turn_deg=round(float(rng.uniform(15.0, 50.0)), 1),
        align_threshold_deg=round(float(rng.uniform(4.0, 20.0)), 1),
        near_distance=round(float(rng.uniform(3.0, 8.0)), 1),
        far_misaligned=_pick(rng, (Action.TURN_AND_FORWARD, Action.TURN_ONLY, Action.TURN_AND_FORWARD_SMALL)),
        far_aligned=_pick(rng, (Action.FORWARD, Action.FORWARD, Action.TURN_AND_FORWARD)),
        near_misaligned=_pick(rng, (Action.TURN_ONLY, Action.TURN_AND_FORWARD_SMALL)),
        near_aligned=_pick(rng, (Action.FORWARD_SMALL, Action.TURN_AND_FORWARD_SMALL)),
    )
    return Personality(
        label=_LABELS[int(rng.integers(len(_LABELS)))],
        preferred=preferred,
        init_noise=round(float(rng.uniform(0.02, 0.06)), 3),
        mutation_scale=round(float(rng.uniform(0.03, 0.07)), 3),
        exploration_scale=round(float(rng.uniform(0.7, 1.0)), 3),
        pull=round(float(rng.uniform(0.03, 0.12)), 3),
        action_flip_prob=round(float(rng.uniform(0.05, 0.2)), 3),
        blend_prob=round(float(rng.uniform(0.2, 0.8)), 3),
        decimals=int(rng.integers(2, 4)),
        style=OUTPUT_STYLES[int(rng.integers(len(OUTPUT_STYLES)))],
        indent=(None, 2)[int(rng.integers(2))],
    )


def personality_for(model: str) -> Personality:
    """The paper models' fixed personalities; a name-derived one for any other model."""
    return PAPER_PERSONALITIES.get(model) or derived_personality(model)
