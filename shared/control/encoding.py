"""State encoders of the controllers (SPEC section 5, paper section III-D).

nav (5) = [d/100, e/180, 1[d <= d_near], 1[|e| <= alpha], d_prev/100]
policy (5) = [delta/3, delta_near/1, omega/60, alpha/45, d_near/10]
prior (5) = one-hot of the regional-rule action a^LLM(d, e)

d_prev ("rl-prev-distance"): when the post-action next state is encoded it still holds the
pre-action distance; it is synchronised after the transition is stored, so at action selection
both distance entries coincide.
"""

from __future__ import annotations

import numpy as np

from shared.policy.schema import N_ACTIONS, Policy, regional_action

NAV_DIM = 5
FULL_DIM = 15


def prior_one_hot(policy: Policy, distance: float, error: float) -> np.ndarray:
    """p_t: one-hot of the LLM-recommended action, in the action set's order."""
    out = np.zeros(N_ACTIONS, dtype=np.float32)
    out[regional_action(policy, distance, error).position] = 1.0
    return out


def encode_nav(policy: Policy, distance: float, error: float, prev_distance: float) -> np.ndarray:
    """s^nav: the 5-D navigation observation (also the whole state of the C1/C2 vanilla DQN)."""
    return np.array(
        [
            distance / 100.0,
            error / 180.0,
            1.0 if distance <= policy.near_distance else 0.0,
            1.0 if abs(error) <= policy.align_threshold_deg else 0.0,
            prev_distance / 100.0,
        ],
        dtype=np.float32,
    )


def encode_policy(policy: Policy) -> np.ndarray:
    """s^policy: the active policy's numeric fields scaled by their range maxima."""
    return np.array(
        [
            policy.step_size / 3.0,
            policy.near_step_size / 1.0,
            policy.max_turn_deg / 60.0,
            policy.align_threshold_deg / 45.0,
            policy.near_distance / 10.0,
        ],
        dtype=np.float32,
    )


def encode_state(
    state_dim: int, policy: Policy, distance: float, error: float, prev_distance: float
) -> np.ndarray:
    """s_t of the configured width: 5 = nav only, 15 = nav ++ policy ++ prior (C4)."""
    nav = encode_nav(policy, distance, error, prev_distance)
    if state_dim == NAV_DIM:
        return nav
    if state_dim == FULL_DIM:
        return np.concatenate([nav, encode_policy(policy), prior_one_hot(policy, distance, error)])
    raise ValueError(f"state_dim must be {NAV_DIM} or {FULL_DIM}, got {state_dim}")
