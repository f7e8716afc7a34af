"""The LLM's advice as a person watching a run sees it (issue #23 item 5): what each robot's
latest reply said (its summary and rationale, as installed), the mode it was asked under, whether
it was taken (the parse result) and what it changed in the policy. `crossllm watch` prints it
(`advice_line`), the live view shows it (crossllm/view/state).

Everything comes from the robot's PolicyReady, which carries the installed policy and texts: what
is shown is what the robot runs, not a re-parse of the raw reply.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from contracts import messages as m

PARSE_RESULTS: dict[str, str] = {
    "llm": "parsed",
    "default": "no LLM (default policy)",
    "fallback_default": "not usable: default policy",
    "fallback_previous": "not usable: previous policy kept",
}
"""PolicyReady.source as the parse result of the reply behind it."""


def policy_values(policy: m.PolicyFields | None) -> dict[str, Any] | None:
    return None if policy is None else policy.model_dump(exclude={"schema_version"})


def policy_diff(old: Mapping[str, Any] | None, new: Mapping[str, Any] | None) -> list[tuple[str, Any, Any]]:
    """(field, old, new) for each policy field that changed, in the policy's field order; none
    before there is a previous policy to compare with."""
    if old is None or new is None:
        return []
    return [(name, old.get(name), value) for name, value in new.items() if old.get(name) != value]


def shorten(text: str, limit: int) -> str:
    """`text` on one line, control characters out, at most `limit` characters (… when cut)."""
    flat = " ".join("".join(c if c.isprintable() else " " for c in text).split())
    return flat if len(flat) <= limit else flat[: max(0, limit - 1)] + "…"


def _value(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def diff_text(diff: list[tuple[str, Any, Any]]) -> str:
    return ", ".join(f"{name} {_value(old)} → {_value(new)}" for name, old, new in diff)


def advice_line(msg: m.PolicyReady, previous: Mapping[str, Any] | None, width: int = 160) -> str:
    """One robot's advice in plain text: policy round, mode, parse result, its texts (each cut to
    `width` characters) and the policy diff against the previous policy."""
    mode = f" ({msg.mode})" if msg.mode else ""
    parts = [f"{msg.robot_id} policy {msg.round}{mode}: {PARSE_RESULTS.get(msg.source, msg.source)}"]
    if msg.summary:
        parts.append(f"summary: {shorten(msg.summary, width)}")
    if msg.rationale:
        parts.append(f"rationale: {shorten(msg.rationale, width)}")
    diff = policy_diff(previous, policy_values(msg.policy))
    if previous is not None and msg.policy is not None:
        parts.append(f"changes: {diff_text(diff)}" if diff else "changes: none")
    return shorten(" | ".join(parts), 20 * width)
