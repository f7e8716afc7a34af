"""World physics with NetLogo semantics, checked against hand-computed values (SPEC 1, 10)."""

import math

import pytest

from shared.policy.schema import DEFAULT_POLICY, Action
from shared.world.geometry import (
    Motion,
    Pose,
    WorldSpec,
    action_motion,
    angle_error,
    distance_to,
    execute,
    forward,
    normalize_heading,
    on_patch,
    patch_of,
    subtract_headings,
    towards,
)
from shared.world.rollout import Rollout

BOX = WorldSpec()
TORUS = WorldSpec(topology="torus")


@pytest.mark.parametrize(
    ("v", "patch"),
    [(0.0, 0), (0.49, 0), (0.5, 1), (-0.5, 0), (-0.51, -1), (9.5, 10), (10.49, 10), (-5.5, -5), (-4.6, -5)],
)
def test_patch_rule_is_floor_of_v_plus_half(v: float, patch: int) -> None:
    assert patch_of(v) == patch


def test_towards_uses_atan2_dx_dy_clockwise_from_north() -> None:
    assert towards(BOX, 0, 0, 0, 10) == 0.0  # north
    assert towards(BOX, 0, 0, 10, 0) == 90.0  # east
    assert towards(BOX, 0, 0, 0, -10) == 180.0  # south
    assert towards(BOX, 0, 0, -10, 0) == 270.0  # west
    assert towards(BOX, 0, 0, 5, 5) == pytest.approx(45.0)
    assert towards(BOX, 3, 3, 3, 3) is None  # undefined at the goal centre
    # paper start (49, 40) to the goal (10, -5): dx = -39, dy = -45 -> 180 + atan(39/45) = 220.91
    assert towards(BOX, 49, 40, 10, -5) == pytest.approx(180 + math.degrees(math.atan(39 / 45)))


@pytest.mark.parametrize(
    ("h1", "h2", "diff"),
    [(10, 350, 20), (350, 10, -20), (180, 0, 180), (0, 180, 180), (90, 270, 180), (270, 90, 180),
     (0, 0, 0), (359, 1, -2), (1, 359, 2), (181, 0, -179)],
)  # fmt: skip
def test_subtract_headings_in_open_closed_interval(h1: float, h2: float, diff: float) -> None:
    assert subtract_headings(h1, h2) == pytest.approx(diff)
    assert -180 < subtract_headings(h1, h2) <= 180


def test_normalize_heading_never_returns_360() -> None:
    assert normalize_heading(-1e-18) == 0.0
    assert normalize_heading(360.0) == 0.0
    assert normalize_heading(-90.0) == 270.0


def test_angle_error_exactly_opposite_turns_right() -> None:
    pose = Pose(0.0, 0.0, 180.0)  # facing south, goal due north
    e = angle_error(BOX, pose, 0, 10)
    assert e == 180.0
    motion = action_motion(Action.TURN_ONLY, DEFAULT_POLICY, e)
    assert motion == Motion(turn_deg=30.0, forward=0.0)  # omega = 30, positive = right
    assert execute(BOX, pose, motion).heading == 210.0


def test_angle_error_is_zero_at_goal_centre() -> None:
    assert angle_error(BOX, Pose(10.0, -5.0, 123.0), 10, -5) == 0.0


def test_turn_only_when_error_below_omega_turns_exactly_the_error() -> None:
    # heading 80, goal due east (towards 90): e = +10 < omega 30 -> rotate by 10, no move
    pose = Pose(0.0, 0.0, 80.0)
    e = angle_error(BOX, pose, 10, 0)
    assert e == pytest.approx(10.0)
    motion = action_motion(Action.TURN_ONLY, DEFAULT_POLICY, e)
    assert motion.turn_deg == pytest.approx(10.0) and motion.forward == 0.0
    after = execute(BOX, pose, motion)
    assert after.heading == pytest.approx(90.0) and (after.x, after.y) == (0.0, 0.0)


def test_left_turn_and_forward_small() -> None:
    # heading 100, goal due east: e = -10 -> turn left by 10, then move delta_near = 0.5 east
    pose = Pose(0.0, 0.0, 100.0)
    motion = action_motion(Action.TURN_AND_FORWARD_SMALL, DEFAULT_POLICY, angle_error(BOX, pose, 10, 0))
    assert motion.turn_deg == pytest.approx(-10.0) and motion.forward == 0.5
    after = execute(BOX, pose, motion)
    assert after.x == pytest.approx(0.5) and after.y == pytest.approx(0.0, abs=1e-12)


