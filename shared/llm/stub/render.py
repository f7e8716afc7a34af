"""Turn a reply object into text: the personality's output style, and each fault kind's damage."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from shared.llm.stub.personality import Personality
from shared.policy.schema import NUMERIC_FIELDS, POLICY_FIELDS, POLICY_RANGES

_LEADS = (
    "Based on the {mode} advice, I updated the policy.",
    "Following {mode}, here is my proposal.",
    "I considered the history and the {mode} advice.",
)
_TAILS = (
    "All values stay within the schema ranges.",
    "This should keep the local DQN stable while improving the finish tick.",
    "Let me know the outcome of the next round.",
)
_APOLOGIES = (
    "I'm sorry, but I can't produce a policy for this request right now.",
    "I apologize, I am unable to complete this task. Please try again later.",
    "As an AI language model, I cannot control physical robots.",
)


def _choice(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    return options[int(rng.integers(len(options)))]


def json_body(obj: dict[str, Any], persona: Personality) -> str:
    return json.dumps(obj, indent=persona.indent)


def python_body(obj: dict[str, Any]) -> str:
    """A Python dict literal (single quotes, True, None): what some models print instead of JSON."""
    literal = {**obj, "within_ranges": True, "notes": None}
    return "{" + ", ".join(f"{key!r}: {value!r}" for key, value in literal.items()) + "}"


def styled(body: str, persona: Personality, stage: str, mode: str, rng: np.random.Generator) -> str:
    """Wrap a body as this model habitually does: bare, fenced with prose, or prefixed."""
    if persona.style == "fenced":
        lead = _choice(rng, _LEADS).format(mode=mode)
        return f"{lead}\n\n```json\n{body}\n```\n\n{_choice(rng, _TAILS)}"
    if persona.style == "prefixed":
        kind = "initial" if stage == "init" else "refined"
        return f"Here is the {kind} policy:\n{body}"
    return body


def with_prose(text: str, mode: str, rng: np.random.Generator) -> str:
    """The prose fault: chatty reasoning before and after the (still recoverable) object."""
    before = (
        "Sure! Let me reason about this step by step.\n\n"
        f"1. The advice for this round is {mode}, so I weigh it against the history.\n"
        "2. Long steps help far from the goal, but overshoot near it.\n"
        "3. Turning when misaligned avoids wasted forward moves.\n\n"
        "Final answer (the policy):\n"
    )
    after = _choice(
        rng,
        (
            "\n\nLet me know if you want a more conservative variant. (Values rounded.)",
            "\n\nNote: I could not run the simulation myself, so treat these as estimates.",
            "\n\nI hope this helps! Feel free to ask for a different trade-off.",
        ),
    )
    return before + text + after


def drop_fields(obj: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """The missing_fields fault: leave out 1 to 4 of the nine policy fields."""
    count = int(rng.integers(1, 5))
    dropped = {POLICY_FIELDS[int(i)] for i in rng.choice(len(POLICY_FIELDS), count, replace=False)}
    return {key: value for key, value in obj.items() if key not in dropped}


def push_out_of_range(obj: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """The out_of_range fault: 1 to 3 numbers strictly outside their range (negative, huge,
    or just past the top)."""
    out = dict(obj)
    count = int(rng.integers(1, 4))
    for i in rng.choice(len(NUMERIC_FIELDS), count, replace=False):
        name = NUMERIC_FIELDS[int(i)]
        lo, hi = POLICY_RANGES[name]
        how = int(rng.integers(3))
        if how == 0:
            value = -float(rng.uniform(0.1, 5.0)) * hi
        elif how == 1:
            value = hi * 10.0 ** float(rng.uniform(1.0, 6.0))
        else:
            value = hi + float(rng.uniform(0.1, 1.0)) * (hi - lo)
        out[name] = round(value, 3)
    return out


def garbage(
    obj: dict[str, Any], persona: Personality, stage: str, mode: str, rng: np.random.Generator
) -> str:
    """The garbage fault: nothing a parser can turn into a dict."""
    how = int(rng.integers(3))
    if how == 0:
        return _choice(rng, _APOLOGIES)
    if how == 1:
        return (
            f"I would set step_size to {obj.get('step_size')} and keep"
            f" {obj.get('near_misaligned')} when misaligned near the goal; the rest can stay."
        )
    body = json_body(obj, persona)
    cut = int(len(body) * float(rng.uniform(0.2, 0.8)))
    return styled(body[:cut], persona, stage, mode, rng).split("\n```\n")[0]
