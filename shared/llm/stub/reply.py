"""stub_reply: a pure, deterministic stand-in for F_M, the LLM policy writer of the paper.

Same (seed, model, messages, faults) => the same reply text, byte for byte, in any process: the
generators come from blake2b over a canonical JSON of the inputs, never from Python's hash().
[decision] The policy and its text use one stream derived from (seed, model, messages) only, and the
fault draw a second stream that also covers `faults`, so switching faults on changes how a reply
is broken, never which policy the model meant to write. A `table`-form refinement prompt is
first rewritten as the `full` form of the same prompt (`as_full_form`), so the form of the history
(`llm.prompt_history`) never changes a reply.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from shared.llm.stub.context import context_from, find_context
from shared.llm.stub.faults import NO_FAULTS, StubFaults
from shared.llm.stub.personality import personality_for
from shared.llm.stub.render import (
    drop_fields,
    garbage,
    json_body,
    push_out_of_range,
    python_body,
    styled,
    with_prose,
)
from shared.llm.stub.text import safe, text_fields
from shared.llm.stub.writer import write_policy
from shared.policy.prompts import as_full_form
from shared.policy.schema import Action


def _canonical(messages: Sequence[Mapping[str, str]]) -> list[dict[str, str]]:
    return [{str(k): v if isinstance(v, str) else str(v) for k, v in m.items()} for m in messages]


def stream(tag: str, payload: Any) -> np.random.Generator:
    """A generator seeded by blake2b over the canonical JSON of (tag, payload)."""
    text = json.dumps([tag, payload], sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    digest = hashlib.blake2b(text.encode("ascii"), digest_size=16).digest()
    return np.random.default_rng(int.from_bytes(digest, "big"))


def stub_reply(
    seed: int,
    model: str,
    messages: Sequence[Mapping[str, str]],
    faults: StubFaults = NO_FAULTS,
) -> str:
    """The reply text `model` would give to `messages` (an init or refine prompt with a context
    block), optionally broken by one seeded fault."""
    canonical = _canonical(as_full_form(messages))  # both history forms: one reply
    raw = find_context(canonical)
    if raw is not None and raw.get("stage") == "tick":
        return tick_reply(int(seed), model, canonical, raw)
    rng = stream("policy", [int(seed), model, canonical])
    ctx = context_from(raw)  # the block parsed once
    persona = personality_for(model)
    draft = write_policy(ctx, persona, rng)
    obj: dict[str, Any] = dict(draft.policy.as_dict())
    obj |= text_fields(ctx, persona, draft)
    mode = safe(ctx.mode or ("initialisation" if ctx.stage == "init" else "local history"))

    fault_rng = stream("fault", [int(seed), model, canonical, asdict(faults)])
    kind = faults.pick(fault_rng)
    if kind == "garbage":
        return garbage(obj, persona, ctx.stage, mode, fault_rng)
    if kind == "missing_fields":
        obj = drop_fields(obj, fault_rng)
    elif kind == "out_of_range":
        obj = push_out_of_range(obj, fault_rng)
    body = python_body(obj) if kind == "python_dict" else json_body(obj, persona)
    text = styled(body, persona, ctx.stage, mode, rng)
    return with_prose(text, mode, fault_rng) if kind == "prose" else text


TICK_DEVIATION = 0.1  # how often the stub's per-tick choice departs from its regional action


def tick_reply(seed: int, model: str, canonical: list[dict[str, str]], context: Mapping[str, Any]) -> str:
    """A per-tick action (the per-tick-LLM baseline): mostly the policy's regional action, now and
    then another one, as a model reasoning tick by tick would."""
    rng = stream("tick", [seed, model, canonical])
    names = [a.value for a in Action]
    action = str(context.get("regional_action") or "")
    if action not in names or rng.random() < TICK_DEVIATION:
        action = names[int(rng.integers(len(names)))]
    return json.dumps({"action": action})


def estimate_tokens(text: str) -> int:
    """Usage accounting for the stub: about four characters a token, at least 1 when non-empty."""
    return (len(text) + 3) // 4
