"""Mutation-testing kills for shared/world (issue #13 item 3): the torus wrap of `fd`.

Expected values are literals worked out by hand from SPEC section 10 (NetLogo's torus).
"""

from __future__ import annotations

import pytest

from shared.policy.schema import DEFAULT_POLICY, Action
from shared.world.geometry import Motion, Pose, WorldSpec, action_motion, forward
from shared.world.rollout import Rollout


def test_torus_wraps_on_an_asymmetric_world() -> None:
    # patches -2..3: edges lo = -2.5, hi = 3.5, size 6
    world = WorldSpec(min_pcor=-2, max_pcor=3, topology="torus")
    # heading 90: x 3.0 + 1.0 = 4.0 -> (4.0 + 2.5) % 6 - 2.5 = -2.0
    assert forward(world, Pose(3.0, 0.0, 90.0), 1.0) == Pose(-2.0, 0.0, 90.0)
    # heading 180: y -2.0 - 1.5 = -3.5 -> (-3.5 + 2.5) % 6 - 2.5 = 2.5
    assert forward(world, Pose(0.0, -2.0, 180.0), 1.5).y == 2.5


def test_torus_wrap_result_never_lands_on_the_upper_edge() -> None:
    # x one float below lo: (x - lo) % 6 rounds to 6.0, i.e. hi = 3.5, which is lo again
    world = WorldSpec(min_pcor=-2, max_pcor=3, topology="torus")
    below = -2.5000000000000004
    moved = forward(world, Pose(below, 0.0, 0.0), 1.0)  # heading 0: x stays, y + 1
    assert moved == Pose(-2.5, 1.0, 0.0)


def test_a_turn_below_one_degree_is_kept_and_a_one_patch_world_is_allowed() -> None:
    assert action_motion(Action.TURN_ONLY, DEFAULT_POLICY, -0.5) == Motion(-0.5, 0.0)
    assert action_motion(Action.TURN_AND_FORWARD_SMALL, DEFAULT_POLICY, 0.5) == Motion(0.5, 0.5)
    assert action_motion(Action.TURN_ONLY, DEFAULT_POLICY, 0.0) == Motion(0.0, 0.0)
    assert WorldSpec(min_pcor=3, max_pcor=3).size == 1.0
    with pytest.raises(ValueError) as info:
        WorldSpec(min_pcor=3, max_pcor=2)
    assert str(info.value) == "world max 2 is below world min 3"


def test_stepping_past_t_max_or_after_the_end_is_refused_by_name() -> None:
    start = Pose(0.0, 0.0, 0.0)
    rollout = Rollout(world=WorldSpec(), goal=(10, 10), max_ticks=0, round=1, starts=[("r1", start)])
    with pytest.raises(ValueError) as info:
        rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
    assert str(info.value) == "round 1 is past T_max = 0"
    rollout = Rollout(world=WorldSpec(), goal=(10, 10), max_ticks=1, round=2, starts=[("r1", start)])
    assert (
        rollout.step(
            "r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY)
        ).timeout_next
        is True
    )
    with pytest.raises(ValueError) as info:
        rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
    assert str(info.value) == "robot r1 is terminal in round 2"
