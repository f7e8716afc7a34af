"""UCB1 over the five refinement modes (SPEC section 4, paper section III-C)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from shared.policy.schema import STEP_SIZE_MAX

TIE_TOLERANCE = 1e-12  # SPEC 10: scores within this are tied; the earlier arm wins
DEFAULT_C = 1.4


class Arm(StrEnum):
    """Refinement modes, in the fixed order used for untried arms and for ties."""

    KEEP_CURRENT = "KEEP_CURRENT"
    ADOPT_BEST_SHARED = "ADOPT_BEST_SHARED"
    SMALL_MUTATION = "SMALL_MUTATION"
    EXPLORE_NEW = "EXPLORE_NEW"
    HYBRID_WITH_BEST = "HYBRID_WITH_BEST"


ARMS: tuple[Arm, ...] = tuple(Arm)


def lower_bound_ticks(start_distance: float, step_max: float = STEP_SIZE_MAX) -> int:
    """eq. (L_i): max(1, ceil(d0 / delta_max)), delta_max = 3.0 — translation ticks, no turns."""
    return max(1, math.ceil(start_distance / step_max))


def platform_lower_bound(start_distance: float, max_step: float | None) -> int:
    """L of a robot on its platform (issue #11): delta_max = the platform's max_step; None = the
    paper's platform (3.0, L = 20 for the paper's starts). Records, evaluations and the UCB credit."""
    return lower_bound_ticks(start_distance, STEP_SIZE_MAX if max_step is None else max_step)


def ucb_credit(success: bool, finish_tick: int, lower_bound: int) -> float:
    """eq. (UCB credit): round6(0 if failed else min(1, L / max(T, 1)))."""
    return round(min(1.0, lower_bound / max(finish_tick, 1)) if success else 0.0, 6)


@dataclass
class UcbState:
    """n_z and Rbar_z per arm of one robot; persists across rounds."""

    c: float = DEFAULT_C
    counts: dict[Arm, int] = field(default_factory=lambda: dict.fromkeys(ARMS, 0))
    means: dict[Arm, float] = field(default_factory=lambda: dict.fromkeys(ARMS, 0.0))

    def credit(self, arm: Arm, reward: float) -> None:
        """n += 1; Rbar += (R - Rbar) / n for the arm that produced the evaluated policy."""
        self.counts[arm] += 1
        self.means[arm] += (reward - self.means[arm]) / self.counts[arm]

    def scores(self) -> dict[Arm, float]:
        """Rbar_z + c sqrt(ln(n + 1) / n_z), +inf for an untried arm."""
        total = sum(self.counts.values())
        return {
            arm: (
                math.inf
                if self.counts[arm] == 0
                else self.means[arm] + self.c * math.sqrt(math.log(total + 1) / self.counts[arm])
            )
            for arm in ARMS
        }

    def select(self) -> Arm:
        """z^{k+1}: untried arms first in the fixed order, else the argmax (ties: earlier arm)."""
        for arm in ARMS:
            if self.counts[arm] == 0:
                return arm
        scores = self.scores()
        top = max(scores.values())
        return next(arm for arm in ARMS if scores[arm] >= top - TIE_TOLERANCE)

    def to_dict(self) -> dict[str, Any]:
        return {
            "c": self.c,
            "counts": {a.value: n for a, n in self.counts.items()},
            "means": {a.value: m for a, m in self.means.items()},
        }

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> UcbState:
        return cls(
            c=float(raw["c"]),
            counts={Arm(k): int(v) for k, v in raw["counts"].items()},
            means={Arm(k): float(v) for k, v in raw["means"].items()},
        )
