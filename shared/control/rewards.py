"""Tick-level rewards (SPEC section 5; paper Table I for C4).

Both functions take the pre-action (d_t, e_t) and post-action (d_{t+1}, e_{t+1}) values, the
executed action, the active policy and the post-action flags sigma_{t+1} (on goal) and
phi_{t+1} (timeout); terminal contributions are added independently and may cancel.
"""

from __future__ import annotations

from typing import Literal

from shared.policy.schema import Action, Policy

RewardKind = Literal["c4", "progress"]
EPS_D = 1e-6  # epsilon_d of Table I
EPS_E = 1e-6  # epsilon_e of Table I


def c4_reward(
    policy: Policy,
    action: Action,
    d_t: float,
    e_t: float,
    d_next: float,
    e_next: float,
    on_goal_next: bool,
    timeout_next: bool,
) -> float:
    """Table I: r_t = -0.01 + away + near-away + turn + large + success + timeout."""
    r = -0.01  # base, every executed transition
    away = d_next > d_t + EPS_D
    near = d_t <= policy.near_distance
    if away:
        r += -0.02
        if near:
            r += -0.05  # near-away: both penalties apply inside the near region
    if action is Action.TURN_ONLY:
        corrective = abs(e_t) > policy.align_threshold_deg and abs(e_next) < abs(e_t) - EPS_E
        r += 0.005 if corrective else -0.01
    if near and not on_goal_next and action in (Action.FORWARD, Action.TURN_AND_FORWARD):
        r += -0.01  # near large motion
    if on_goal_next:
        r += 1.0
    if timeout_next:
        r += -1.0
    return r


def progress_reward(d_t: float, d_next: float, on_goal_next: bool, timeout_next: bool) -> float:
    """C1/C2 "distance-progress reward" [decision]: -0.01 + 0.1 (d_t - d_{t+1}) +- terminal."""
    r = -0.01 + 0.1 * (d_t - d_next)
    if on_goal_next:
        r += 1.0
    if timeout_next:
        r += -1.0
    return r
