"""Policy, regional rule, tick rewards, epsilon schedule and UCB1, re-derived from SPEC 2, 4, 5, 10
and the paper's Table I (not from shared/policy, shared/control, shared/learning or shared/robot).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

ACTIONS = ("FORWARD", "FORWARD_SMALL", "TURN_ONLY", "TURN_AND_FORWARD", "TURN_AND_FORWARD_SMALL")
"""SPEC 2: the action set, in the DQN's output order."""
ARMS = ("KEEP_CURRENT", "ADOPT_BEST_SHARED", "SMALL_MUTATION", "EXPLORE_NEW", "HYBRID_WITH_BEST")
"""SPEC 4: refinement modes, in the fixed order for untried arms and ties."""
NUMERIC_FIELDS = ("step_size", "near_step_size", "max_turn_deg", "align_threshold_deg", "near_distance")
REGION_FIELDS = ("far_misaligned", "far_aligned", "near_misaligned", "near_aligned")
POLICY_FIELDS = NUMERIC_FIELDS + REGION_FIELDS
RANGES: Mapping[str, tuple[float, float]] = {
    "step_size": (0.5, 3.0),
    "near_step_size": (0.01, 1.0),
    "max_turn_deg": (3.0, 60.0),
    "align_threshold_deg": (1.0, 45.0),
    "near_distance": (1.0, 10.0),
}
"""SPEC 2: the sanitizer's clamp ranges."""
DEFAULT_POLICY: Mapping[str, float | str] = {
    "step_size": 1.5,
    "near_step_size": 0.5,
    "max_turn_deg": 30.0,
    "align_threshold_deg": 10.0,
    "near_distance": 5.0,
    "far_misaligned": "TURN_AND_FORWARD",
    "far_aligned": "FORWARD",
    "near_misaligned": "TURN_ONLY",
    "near_aligned": "FORWARD_SMALL",
}
"""SPEC 2 [decision]: DEFAULT_POLICY."""
STEP_MAX = 3.0
"""delta_max of the lower bound L (SPEC 4): the largest sanitized step."""
EPS_D = 1e-6
EPS_E = 1e-6
UCB_TIE = 1e-12


@dataclass(frozen=True)
class Policy:
    step_size: float
    near_step_size: float
    max_turn_deg: float
    align_threshold_deg: float
    near_distance: float
    far_misaligned: str
    far_aligned: str
    near_misaligned: str
    near_aligned: str

    @classmethod
    def from_cells(cls, row: Mapping[str, str], where: str) -> Policy:
        try:
            nums = {name: float(row[name]) for name in NUMERIC_FIELDS}
            acts = {name: str(row[name]) for name in REGION_FIELDS}
        except (KeyError, ValueError) as exc:
            raise ValueError(f"{where}: policy fields unreadable ({exc})") from exc
        return cls(**nums, **acts)  # type: ignore[arg-type]

    def problems(self) -> list[str]:
        """What SPEC 2's sanitizer could never have let through."""
        out = []
        for name, (lo, hi) in RANGES.items():
            value = getattr(self, name)
            if not (lo <= value <= hi):
                out.append(f"{name} = {value} outside [{lo}, {hi}]")
        out += [f"{name} = {getattr(self, name)!r} is no action" for name in REGION_FIELDS
                if getattr(self, name) not in ACTIONS]  # fmt: skip
        return out

    def as_cells(self) -> dict[str, float | str]:
        return {name: getattr(self, name) for name in POLICY_FIELDS}


DEFAULT = Policy(**DEFAULT_POLICY)  # type: ignore[arg-type]


def regional_action(policy: Policy, d: float, e: float) -> str:
    """SPEC 2: near = d <= d_near, aligned = |e| <= alpha; rho's action for that region."""
    near = d <= policy.near_distance
    aligned = abs(e) <= policy.align_threshold_deg
    if near:
        return policy.near_aligned if aligned else policy.near_misaligned
    return policy.far_aligned if aligned else policy.far_misaligned


def c4_reward(
    policy: Policy, action: str, d0: float, e0: float, d1: float, e1: float, goal: bool, timeout: bool
) -> float:
    """Paper Table I: a sum of independently activated components."""
    parts = [-0.01]  # base
    near = d0 <= policy.near_distance
    away = d1 > d0 + EPS_D
    if away:
        parts.append(-0.02)
    if away and near:
        parts.append(-0.05)
    if action == "TURN_ONLY":
        corrective = abs(e0) > policy.align_threshold_deg and abs(e1) < abs(e0) - EPS_E
        parts.append(0.005 if corrective else -0.01)
    if near and not goal and action in ("FORWARD", "TURN_AND_FORWARD"):
        parts.append(-0.01)
    if goal:
        parts.append(1.0)
    if timeout:
        parts.append(-1.0)
    return math.fsum(parts)


def progress_reward(d0: float, d1: float, goal: bool, timeout: bool) -> float:
    """SPEC 5 [decision], C1/C2: -0.01 + 0.1 (d_t - d_{t+1}) + 1 on success - 1 on timeout."""
    return math.fsum([-0.01, 0.1 * (d0 - d1), 1.0 if goal else 0.0, -1.0 if timeout else 0.0])


@dataclass
class Epsilon:
    """SPEC 5: epsilon0 = 1; one update per stored transition once 32 are stored, then
    epsilon <- max(0.05, decay * epsilon). The value a row records is the one before its update."""

    decay: float
    value: float = 1.0
    stored: int = 0
    learning_starts: int = 32
    floor: float = 0.05

    def after_transition(self) -> bool:
        """Store one transition; True when an update (and a decay) followed it."""
        self.stored += 1
        if self.stored < self.learning_starts:
            return False
        self.value = max(self.floor, self.decay * self.value)
        return True


def lower_bound(start_distance: float) -> int:
    """SPEC 4: L = max(1, ceil(d0 / 3.0))."""
    return max(1, math.ceil(start_distance / STEP_MAX))


def ucb_credit(success: bool, finish_tick: int, bound: int) -> float:
    """SPEC 4: round6(0 if failed else min(1, L / max(T, 1))), Python's round (SPEC 10)."""
    if not success:
        return 0.0
    return round(min(1.0, bound / max(finish_tick, 1)), 6)


@dataclass
class Bandit:
    """SPEC 4: UCB1 over ARMS with n_z, Rbar_z per arm."""

    c: float
    n: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ARMS, 0))
    mean: dict[str, float] = field(default_factory=lambda: dict.fromkeys(ARMS, 0.0))

    def credit(self, arm: str, reward: float) -> None:
        self.n[arm] += 1
        self.mean[arm] = self.mean[arm] + (reward - self.mean[arm]) / self.n[arm]

    def scores(self) -> dict[str, float]:
        log_total = math.log(sum(self.n.values()) + 1)
        return {
            arm: math.inf
            if self.n[arm] == 0
            else self.mean[arm] + self.c * math.sqrt(log_total / self.n[arm])
            for arm in ARMS
        }

    def choose(self) -> str:
        """Untried arms first in ARMS order; else the argmax, a tie (within 1e-12) to the earlier arm."""
        untried = [arm for arm in ARMS if self.n[arm] == 0]
        if untried:
            return untried[0]
        scores = self.scores()
        top = max(scores.values())
        return next(arm for arm in ARMS if top - scores[arm] <= UCB_TIE)
