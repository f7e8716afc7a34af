"""The four text fields of a stub reply (SPEC section 2): short sentences naming the mode and
what changed. They never reach the tick loop; they only make the board read like real output."""

from __future__ import annotations

import re
from collections.abc import Mapping
from types import MappingProxyType

from shared.llm.stub.context import StubContext
from shared.llm.stub.personality import Personality
from shared.llm.stub.writer import Draft
from shared.policy.schema import NUMERIC_FIELDS, REGION_FIELDS, Policy

TEXT_LIMIT = 280  # < 300 characters per field
_UNSAFE = re.compile(r"[{}\[\]`<>\\]")  # no braces, fences or tags from the prompt in a reply

_EFFECTS: Mapping[tuple[str, bool], str] = MappingProxyType(
    {
        ("step_size", True): "cover the far region in fewer ticks",
        ("step_size", False): "overshoot less when it commits to FORWARD",
        ("near_step_size", True): "close the last patches faster",
        ("near_step_size", False): "stop on the goal patch instead of circling it",
        ("max_turn_deg", True): "realign with fewer turning ticks",
        ("max_turn_deg", False): "oscillate less around the goal bearing",
        ("align_threshold_deg", True): "spend fewer ticks turning",
        ("align_threshold_deg", False): "drift off the bearing less",
        ("near_distance", True): "switch to small steps earlier and overshoot less",
        ("near_distance", False): "keep long steps for longer",
    }
)


def safe(text: str) -> str:
    """Strip characters a prompt could use to smuggle structure into a reply."""
    return _UNSAFE.sub("", text)


def _cap(text: str) -> str:
    return text if len(text) <= TEXT_LIMIT else text[: TEXT_LIMIT - 3].rstrip() + "..."


def _changes(base: Policy | None, new: Policy) -> list[tuple[str, str]]:
    """(field, "old->new") for every changed field, largest relative numeric change first."""
    if base is None:
        return []
    numeric = []
    for name in NUMERIC_FIELDS:
        old, value = float(getattr(base, name)), float(getattr(new, name))
        if old != value:
            numeric.append((abs(value - old) / max(abs(old), 1e-9), name, f"{old:g}->{value:g}"))
    numeric.sort(key=lambda item: -item[0])
    actions = [
        (name, f"{getattr(base, name).value}->{getattr(new, name).value}")
        for name in REGION_FIELDS
        if getattr(base, name) != getattr(new, name)
    ]
    return [(name, change) for _, name, change in numeric] + actions


def _mission(ctx: StubContext, persona: Personality) -> str:
    gx, gy = ctx.goal
    away = f" from {ctx.start_distance:.1f} patches away" if ctx.start_distance is not None else ""
    return (
        f"{safe(ctx.robot_id)}, the {persona.label}: reach the goal patch ({gx:g}, {gy:g}){away}"
        f" in as few ticks as possible; policy for round {ctx.policy_round}/{ctx.rounds_total}."
    )


def _rationale(ctx: StubContext, draft: Draft, changes: list[tuple[str, str]]) -> str:
    mode = ctx.mode or ("INIT" if ctx.stage == "init" else "LOCAL_HISTORY")
    p = draft.policy
    if ctx.stage == "init":
        detail = (
            f"step {p.step_size:g}, near step {p.near_step_size:g}, turn {p.max_turn_deg:g} deg,"
            f" align {p.align_threshold_deg:g} deg, near within {p.near_distance:g}."
        )
    elif changes:
        detail = "Changed " + ", ".join(f"{n} {c}" for n, c in changes[:4]) + "."
    else:
        detail = "No field changed."
    return f"{safe(mode)}: {safe(draft.did)}. {detail}"


def _expected(ctx: StubContext, draft: Draft, changes: list[tuple[str, str]]) -> str:
    p = draft.policy
    if ctx.stage == "init":
        return (
            f"A clear regional prior gives the DQN a head start: {p.far_aligned.value} far away,"
            f" {p.near_aligned.value} near the goal; it should fine-tune around them."
        )
    if not changes:
        return "Same policy features, so the DQN prior stays stable and its Q-values keep settling."
    name, change = changes[0]
    if name in REGION_FIELDS:
        return (
            f"The {name} prior is now {getattr(p, name).value}; the DQN sees it in its one-hot"
            " input and should follow it where it helps."
        )
    assert draft.base is not None  # changes are only listed against a base
    grew = float(getattr(p, name)) > float(getattr(draft.base, name))
    return f"With {name} {change}, the DQN should {_EFFECTS[(name, grew)]}."


def _cross(ctx: StubContext, draft: Draft) -> str:
    if ctx.stage == "init":
        return "First round: no shared information yet."
    if not ctx.board_on:
        best = ctx.best_own
        own = (
            f"best own so far {best.finish_tick} ticks in round {best.round}."
            if best is not None
            else "no successful round yet."
        )
        return f"No board (local history only); {own}"
    shared = ctx.best_shared
    if shared is None:
        return "The board has no successful policy yet; relying on our own rounds."
    verb = {
        "ADOPT_BEST_SHARED": "adopted it",
        "HYBRID_WITH_BEST": "blended it with ours",
    }.get(ctx.mode or "", "kept our own line")
    return f"Board best: {safe(shared.robot_id or 'unknown')} in {shared.finish_tick} ticks; {verb}."


def text_fields(ctx: StubContext, persona: Personality, draft: Draft) -> dict[str, str]:
    """mission, rationale, expected_dqn_improvement, cross_llm_summary (each < 300 chars)."""
    changes = _changes(draft.base, draft.policy)
    return {
        "mission": _cap(_mission(ctx, persona)),
        "rationale": _cap(_rationale(ctx, draft, changes)),
        "expected_dqn_improvement": _cap(_expected(ctx, draft, changes)),
        "cross_llm_summary": _cap(_cross(ctx, draft)),
    }
