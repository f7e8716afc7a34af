"""The stub's policy writer: one function per refinement mode of SPEC section 4, plus init and C1.

Every function takes the seeded generator explicitly. Numbers it generates are clamped to the
prompt's ranges and rounded to the personality's decimals; policies it copies (KEEP_CURRENT,
ADOPT_BEST_SHARED, the picked fields of a hybrid) are passed through untouched.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import Any

import numpy as np

from shared.llm.stub.context import StubContext
from shared.llm.stub.personality import Personality
from shared.policy.schema import (
    DEFAULT_POLICY,
    NUMERIC_FIELDS,
    REGION_FIELDS,
    Action,
    Policy,
)

# [decision] Sensible actions per region: misaligned regions turn, near regions take small steps.
SENSIBLE_ACTIONS: Mapping[str, tuple[Action, ...]] = MappingProxyType(
    {
        "far_misaligned": (
            Action.TURN_AND_FORWARD,
            Action.TURN_ONLY,
            Action.TURN_AND_FORWARD_SMALL,
        ),
        "far_aligned": (Action.FORWARD, Action.TURN_AND_FORWARD),
        "near_misaligned": (Action.TURN_ONLY, Action.TURN_AND_FORWARD_SMALL),
        "near_aligned": (Action.FORWARD_SMALL, Action.TURN_AND_FORWARD_SMALL),
    }
)
FAR_REGIONS = ("far_misaligned", "far_aligned")
NEAR_REGIONS = ("near_misaligned", "near_aligned")
MAX_SMALL_STEP = 0.12  # a SMALL_MUTATION never moves a field more than this fraction of its range
MIN_EXPLORE_JUMP = 0.2  # EXPLORE_NEW aims at least this fraction of the range away


@dataclass(frozen=True)
class Draft:
    """A written policy, what it was derived from, and one clause saying what was done."""

    policy: Policy
    base: Policy | None
    did: str


def _updated(policy: Policy, changes: Mapping[str, Any]) -> Policy:
    """dataclasses.replace over a field-name mapping (numbers and actions alike)."""
    return replace(policy, **changes)


def _numbers(policy: Policy) -> dict[str, float]:
    return {name: float(getattr(policy, name)) for name in NUMERIC_FIELDS}


def _with_numbers(
    policy: Policy, values: Mapping[str, float], ctx: StubContext, persona: Personality
) -> Policy:
    """Clamp generated numbers to the prompt's ranges and round them as this model writes."""
    out: dict[str, float] = {}
    for name, value in values.items():
        lo, hi = ctx.ranges[name]
        out[name] = round(min(hi, max(lo, value)), persona.decimals)
    return _updated(policy, out)


def _candidates(region: str, ctx: StubContext) -> tuple[Action, ...]:
    sensible = tuple(a for a in SENSIBLE_ACTIONS[region] if a in ctx.actions)
    return sensible or ctx.actions


def _choice(rng: np.random.Generator, options: tuple[Action, ...]) -> Action:
    return options[int(rng.integers(len(options)))]


def _flip_one_action(policy: Policy, ctx: StubContext, rng: np.random.Generator) -> Policy:
    """Change one regional action to another sensible one (if the region has an alternative)."""
    region = REGION_FIELDS[int(rng.integers(len(REGION_FIELDS)))]
    others = tuple(a for a in _candidates(region, ctx) if a != getattr(policy, region))
    return _updated(policy, {region: _choice(rng, others)}) if others else policy


def _width(ctx: StubContext, name: str) -> float:
    lo, hi = ctx.ranges[name]
    return hi - lo


def initial_policy(ctx: StubContext, persona: Personality, rng: np.random.Generator) -> Draft:
    """init: the personality's preferred policy with seeded jitter; rarely one other action."""
    pref = _numbers(persona.preferred)
    values = {
        name: pref[name] + rng.normal(0.0, persona.init_noise * _width(ctx, name)) for name in NUMERIC_FIELDS
    }
    actions = {
        region: (
            getattr(persona.preferred, region)
            if getattr(persona.preferred, region) in ctx.actions
            else _choice(rng, _candidates(region, ctx))
        )
        for region in REGION_FIELDS
    }
    policy = _with_numbers(_updated(persona.preferred, actions), values, ctx, persona)
    if rng.random() < persona.action_flip_prob:
        policy = _flip_one_action(policy, ctx, rng)
    return Draft(policy, None, f"wrote a first policy in the {persona.label} style")


def small_mutation(
    policy: Policy,
    ctx: StubContext,
    persona: Personality,
    rng: np.random.Generator,
    scale: float = 1.0,
) -> Policy:
    """SMALL_MUTATION: a bounded nudge per field (slightly biased toward the model's taste),
    annealed over the experiment; rarely one regional action changes."""
    anneal = 1.0 - 0.5 * ctx.progress
    current, pref = _numbers(policy), _numbers(persona.preferred)
    values = {}
    for name in NUMERIC_FIELDS:
        width = _width(ctx, name)
        sigma = persona.mutation_scale * anneal * scale * width
        step = rng.normal(0.0, sigma) + persona.pull * (pref[name] - current[name])
        bound = min(2.0 * sigma, MAX_SMALL_STEP * width)
        values[name] = current[name] + float(np.clip(step, -bound, bound))
    mutated = _with_numbers(policy, values, ctx, persona)
    if rng.random() < persona.action_flip_prob * scale:
        mutated = _flip_one_action(mutated, ctx, rng)
    return mutated


