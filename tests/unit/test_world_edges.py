"""Survivors of the first full `make mutation` run in world (issue #13 item 3): the torus distance on
the y axis and without a wrap, a turn of exactly zero (never -0.0 in ticks.csv), the noise of a
unit-length step, the world's patch range, the topology message, the platform lookup, and the
world service's per-robot tick and replay (`advance_robot`, `restart_robot`).

Expected values are literals worked out by hand from SPEC sections 1, 2 and 10.
"""

from __future__ import annotations

import math
import re

import pytest

from shared.policy.schema import DEFAULT_POLICY, Action
from shared.world.geometry import (
    Actuator,
    Motion,
    Pose,
    WorldSpec,
    action_motion,
    distance_to,
    noisy_motion,
    towards,
)
from shared.world.rollout import Outcome, Rollout

TORUS = WorldSpec(-50, 50, "torus")  # edges -50.5 and 50.5: size 101


def test_torus_distance_wraps_y_and_leaves_a_short_x_alone() -> None:
    # dx = 3 (3/101 rounds to 0: no wrap), dy = 4: the plain 3-4-5 triangle
    assert distance_to(TORUS, 0.0, 0.0, 3.0, 4.0) == 5.0
    # dy = 50 - (-48) = 98 rounds to one world size: 98 - 101 = -3; dx = 4 unwrapped: 5
    assert distance_to(TORUS, 0.0, -48.0, 4.0, 50.0) == 5.0
    # the goal 3 patches "below" across the wrap: heading south, 180 degrees
    assert towards(TORUS, 0.0, -48.0, 0.0, 50.0) == 180.0


def test_a_zero_angle_error_turns_by_plus_zero() -> None:
    # e = 0: no rotation, written as 0.0 (never -0.0) in the turn_deg column of ticks.csv
    for action in (Action.TURN_ONLY, Action.TURN_AND_FORWARD, Action.TURN_AND_FORWARD_SMALL):
        turn = action_motion(action, DEFAULT_POLICY, 0.0).turn_deg
        assert turn == 0.0 and math.copysign(1.0, turn) == 1.0 and str(turn) == "0.0"
    rollout = Rollout(
        world=WorldSpec(), goal=(0, 10), max_ticks=5, round=1, starts=[("r1", Pose(0.0, 0.0, 0.0))]
    )
    t = rollout.step(
        "r1", Action.TURN_AND_FORWARD, rollout.policy_motion("r1", Action.TURN_AND_FORWARD, DEFAULT_POLICY)
    )  # facing the goal exactly
    assert str(t.turn_deg) == "0.0" and t.forward == 1.5


def test_a_unit_step_on_a_noisy_platform_is_perturbed_too() -> None:
    actuator = Actuator(slot=0, step_noise=0.5, turn_noise_deg=1.0)
    # forward 1.0 * (1 + 0.5 * 0.5) = 1.25; no commanded turn, so z_turn = 2 adds nothing
    assert noisy_motion(Motion(0.0, 1.0), actuator, 2.0, 0.5) == Motion(0.0, 1.25)
    # a commanded turn of 10 degrees gets 1.0 * 2.0; forward 2.0 * (1 - 0.5) = 1.0
    assert noisy_motion(Motion(10.0, 2.0), actuator, 2.0, -1.0) == Motion(12.0, 1.0)


def test_the_world_holds_patches_min_to_max_inclusive_on_both_axes() -> None:
    world = WorldSpec(-2, 3)
    for px, py in ((-2, -2), (3, 3), (-2, 3), (3, -2), (0, 0)):
        assert world.contains_patch(px, py), (px, py)
    for px, py in ((4, 0), (0, 4), (-3, 0), (0, -3), (4, 4), (-3, -3)):
        assert not world.contains_patch(px, py), (px, py)


def test_an_unknown_topology_is_refused_with_its_name() -> None:
    message = "world topology must be 'box' or 'torus', got 'sphere'"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        WorldSpec(topology="sphere")  # type: ignore[arg-type]


def _two_robots() -> Rollout:
    # r1 faces the goal (0, 2) from the origin: FORWARD 1.5 ends at y = 1.5, patch floor(2.0) = 2
    starts = [("r1", Pose(0.0, 0.0, 0.0)), ("r2", Pose(5.0, 0.0, 0.0))]
    return Rollout(world=WorldSpec(), goal=(0, 2), max_ticks=10, round=3, starts=starts)


def test_an_outcome_names_its_robot() -> None:
    rollout = _two_robots()
    rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
    # arrival after the executed action at tick 0: T = 0 + 1; 0.5 left to the goal centre
    assert rollout.outcome("r1") == Outcome("r1", True, 1, Pose(0.0, 1.5, 0.0), 0.5)
    assert rollout.outcome("r2") is None


def test_advance_robot_moves_only_that_robots_tick_by_one() -> None:
    rollout = _two_robots()
    rollout.advance_robot("r1")
    assert (rollout.robot_ticks("r1"), rollout.robot_ticks("r2"), rollout.ticks) == (1, 0, 1)
    rollout.advance_robot("r1")
    rollout.advance_robot("r2")
    assert (rollout.robot_ticks("r1"), rollout.robot_ticks("r2"), rollout.ticks) == (2, 1, 2)
    # its next action happens at tick 2: the arrival is recorded at T = 3
    rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
    assert rollout.outcome("r1") == Outcome("r1", True, 3, Pose(0.0, 1.5, 0.0), 0.5)


def test_restart_robot_replays_one_robot_from_its_start_at_tick_zero() -> None:
    rollout = _two_robots()
    rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
    rollout.step("r2", Action.FORWARD, rollout.policy_motion("r2", Action.FORWARD, DEFAULT_POLICY))
    rollout.advance_tick()
    assert rollout.active() == ["r2"]
    rollout.restart_robot("r1")
    assert rollout.pose("r1") == Pose(0.0, 0.0, 0.0)
    assert rollout.outcome("r1") is None and rollout.robot_ticks("r1") == 0
    assert rollout.active() == ["r1", "r2"]  # roster order kept
    assert rollout.pose("r2") == Pose(5.0, 1.5, 0.0) and rollout.robot_ticks("r2") == 1  # untouched
    rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
    assert rollout.outcome("r1") == Outcome("r1", True, 1, Pose(0.0, 1.5, 0.0), 0.5)
