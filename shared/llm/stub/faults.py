"""Switchable fault modes of the stub LLM: the ways real models break the output schema.

[decision] Each reply suffers at most one fault. When the probabilities sum to at most 1 they are
exact per-reply marginals (one uniform draw against their cumulative sum); when they sum to more,
they are scaled down proportionally, so every reply is faulted.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Literal

import numpy as np

FaultKind = Literal["prose", "python_dict", "missing_fields", "out_of_range", "garbage"]
FAULT_KINDS: tuple[FaultKind, ...] = (
    "prose",
    "python_dict",
    "missing_fields",
    "out_of_range",
    "garbage",
)


@dataclass(frozen=True)
class StubFaults:
    """Per-reply probability of each fault kind (each in [0, 1])."""

    prose: float = 0.0
    """Extra prose and text around the JSON (still recoverable)."""
    python_dict: float = 0.0
    """A Python dict literal (single quotes, True, None) instead of JSON."""
    missing_fields: float = 0.0
    """A random non-empty subset of the policy fields is left out."""
    out_of_range: float = 0.0
    """Some numbers outside their ranges (negative, huge, or just past the top)."""
    garbage: float = 0.0
    """No recoverable dict at all: an apology, prose only, or truncated JSON."""

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"fault probability {name}={value!r} is not a number")
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"fault probability {name}={value!r} is not in [0, 1]")

    @classmethod
    def parse(cls, spec: str) -> StubFaults:
        """From "garbage=0.2,python_dict=0.1", "all=0.1" (named kinds override "all"),
        or "" / "none" for no faults; raises ValueError naming the bad part."""
        text = spec.strip()
        if text.lower() in ("", "none", "off"):
            return cls()
        values: dict[str, float] = {}
        seen: set[str] = set()
        for part in text.split(","):
            item = part.strip()
            if not item:
                raise ValueError(f"empty part in fault spec {spec!r}")
            key, sep, raw = item.partition("=")
            key, raw = key.strip(), raw.strip()
            if not sep:
                raise ValueError(f"fault spec part {item!r} is not of the form kind=probability")
            if key != "all" and key not in FAULT_KINDS:
                raise ValueError(
                    f"unknown fault kind {key!r} in {item!r}; expected one of "
                    f"{', '.join(('all', *FAULT_KINDS))}"
                )
            if key in seen:
                raise ValueError(f"fault kind {key!r} given twice in {spec!r}")
            seen.add(key)
            try:
                probability = float(raw)
            except ValueError:
                raise ValueError(f"probability {raw!r} in {item!r} is not a number") from None
            if not (math.isfinite(probability) and 0.0 <= probability <= 1.0):
                raise ValueError(f"probability {raw!r} in {item!r} is not in [0, 1]")
            if key == "all":
                values |= {kind: probability for kind in FAULT_KINDS if kind not in seen}
            else:
                values[key] = probability
        return cls(**values)

    def to_spec(self) -> str:
        """Inverse of parse: "none" or the non-zero kinds, e.g. "prose=0.1,garbage=0.2"."""
        parts = [f"{f.name}={getattr(self, f.name)!r}" for f in fields(self) if getattr(self, f.name)]
        return ",".join(parts) or "none"

    @property
    def any(self) -> bool:
        return any(getattr(self, kind) > 0.0 for kind in FAULT_KINDS)

    def pick(self, rng: np.random.Generator) -> FaultKind | None:
        """The fault this reply suffers, if any (one uniform draw, see the module docstring)."""
        probabilities = [float(getattr(self, kind)) for kind in FAULT_KINDS]
        total = sum(probabilities)
        draw = float(rng.random())
        if total <= 0.0:
            return None
        scale = max(total, 1.0)
        cumulative = 0.0
        for kind, probability in zip(FAULT_KINDS, probabilities, strict=True):
            cumulative += probability / scale
            if probability > 0.0 and draw < cumulative:
                return kind
        if total >= 1.0:  # float round-off in the cumulative sum must not skip the fault
            return next(k for k, p in reversed(list(zip(FAULT_KINDS, probabilities, strict=True))) if p > 0)
        return None


NO_FAULTS = StubFaults()
