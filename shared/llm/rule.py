"""The rule-based advisor: a scripted policy writer in the LLM's place (issue #23, a baseline).

The closest published peer (arXiv 2503.13553) found a rule-based controller with the LLM's inputs
and schedule beating the LLM; this is that baseline here. It reads exactly what the LLM reads --
the prompt's data (`LlmRequest.context`, shared/policy/context.py: the history H_i^k, the current
policy, the board B^k, the UCB advice z_i^{k+1}, the ranges) -- at the same round boundaries, and
writes its policy as a JSON reply that goes through the same parse / sanitize path and is recorded
as the same llm_calls.jsonl row. It is pure and deterministic: the same data and seed give the
same reply, in any process.

Unlike the deterministic stub (shared/llm/stub/), which impersonates an LLM -- it parses the
rendered prompt text, writes in a model's "personality", can inject faults and is served over HTTP
like a real model -- this advisor makes no claim to be an LLM: it is the documented rule below
(RULE_VERSION), the same for every model name.

The rule (docs/llms.md#the-rule-based-advisor), per stage and advice mode:

- init: DEFAULT_POLICY with step_size, near_step_size and max_turn_deg at the upper bounds of the
  robot's ranges (the movement lower bound L assumes the largest step; turning at the largest rate
  aligns fastest).
- KEEP_CURRENT: the current policy.
- ADOPT_BEST_SHARED: the board's best shared policy; without one the robot's own best, else current.
- SMALL_MUTATION: one numeric field moves by MUTATION_FRACTION of its range, toward speed when the
  last round reached the goal and toward caution when it timed out (speed = larger step_size,
  near_step_size, max_turn_deg and align_threshold_deg, smaller near_distance); the field cycles
  with the policy round (round 2: step_size, round 3: near_step_size, ...), the next one in the
  cycle when it already sits at the bound it would move past.
- EXPLORE_NEW: every numeric field drawn uniformly from its range by a generator seeded with
  blake2b(seed, robot, policy round); the regional actions are kept.
- HYBRID_WITH_BEST: numeric fields the midpoint of the current policy and the best shared one
  (without one: the robot's own best, else current), regional actions the best shared policy's.
- no advice (UCB off): SMALL_MUTATION applied to the robot's own best policy (current without one):
  a hill climb from the best point found so far.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from shared.llm.writers import LlmRequest, LlmResponse
from shared.policy.schema import DEFAULT_POLICY, NUMERIC_FIELDS, POLICY_FIELDS, POLICY_RANGES, REGION_FIELDS
from shared.robot.ucb import Arm

RULE_VERSION = "crossllm rule v1"
"""Names the rule in every reply, the records' texts and the report; bump it when the rule changes."""
MUTATION_FRACTION = 0.1
"""SMALL_MUTATION moves one field by this share of its range (0.25 for step_size in [0.5, 3])."""
SPEED_SIGN: Mapping[str, int] = {
    "step_size": 1, "near_step_size": 1, "max_turn_deg": 1, "align_threshold_deg": 1, "near_distance": -1,
}  # fmt: skip
"""The direction of each numeric field that makes a round faster (fewer ticks to the goal)."""

Numbers = dict[str, Any]


class RuleInputError(ValueError):
    """The request carries no usable prompt data (a failed call, as an unreachable LLM is)."""


