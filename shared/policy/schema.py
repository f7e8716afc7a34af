"""The policy theta = (m, rho) of SPEC section 2: schema, defaults, sanitizer and regional rule.

The paper (section III-B) bounds whatever the LLM writes by a schema: five numeric motion
parameters clamped to fixed ranges, four regional action preferences drawn from the action set.
Sanitizing starts from DEFAULT_POLICY and overwrites only the fields that validate.
"""

from __future__ import annotations

import math
import unicodedata
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from typing import Any


class Action(StrEnum):
    """The five action categories; this order is the DQN output order and the one-hot order."""

    FORWARD = "FORWARD"
    FORWARD_SMALL = "FORWARD_SMALL"
    TURN_ONLY = "TURN_ONLY"
    TURN_AND_FORWARD = "TURN_AND_FORWARD"
    TURN_AND_FORWARD_SMALL = "TURN_AND_FORWARD_SMALL"

    @property
    def position(self) -> int:
        """Index in the action set (DQN output and one-hot order)."""
        return ACTIONS.index(self)


ACTIONS: tuple[Action, ...] = tuple(Action)
N_ACTIONS = len(ACTIONS)

NUMERIC_FIELDS: tuple[str, ...] = (
    "step_size",
    "near_step_size",
    "max_turn_deg",
    "align_threshold_deg",
    "near_distance",
)
REGION_FIELDS: tuple[str, ...] = ("far_misaligned", "far_aligned", "near_misaligned", "near_aligned")
POLICY_FIELDS: tuple[str, ...] = NUMERIC_FIELDS + REGION_FIELDS
TEXT_FIELDS: tuple[str, ...] = ("mission", "rationale", "expected_dqn_improvement", "cross_llm_summary")

# eq. (sanitizer ranges), paper section III-B: [lo, hi] per numeric field.
POLICY_RANGES: Mapping[str, tuple[float, float]] = {
    "step_size": (0.5, 3.0),
    "near_step_size": (0.01, 1.0),
    "max_turn_deg": (3.0, 60.0),
    "align_threshold_deg": (1.0, 45.0),
    "near_distance": (1.0, 10.0),
}
STEP_SIZE_MAX = POLICY_RANGES["step_size"][1]  # delta_max of the movement lower bound L_i
TEXT_FIELD_MAX_CHARS = 600


@dataclass(frozen=True)
class Policy:
    """theta = (m, rho): the numeric motion vector m and the regional action preferences rho."""

    step_size: float  # delta: FORWARD / TURN_AND_FORWARD translation
    near_step_size: float  # delta_near: the *_SMALL translations
    max_turn_deg: float  # omega: largest rotation per tick
    align_threshold_deg: float  # alpha: |e| <= alpha counts as aligned
    near_distance: float  # d_near: d <= d_near counts as near
    far_misaligned: Action
    far_aligned: Action
    near_misaligned: Action
    near_aligned: Action

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict: numbers as floats, actions by their paper names."""
        out = asdict(self)
        for name in REGION_FIELDS:
            out[name] = out[name].value
        return out

    def numeric_vector(self) -> tuple[float, float, float, float, float]:
        return (
            self.step_size,
            self.near_step_size,
            self.max_turn_deg,
            self.align_threshold_deg,
            self.near_distance,
        )


# SPEC section 2 [decision]: the default policy every sanitization starts from.
DEFAULT_POLICY = Policy(
    step_size=1.5,
    near_step_size=0.5,
    max_turn_deg=30.0,
    align_threshold_deg=10.0,
    near_distance=5.0,
    far_misaligned=Action.TURN_AND_FORWARD,
    far_aligned=Action.FORWARD,
    near_misaligned=Action.TURN_ONLY,
    near_aligned=Action.FORWARD_SMALL,
)


@dataclass(frozen=True)
class SanitizeReport:
    """What the sanitizer did to one recovered dict: nothing here is silent."""

    clamped: tuple[str, ...] = ()  # numeric fields outside their range, clamped to it
    defaulted: tuple[str, ...] = ()  # policy fields missing or invalid, kept from the base
    text: Mapping[str, str] = field(default_factory=dict)  # cleaned text fields that were present


def _as_number(value: Any) -> float | None:
    """A finite number from an int/float or a numeric string; bools and the rest are invalid.
    [decision] An integer beyond the double range is invalid like 1e999 (not finite as a double)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        try:
            number = float(value)
        except OverflowError:
            return None
    elif isinstance(value, str):
        try:
            number = float(value.strip())
        except ValueError:
            return None
    else:
        return None
    return number if math.isfinite(number) else None


def _as_action(value: Any) -> Action | None:
    if not isinstance(value, str):
        return None
    name = value.strip().upper().replace("-", "_").replace(" ", "_")
    try:
        return Action(name)
    except ValueError:
        return None


_DROPPED_CATEGORIES = frozenset({"Cc", "Cs"})  # control characters, lone surrogates (not UTF-8)


def clean_text(value: Any, limit: int = TEXT_FIELD_MAX_CHARS) -> str | None:
    """SPEC section 2 [decision]: strip control characters and cap a text field before any prompt.
    Lone surrogates (a JSON `\\ud800` escape) go too: they cannot be written as UTF-8. A value that
    is not a string is written as its str(), capped first; one too deep to print is empty."""
    if value is None:
        return None
    if isinstance(value, str):
        text = value
    else:
        try:
            text = str(value)[: limit * 4]
        except (RecursionError, ValueError, MemoryError):  # a 900-deep list; an int past 4300 digits
            text = ""
    text = "".join(" " if unicodedata.category(ch) in _DROPPED_CATEGORIES else ch for ch in text)
    text = " ".join(text.split())
    return text[:limit]