def explore_new(policy: Policy, ctx: StubContext, persona: Personality, rng: np.random.Generator) -> Policy:
    """EXPLORE_NEW: every numeric field heads for a fresh point of its range, well away from the
    current value; each regional action is redrawn from the sensible ones with probability 1/2."""
    current = _numbers(policy)
    values = {}
    for name in NUMERIC_FIELDS:
        lo, hi = ctx.ranges[name]
        target = float(rng.uniform(lo, hi))
        for _ in range(8):  # bounded rejection keeps the draw count, hence the stream, fixed-ish
            if abs(target - current[name]) >= MIN_EXPLORE_JUMP * (hi - lo):
                break
            target = float(rng.uniform(lo, hi))
        values[name] = current[name] + persona.exploration_scale * (target - current[name])
    # A plausible writer keeps the near step no longer than the far step.
    values["near_step_size"] = min(values["near_step_size"], values["step_size"])
    actions = {
        region: _choice(rng, _candidates(region, ctx)) for region in REGION_FIELDS if rng.random() < 0.5
    }
    return _with_numbers(_updated(policy, actions), values, ctx, persona)


def hybrid(
    own: Policy, best: Policy, ctx: StubContext, persona: Personality, rng: np.random.Generator
) -> Policy:
    """HYBRID_WITH_BEST: per numeric field average or pick a side; far-region actions from the
    best shared policy (it got there fast), near-region actions from our own."""
    mine, theirs = _numbers(own), _numbers(best)
    picked: dict[str, float] = {}
    averaged: dict[str, float] = {}
    for name in NUMERIC_FIELDS:
        if rng.random() < persona.blend_prob:
            averaged[name] = 0.5 * (mine[name] + theirs[name])
        else:
            picked[name] = theirs[name] if rng.random() < 0.5 else mine[name]
    actions = {region: getattr(best, region) for region in FAR_REGIONS}
    actions |= {region: getattr(own, region) for region in NEAR_REGIONS}
    mixed = _updated(own, {**picked, **actions})
    return _with_numbers(mixed, averaged, ctx, persona) if averaged else mixed


def _toward(policy: Policy, target: Policy, weight: float, ctx: StubContext, persona: Personality) -> Policy:
    a, b = _numbers(policy), _numbers(target)
    values = {name: a[name] + weight * (b[name] - a[name]) for name in NUMERIC_FIELDS}
    actions = {region: getattr(target, region) for region in REGION_FIELDS}
    return _with_numbers(_updated(policy, actions), values, ctx, persona)


def own_history_step(
    current: Policy, ctx: StubContext, persona: Personality, rng: np.random.Generator
) -> Draft:
    """Mode null (C1: no board, no UCB): hill-climb on the robot's own history."""
    if not ctx.history:
        return Draft(small_mutation(current, ctx, persona, rng), current, "no history yet: nudged")
    last = ctx.history[-1]
    best = ctx.best_own
    if best is not None and (not last.success or last.finish_tick > best.finish_tick):
        back = _toward(current, best.policy, float(rng.uniform(0.5, 0.9)), ctx, persona)
        outcome = f"{last.finish_tick} ticks" if last.success else "a timeout"
        did = (
            f"round {last.round} gave {outcome}, worse than best own {best.finish_tick} ticks"
            f" (round {best.round}): moved back toward that policy"
        )
        return Draft(small_mutation(back, ctx, persona, rng, scale=0.5), current, did)
    prev = ctx.history[-2] if len(ctx.history) >= 2 else None
    if (
        prev is not None
        and prev.policy is not None
        and last.success
        and (not prev.success or last.finish_tick < prev.finish_tick)
    ):
        # The last change helped: continue part of the way in the same direction.
        ahead = _numbers(current)
        behind = _numbers(prev.policy)
        push = float(rng.uniform(0.3, 0.7))
        values = {n: ahead[n] + push * (ahead[n] - behind[n]) for n in NUMERIC_FIELDS}
        stepped = _with_numbers(current, values, ctx, persona)
        did = f"round {last.round} improved to {last.finish_tick} ticks: kept going that way"
        return Draft(small_mutation(stepped, ctx, persona, rng, scale=0.5), current, did)
    did = f"round {last.round} matched the best so far: small local search"
    return Draft(small_mutation(current, ctx, persona, rng), current, did)


def write_policy(ctx: StubContext, persona: Personality, rng: np.random.Generator) -> Draft:
    """Dispatch on stage and UCB mode; a refine call without a current policy uses the best own,
    else the default policy, as its starting point."""
    if ctx.stage == "init":
        return initial_policy(ctx, persona, rng)
    current = ctx.current_policy or (ctx.best_own.policy if ctx.best_own else DEFAULT_POLICY)
    shared = ctx.best_shared
    if ctx.mode == "KEEP_CURRENT":
        return Draft(current, current, "kept the current policy unchanged")
    if ctx.mode == "ADOPT_BEST_SHARED":
        if shared is None:
            return Draft(current, current, "no best shared policy yet: kept the current one")
        return Draft(
            shared.policy,
            current,
            f"adopted {shared.robot_id}'s best shared policy ({shared.finish_tick} ticks)",
        )
    if ctx.mode == "SMALL_MUTATION":
        return Draft(small_mutation(current, ctx, persona, rng), current, "nudged the numbers")
    if ctx.mode == "EXPLORE_NEW":
        return Draft(explore_new(current, ctx, persona, rng), current, "explored a distant policy")
    if ctx.mode == "HYBRID_WITH_BEST":
        if shared is None:
            mutated = small_mutation(current, ctx, persona, rng)
            return Draft(mutated, current, "no best shared policy yet: nudged instead")
        return Draft(
            hybrid(current, shared.policy, ctx, persona, rng),
            current,
            f"blended ours with {shared.robot_id}'s best shared policy",
        )
    return own_history_step(current, ctx, persona, rng)