def test_forward_keeps_heading_and_uses_step_size() -> None:
    motion = action_motion(Action.FORWARD, DEFAULT_POLICY, 45.0)
    assert motion == Motion(0.0, 1.5)
    after = execute(BOX, Pose(0.0, 0.0, 0.0), motion)
    assert (after.x, after.y, after.heading) == (0.0, 1.5, 0.0)


def test_fd_at_box_edge_takes_unit_steps_then_tries_remainder_once() -> None:
    # from y = 48.0 heading north, fd 2.7: unit steps to 49.0, 50.0; the third unit step would
    # reach 51.0 >= 50.5 so the loop ends with 0.7 left; 50.7 is outside too -> stop at 50.0
    assert forward(BOX, Pose(0.0, 48.0, 0.0), 2.7).y == pytest.approx(50.0)
    # from 48.2: 49.2, 50.2, then remainder 0.7 -> 50.9 outside -> 50.2
    assert forward(BOX, Pose(0.0, 48.2, 0.0), 2.7).y == pytest.approx(50.2)
    # from 49.0, fd 1.4: unit step to 50.0, remainder 0.4 -> 50.4 inside -> taken
    assert forward(BOX, Pose(0.0, 49.0, 0.0), 1.4).y == pytest.approx(50.4)
    # fd 0.6 from 50.0: no unit step; the single jump to 50.6 would leave -> no move
    assert forward(BOX, Pose(0.0, 50.0, 0.0), 0.6).y == 50.0
    # lower edge is inclusive: -50.5 is inside, so fd 0.5 south from -50.0 is taken
    assert forward(BOX, Pose(0.0, -50.0, 180.0), 0.5).y == pytest.approx(-50.5)


def test_torus_wraps_and_uses_shortest_distance() -> None:
    after = forward(TORUS, Pose(50.0, 0.0, 90.0), 1.5)  # 51.5 wraps to 51.5 - 101 = -49.5
    assert after.x == pytest.approx(-49.5)
    assert distance_to(TORUS, 50.0, 0.0, -50, 0) == pytest.approx(1.0)
    assert distance_to(BOX, 50.0, 0.0, -50, 0) == pytest.approx(100.0)
    assert towards(TORUS, 50.0, 0.0, -50, 0) == pytest.approx(90.0)  # east, across the seam


def test_on_patch_uses_patch_rule() -> None:
    assert on_patch(Pose(10.49, -4.51, 0.0), 10, -5)
    assert not on_patch(Pose(10.5, -5.0, 0.0), 10, -5)


def _one_robot(start: Pose, goal: tuple[int, int] = (0, 10), max_ticks: int = 1000) -> Rollout:
    return Rollout(world=BOX, goal=goal, max_ticks=max_ticks, round=1, starts=[("r1", start)])


def test_arrival_is_recorded_at_ticks_plus_one() -> None:
    rollout = _one_robot(Pose(0.0, 8.0, 0.0))  # 2 patches south of the goal, facing it
    t = rollout.step(
        "r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY)
    )  # 8.0 -> 9.5, patch 10 = goal
    assert t.on_goal_next and not t.timeout_next and t.done
    outcome = rollout.outcome("r1")
    assert outcome is not None and outcome.success and outcome.finish_tick == 1
    assert rollout.finished


def test_timeout_at_t_max_and_success_on_the_same_transition() -> None:
    rollout = _one_robot(Pose(0.0, 0.0, 0.0), max_ticks=3)
    for _ in range(2):
        rollout.step(
            "r1", Action.TURN_ONLY, rollout.policy_motion("r1", Action.TURN_ONLY, DEFAULT_POLICY)
        )  # e = 0: no turn, no move
        rollout.advance_tick()
    t = rollout.step(
        "r1", Action.TURN_ONLY, rollout.policy_motion("r1", Action.TURN_ONLY, DEFAULT_POLICY)
    )  # ticks = 2: 2 + 1 >= 3
    assert t.timeout_next and not t.on_goal_next
    outcome = rollout.outcome("r1")
    assert outcome is not None and not outcome.success and outcome.finish_tick == 3
    # arrival on the timeout transition: both flags set, the record is a success at T_max
    rollout = _one_robot(Pose(0.0, 8.0, 0.0), max_ticks=1)
    t = rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
    assert t.on_goal_next and t.timeout_next
    outcome = rollout.outcome("r1")
    assert outcome is not None and outcome.success and outcome.finish_tick == 1


def test_robot_already_on_goal_keeps_current_ticks() -> None:
    rollout = _one_robot(Pose(0.2, 10.3, 0.0))
    for _ in range(7):
        rollout.advance_tick()
    assert rollout.settle_if_on_goal("r1")
    outcome = rollout.outcome("r1")
    assert outcome is not None and outcome.success and outcome.finish_tick == 7
    with pytest.raises(ValueError, match="terminal"):
        rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