def _ranges(context: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    raw = context.get("ranges") or {}
    out = {}
    for name in NUMERIC_FIELDS:
        lo, hi = raw.get(name, POLICY_RANGES[name])
        out[name] = (float(lo), float(hi))
    return out


def _policy(value: Any) -> Numbers | None:
    """A policy dict of the context (current_policy, or a best record's `policy`), or None."""
    if isinstance(value, Mapping) and all(name in value for name in POLICY_FIELDS):
        return {name: value[name] for name in POLICY_FIELDS}
    return None


def _best(context: Mapping[str, Any], key: str) -> Numbers | None:
    record = context.get(key)
    return _policy(record.get("policy")) if isinstance(record, Mapping) else None


def _clamp(value: float, bounds: tuple[float, float]) -> float:
    return round(min(bounds[1], max(bounds[0], float(value))), 6)


def init_policy(ranges: Mapping[str, tuple[float, float]]) -> Numbers:
    """DEFAULT_POLICY moving and turning as fast as the ranges allow."""
    policy = DEFAULT_POLICY.as_dict()
    for name in ("step_size", "near_step_size", "max_turn_deg"):
        policy[name] = ranges[name][1]
    return policy


def mutate(
    policy: Numbers, ranges: Mapping[str, tuple[float, float]], policy_round: int, faster: bool
) -> tuple[Numbers, str]:
    """SMALL_MUTATION: one field, by MUTATION_FRACTION of its range, toward speed (`faster`) or caution."""
    out = dict(policy)
    first = (policy_round - 2) % len(NUMERIC_FIELDS)
    for offset in range(len(NUMERIC_FIELDS)):
        name = NUMERIC_FIELDS[(first + offset) % len(NUMERIC_FIELDS)]
        lo, hi = ranges[name]
        step = MUTATION_FRACTION * (hi - lo) * SPEED_SIGN[name] * (1 if faster else -1)
        old = _clamp(out[name], ranges[name])
        new = _clamp(old + step, ranges[name])
        if new != old:
            out[name] = new
            return out, f"{name} {old:g} -> {new:g} ({'toward speed' if faster else 'toward caution'})"
    return out, "every field at its bound: unchanged"


def _draw(seed: int, robot_id: str, policy_round: int) -> np.random.Generator:
    text = json.dumps(["rule-explore", int(seed), str(robot_id), int(policy_round)], separators=(",", ":"))
    digest = hashlib.blake2b(text.encode("ascii"), digest_size=16).digest()
    return np.random.default_rng(int.from_bytes(digest, "big"))


def explore(policy: Numbers, ranges: Mapping[str, tuple[float, float]], rng: np.random.Generator) -> Numbers:
    """EXPLORE_NEW: numeric fields uniform in their ranges (in NUMERIC_FIELDS order), actions kept."""
    out = dict(policy)
    for name in NUMERIC_FIELDS:
        lo, hi = ranges[name]
        out[name] = _clamp(rng.uniform(lo, hi), ranges[name])
    return out


def hybrid(own: Numbers, shared: Numbers, ranges: Mapping[str, tuple[float, float]]) -> Numbers:
    """HYBRID_WITH_BEST: numeric midpoints of the two policies, the shared policy's actions."""
    out = {
        name: _clamp((float(own[name]) + float(shared[name])) / 2.0, ranges[name]) for name in NUMERIC_FIELDS
    }
    out.update({name: shared[name] for name in REGION_FIELDS})
    return out


def rule_policy(context: Mapping[str, Any], seed: int) -> tuple[Numbers, str]:
    """The rule's policy for one prompt's data, and a one-line note of what it did (the reply's
    rationale). RuleInputError when the data is not a policy prompt's."""
    stage = context.get("stage")
    ranges = _ranges(context)
    if stage == "init":
        return init_policy(ranges), "init: the default policy at full speed"
    if stage != "refine":
        raise RuleInputError(f"the rule-based advisor writes init and refine policies, not stage {stage!r}")
    current = _policy(context.get("current_policy"))
    if current is None:
        raise RuleInputError("refinement data without a complete current_policy")
    policy_round = int(context.get("policy_round") or 2)
    history = context.get("history") or []
    last = history[-1] if history and isinstance(history[-1], Mapping) else {}
    succeeded = bool(last.get("success"))
    own, shared = _best(context, "best_own"), _best(context, "best_shared")
    mode = context.get("mode")
    if mode == Arm.KEEP_CURRENT:
        return current, "KEEP_CURRENT: the current policy"
    if mode == Arm.ADOPT_BEST_SHARED:
        source = "best shared" if shared else "own best" if own else "current (no best yet)"
        return dict(shared or own or current), f"ADOPT_BEST_SHARED: the {source} policy"
    if mode == Arm.SMALL_MUTATION:
        policy, note = mutate(current, ranges, policy_round, succeeded)
        return policy, f"SMALL_MUTATION: {note}"
    if mode == Arm.EXPLORE_NEW:
        rng = _draw(seed, str(context.get("robot_id")), policy_round)
        return explore(current, ranges, rng), "EXPLORE_NEW: numeric fields drawn uniformly, actions kept"
    if mode == Arm.HYBRID_WITH_BEST:
        partner = shared or own
        if partner is None:
            return current, "HYBRID_WITH_BEST: no best yet, the current policy"
        return hybrid(current, partner, ranges), "HYBRID_WITH_BEST: numeric midpoints, the best's actions"
    if mode is None:
        policy, note = mutate(own or current, ranges, policy_round, succeeded)
        return policy, f"no advice: hill climb from {'own best' if own else 'current'}: {note}"
    raise RuleInputError(f"unknown advice mode {mode!r}")


def rule_reply(context: Mapping[str, Any], seed: int) -> str:
    """The reply text: one JSON object, the schema's keys, the texts naming the rule."""
    policy, note = rule_policy(context, seed)
    text = f"{RULE_VERSION}; {note}"
    reply = {
        **policy,
        "mission": f"reach goal {context.get('goal')} ({RULE_VERSION})",
        "rationale": text,
        "expected_dqn_improvement": "none claimed: a scripted rule",
        "cross_llm_summary": text,
    }
    return json.dumps(reply, separators=(",", ":"))


class RulePolicyWriter:
    """The rule-based advisor behind the PolicyWriter seam (thread-safe: it keeps no state)."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)

    def complete(self, request: LlmRequest) -> LlmResponse:
        """The rule's reply, spending no tokens; a request without its data is a failed call."""
        if request.context is None:
            return LlmResponse(text=None, error="rule advisor: the request carries no prompt data")
        try:
            text = rule_reply(request.context, self.seed)
        except (RuleInputError, KeyError, TypeError, ValueError) as exc:
            return LlmResponse(text=None, error=f"rule advisor: {exc}")
        return LlmResponse(text=text, prompt_tokens=0, completion_tokens=0)