def _flatten(raw: Mapping[str, Any]) -> dict[str, Any]:
    """Accept the canonical flat schema, and the common nestings models produce."""
    flat: dict[str, Any] = {}
    for key in ("policy", "motion", "parameters", "regional_actions", "rho", "actions"):
        nested = raw.get(key)
        if isinstance(nested, Mapping):
            flat.update({str(k): v for k, v in nested.items()})
    flat.update({str(k): v for k, v in raw.items() if not isinstance(v, Mapping)})
    return flat


def sanitize_policy(
    raw: Mapping[str, Any], base: Policy = DEFAULT_POLICY, caps: PlatformCaps | None = None
) -> tuple[Policy, SanitizeReport]:
    """S[.] of eq. (refinement): start from `base` (DEFAULT_POLICY), overwrite fields that validate.

    Numbers out of range are clamped (and reported); missing or invalid fields keep `base`. With a
    platform (`caps`), the result is then clamped to it as well: a field it moves is reported as
    clamped too (a defaulted field the platform caps is in both lists).
    """
    flat = _flatten(raw)
    values: dict[str, Any] = {}
    clamped: list[str] = []
    defaulted: list[str] = []
    for name in NUMERIC_FIELDS:
        number = _as_number(flat.get(name))
        if number is None:
            defaulted.append(name)
            continue
        lo, hi = POLICY_RANGES[name]
        bounded = min(hi, max(lo, number))
        if bounded != number:
            clamped.append(name)
        values[name] = bounded
    for name in REGION_FIELDS:
        action = _as_action(flat.get(name))
        if action is None:
            defaulted.append(name)
            continue
        values[name] = action
    text = {name: t for name in TEXT_FIELDS if (t := clean_text(flat.get(name))) is not None}
    policy, capped = clamp_to_platform(replace(base, **values), caps)
    clamped += [name for name in capped if name not in clamped]
    return policy, SanitizeReport(tuple(clamped), tuple(defaulted), text)


@dataclass(frozen=True)
class PlatformCaps:
    """A robot platform's limits on its policy (issue #11): step_size and near_step_size at most
    max_step, max_turn_deg at most max_turn_deg. The defaults are the schema's own upper bounds."""

    max_step: float = POLICY_RANGES["step_size"][1]
    max_turn_deg: float = POLICY_RANGES["max_turn_deg"][1]

    def __post_init__(self) -> None:
        if not POLICY_RANGES["step_size"][0] <= self.max_step <= POLICY_RANGES["step_size"][1]:
            raise ValueError(f"platform max_step {self.max_step} is outside {POLICY_RANGES['step_size']}")
        if not POLICY_RANGES["max_turn_deg"][0] <= self.max_turn_deg <= POLICY_RANGES["max_turn_deg"][1]:
            raise ValueError(
                f"platform max_turn_deg {self.max_turn_deg} is outside {POLICY_RANGES['max_turn_deg']}"
            )

    def ranges(self) -> dict[str, tuple[float, float]]:
        """POLICY_RANGES intersected with the platform: what this robot may run."""
        out = dict(POLICY_RANGES)
        for name in ("step_size", "near_step_size"):
            lo, hi = POLICY_RANGES[name]
            out[name] = (lo, min(hi, self.max_step))
        lo, hi = POLICY_RANGES["max_turn_deg"]
        out["max_turn_deg"] = (lo, min(hi, self.max_turn_deg))
        return out


def clamp_to_platform(policy: Policy, caps: PlatformCaps | None) -> tuple[Policy, tuple[str, ...]]:
    """The policy within its platform's limits, and the names of the fields that moved. None = the
    paper's platform: the policy itself, nothing moved."""
    if caps is None:
        return policy, ()
    values: dict[str, Any] = {}
    for name, hi in (
        ("step_size", caps.max_step),
        ("near_step_size", caps.max_step),
        ("max_turn_deg", caps.max_turn_deg),
    ):
        if getattr(policy, name) > hi:
            values[name] = hi
    return (replace(policy, **values) if values else policy), tuple(values)


def policy_from_dict(raw: Mapping[str, Any]) -> Policy:
    """Strict inverse of Policy.as_dict (checkpoints, board round trips): no defaults filled."""
    missing = [name for name in POLICY_FIELDS if name not in raw]
    if missing:
        raise ValueError(f"policy is missing fields {missing}")
    policy, report = sanitize_policy(raw)
    if report.defaulted or report.clamped:
        raise ValueError(f"policy has invalid fields {list(report.defaulted + report.clamped)}")
    return policy


def regional_action(policy: Policy, distance: float, angle_error: float) -> Action:
    """eq. (regional rule): near = d <= d_near, aligned = |e| <= alpha; rho's action for the region."""
    near = distance <= policy.near_distance
    aligned = abs(angle_error) <= policy.align_threshold_deg
    if near:
        return policy.near_aligned if aligned else policy.near_misaligned
    return policy.far_aligned if aligned else policy.far_misaligned
