"""Obstacles (issue #11): `fd` into an obstacle patch, validation, prompts and the C4-obstacles layout.

Every expected pose below is worked out by hand from the rule in shared/world/geometry.py: unit steps
while the end point of each is free (inside the world, its patch floor(v + 0.5) in no obstacle); the
first blocked unit step ends the move; after all unit steps the fractional remainder is tried once.
"""

from __future__ import annotations

import math

import pytest

from shared.config import PAPER_GOAL, PAPER_STARTS, ConfigError, ExperimentConfig, resolve_config
from shared.policy.schema import DEFAULT_POLICY, Action
from shared.robot.agent import RobotAgent
from shared.world.geometry import Block, Pose, WorldSpec, forward, towards
from shared.world.rollout import Rollout


def box(*blocks: Block) -> WorldSpec:
    return WorldSpec(obstacles=blocks)


def column(px: int) -> Block:
    """Patches px x -1..1: a wall across the +x axis, covering x in [px - 0.5, px + 0.5)."""
    return Block(px, -1, px, 1)


# ---------------------------------------------------------------- fd against an obstacle


# East from (0, 0) by 3.5: unit-step end points x = 1, 2, 3 (patches 1, 2, 3), then the 0.5 jump to
# x = 3.5 (patch floor(4.0) = 4). A wall at patch p stops the move at the last free end point.
@pytest.mark.parametrize(
    ("wall", "x_after"),
    [
        (1, 0.0),  # the first unit step would end in patch 1: no move at all
        (2, 1.0),  # the second unit step is blocked
        (3, 2.0),  # the third unit step is blocked
        (4, 3.0),  # every unit step taken; the remainder jump ends in patch 4: not taken
        (5, 3.5),  # nothing in the way
    ],
)
def test_a_move_stops_at_the_last_free_unit_step(wall: int, x_after: float) -> None:
    after = forward(box(column(wall)), Pose(0.0, 0.0, 90.0), 3.5)
    assert after.x == x_after
    assert abs(after.y) < 1e-15 and after.heading == 90.0  # cos(90 deg) is 6e-17, not 0


def test_a_blocked_unit_step_ends_the_move_the_remainder_never_jumps_the_wall() -> None:
    # SPEC 10's box rule would try the remaining 2.7 as one jump after the blocked step and land on
    # x = 2.7 (patch 3, free), i.e. through the wall; with an obstacle the move simply ends.
    assert forward(box(column(1)), Pose(0.0, 0.0, 90.0), 2.7).x == 0.0


def test_the_remainder_jump_is_tried_and_blocked_on_its_own() -> None:
    # 1.4 north from y = 0.3: the unit step ends at 1.3 (patch 1, free); the 0.4 jump would end at
    # 1.7 (patch floor(2.2) = 2) where the obstacle is: the robot stays at y = 1.3.
    after = forward(box(Block(-1, 2, 1, 2)), Pose(0.0, 0.3, 0.0), 1.4)
    assert after.x == 0.0 and after.y == pytest.approx(1.3, abs=1e-15)
    # the same jump ending short of the obstacle (1.5 -> patch floor(2.0) = 2 too; 1.49 -> patch 1)
    assert forward(box(Block(-1, 2, 1, 2)), Pose(0.0, 0.3, 0.0), 1.19).y == pytest.approx(1.49)


def test_a_patch_boundary_is_round_half_up() -> None:
    # x = 0.5 is patch floor(1.0) = 1: a unit step from -0.5 east ends exactly on the boundary
    assert forward(box(column(1)), Pose(-0.5, 0.0, 90.0), 1.0).x == -0.5
    # x = -0.5 is patch floor(0.0) = 0: moving west from 0.5 onto it with patch -1 blocked is allowed
    assert forward(box(column(-1)), Pose(0.5, 0.0, 270.0), 1.0).x == pytest.approx(-0.5)


def test_a_diagonal_step_is_tested_at_its_end_point_only() -> None:
    s = math.sin(math.radians(45.0))
    # from (0.4, 0) at 45 deg the unit step ends at (1.107, 0.707), patch (1, 1); on its way it
    # crosses patch (1, 0) (x = 0.5 at y = 0.1 .. x = 0.9 at y = 0.5): only the end point counts
    clipped = forward(box(Block(1, 0, 1, 0)), Pose(0.4, 0.0, 45.0), 1.0)
    assert (clipped.x, clipped.y) == pytest.approx((0.4 + s, s))
    # the end-point patch itself blocked: no move
    blocked = forward(box(Block(1, 1, 1, 1)), Pose(0.4, 0.0, 45.0), 1.0)
    assert (blocked.x, blocked.y) == (0.4, 0.0)


def test_an_inner_corner_of_two_obstacles_holds_a_robot() -> None:
    # an L of patches (2, 0..2) and (0..2, 2); from (0, 0) at 45 deg the first step ends at
    # (0.707, 0.707), patch (1, 1), free; the second at (1.414, 1.414), patch (1, 1), free; the
    # third at (2.121, 2.121), patch (2, 2), blocked: the robot stays at (1.414, 1.414)
    s = math.sin(math.radians(45.0))
    world = box(Block(2, 0, 2, 2), Block(0, 2, 2, 2))
    after = forward(world, Pose(0.0, 0.0, 45.0), 3.0)
    assert (after.x, after.y) == pytest.approx((2 * s, 2 * math.cos(math.radians(45.0))))


def test_the_box_edge_stops_a_move_as_before_when_obstacles_exist_elsewhere() -> None:
    # the hand cases of test_hand_cases.py, now through the obstacle code path
    far = box(Block(-40, -40, -39, -39))
    assert forward(far, Pose(0.0, 48.0, 0.0), 2.7).y == pytest.approx(50.0)  # 49, 50; 50.7 outside
    assert forward(far, Pose(0.0, 48.2, 0.0), 2.7).y == pytest.approx(50.2)
    assert forward(far, Pose(0.0, 49.0, 0.0), 1.4).y == pytest.approx(50.4)  # 50; then 50.4 inside
    assert forward(far, Pose(0.0, 50.0, 0.0), 0.6).y == 50.0  # 50.6 is outside [-50.5, 50.5)
    # a corner of the world: 45 deg from (49.8, 49.8): the unit step ends at 50.507 (outside)
    assert forward(far, Pose(49.8, 49.8, 45.0), 1.5) == Pose(49.8, 49.8, 45.0)


def test_a_torus_wraps_the_end_point_before_testing_it() -> None:
    torus = WorldSpec(topology="torus", obstacles=(column(-50),))
    # from x = 50 east: the unit step ends at 51.0, wrapped to 51 - 101 = -50.0: patch -50, blocked
    assert forward(torus, Pose(50.0, 0.0, 90.0), 1.5).x == 50.0
    # obstacle one patch further: the unit step (-50.0) is free, the 0.5 jump ends at -49.5, patch
    # floor(-49.0) = -49: blocked, so the robot stops at -50.0
    torus2 = WorldSpec(topology="torus", obstacles=(column(-49),))
    assert forward(torus2, Pose(50.0, 0.0, 90.0), 1.5).x == -50.0
    # no obstacle on the way: the same -49.5 the open torus gives
    open_path = WorldSpec(topology="torus", obstacles=(Block(0, 10, 0, 10),))
    assert forward(open_path, Pose(50.0, 0.0, 90.0), 1.5).x == pytest.approx(-49.5)


def test_the_open_world_takes_the_papers_code_path() -> None:
    # bit-identical: no obstacle means exactly the old arithmetic (a torus jumps in one piece)
    assert forward(WorldSpec(topology="torus"), Pose(50.0, 0.0, 90.0), 1.5).x == 51.5 - 101.0
    assert WorldSpec() == WorldSpec(-50, 50, "box")


def test_a_robot_facing_an_obstacle_toward_the_goal_stays_until_timeout() -> None:
    world = box(column(3))
    rollout = Rollout(world, (10, 0), max_ticks=4, round=1, starts=[("r1", Pose(0.0, 0.0, 90.0))])
    rows = []
    while not rollout.finished:
        t = rollout.step("r1", Action.FORWARD, rollout.policy_motion("r1", Action.FORWARD, DEFAULT_POLICY))
        rows.append(t)
        rollout.advance_tick()
    # 1 then the 0.5 jump to 1.5 (patch 2); next the unit step to 2.5 ends in patch 3: the move ends
    assert [t.after.x for t in rows] == [1.5, 1.5, 1.5, 1.5]
    assert all(t.forward == 1.5 for t in rows)  # SPEC 10: the commanded distance is exported
    outcome = rollout.outcome("r1")
    assert outcome is not None and not outcome.success and outcome.finish_tick == 4


# ---------------------------------------------------------------- validation


def test_an_obstacle_outside_the_world_is_refused_by_name() -> None:
    with pytest.raises(ConfigError, match=r"world\.obstacles\[1\] \[48, 0\]\.\.\[51, 2\] reaches outside"):
        resolve_config(
            "C4",
            {
                "world": {
                    "obstacles": [
                        {"x0": 0, "y0": 0, "x1": 0, "y1": 0},
                        {"x0": 48, "y0": 0, "x1": 51, "y1": 2},
                    ]
                }
            },
        )


def test_an_inverted_obstacle_is_refused() -> None:
    with pytest.raises(ConfigError, match="x1 must be >= x0"):
        resolve_config("C4", {"world": {"obstacles": [{"x0": 3, "y0": 0, "x1": 1, "y1": 2}]}})


def test_the_goal_inside_an_obstacle_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"goal \[10, -5\] lies inside world\.obstacles\[0\] \[9, -6\]"):
        resolve_config("C4", {"world": {"obstacles": [{"x0": 9, "y0": -6, "x1": 11, "y1": -4}]}})


def test_a_paper_start_inside_an_obstacle_is_refused_naming_the_robot() -> None:
    # (-29, 40) is r2's start; the obstacle holds patch (-29, 40)
    with pytest.raises(
        ConfigError, match=r"paper's roster.*robot 1 \(r2\): start \[-29\.0, 40\.0\] lies inside"
    ):
        resolve_config("C4", {"world": {"obstacles": [{"x0": -30, "y0": 39, "x1": -29, "y1": 40}]}})


def test_a_roster_start_inside_an_obstacle_is_refused_naming_the_robot() -> None:
    roster = [{"robot_id": "bot", "start": [4.6, 0.0], "model": "m"}]  # patch (5, 0)
    with pytest.raises(
        ConfigError, match=r"roster\[0\] \(bot\): start \[4\.6, 0\.0\] lies inside world\.obstacles\[0\]"
    ):
        resolve_config(
            "C4", {"roster": roster, "world": {"obstacles": [{"x0": 5, "y0": 0, "x1": 6, "y1": 0}]}}
        )
    # one patch further is fine: 4.49 is patch 4
    ok = resolve_config("C4", {"roster": [{**roster[0], "start": [4.49, 0.0]}],
                               "world": {"obstacles": [{"x0": 5, "y0": 0, "x1": 6, "y1": 0}]}})  # fmt: skip
    assert ok.world_spec.obstacles == (Block(5, 0, 6, 0),)


# ---------------------------------------------------------------- prompts


def _prompt(cfg: ExperimentConfig) -> list[dict[str, str]]:
    agent = RobotAgent(cfg, 0)
    return [dict(m) for m in agent.init_request().messages]


def test_obstacles_appear_in_the_prompt_and_the_open_world_prompt_does_not_mention_them() -> None:
    plain = _prompt(resolve_config("C4"))
    assert "bstacle" not in plain[0]["content"] and "obstacles" not in plain[1]["content"]
    blocked = _prompt(resolve_config("C4-obstacles"))
    assert (
        "Obstacles (rectangles of patches, inclusive): x 42..46, y 32..36; x -26..-22, y 32..36;"
        in (blocked[0]["content"])
    )
    assert '"obstacles":[{"x0":42,"x1":46,"y0":32,"y1":36},' in blocked[1]["content"]


# ---------------------------------------------------------------- the C4-obstacles preset


def _segment_hits_rect(p: tuple[float, float], q: tuple[float, float], b: Block) -> bool:
    """Liang-Barsky: does the segment p..q meet the closed square hull of the block's patches?"""
    t0, t1 = 0.0, 1.0
    dx, dy = q[0] - p[0], q[1] - p[1]
    for d, lo, hi, v in ((dx, b.x0 - 0.5, b.x1 + 0.5, p[0]), (dy, b.y0 - 0.5, b.y1 + 0.5, p[1])):
        if d == 0.0:
            if not lo <= v <= hi:
                return False
            continue
        a, c = (lo - v) / d, (hi - v) / d
        t0, t1 = max(t0, min(a, c)), min(t1, max(a, c))
    return t0 <= t1


def test_c4_obstacles_blocks_every_paper_robots_straight_line_to_the_goal() -> None:
    cfg = resolve_config("C4-obstacles")
    blocks = cfg.world_spec.obstacles
    assert len(blocks) == 3
    goal = (float(PAPER_GOAL[0]), float(PAPER_GOAL[1]))
    for slot, start in zip(cfg.robots, PAPER_STARTS, strict=True):
        assert slot.start == (float(start[0]), float(start[1]))
        hits = [b for b in blocks if _segment_hits_rect(slot.start, goal, b)]
        assert hits, f"{slot.robot_id}: the straight line to the goal crosses no obstacle"
        # and deep inside, not at a corner: the line's point 8 along it lies in the block
        d = math.dist(slot.start, goal)
        px = slot.start[0] + 8.0 * (goal[0] - slot.start[0]) / d
        py = slot.start[1] + 8.0 * (goal[1] - slot.start[1]) / d
        assert cfg.world_spec.blocked_patch(math.floor(px + 0.5), math.floor(py + 0.5)), slot.robot_id
        # the start heading is 90 deg clockwise of the goal direction (to 0.1 deg)
        toward = towards(cfg.world_spec, *slot.start, *PAPER_GOAL)
        assert toward is not None and slot.heading is not None
        assert abs((slot.heading - toward - 90.0 + 180.0) % 360.0 - 180.0) < 0.06


def test_c4_obstacles_is_c4_on_another_task() -> None:
    c4, obst = resolve_config("C4").model_dump(), resolve_config("C4-obstacles").model_dump()
    differ = sorted(k for k in c4 if c4[k] != obst[k])
    assert differ == ["config", "roster", "world"]


def test_facing_the_goal_the_straight_line_is_a_trap() -> None:
    # the paper's robots (facing the goal) under C4-obstacles' layout with the regional rule:
    # every robot walks its straight line into its block and stays there until T_max
    cfg = resolve_config("C3", {"world": resolve_config("C4-obstacles").world.model_dump()},
                         [("max_ticks", 60)])  # fmt: skip
    agents = [RobotAgent(cfg, i) for i in range(3)]
    rollout = Rollout(cfg.world_spec, cfg.goal, cfg.max_ticks, 1, [(a.robot_id, a.start) for a in agents])
    while not rollout.finished:
        for agent in agents:
            rid = agent.robot_id
            if rid in rollout.active() and not rollout.settle_if_on_goal(rid):
                action = agent.act(rollout.observe(rid)).action
                rollout.step(rid, action, rollout.policy_motion(rid, action, agent.policy))
        rollout.advance_tick()
    for agent in agents:
        outcome = rollout.outcome(agent.robot_id)
        assert outcome is not None and not outcome.success
        # the line enters the block's square hull 4.63 along it (e.g. r1: y = 40 - 0.756 t reaches
        # 36.5); steps of 1.5 end at 1.5, 3.0, 4.5; the unit step to 5.5 is blocked: d = d0 - 4.5
        assert outcome.final_distance == pytest.approx(math.hypot(39.0, 45.0) - 4.5)


# ---------------------------------------------------------------- live telemetry


def test_the_view_carries_the_runs_obstacles_to_the_page_and_none_for_the_open_world() -> None:
    from contracts import keys
    from contracts import messages as m
    from crossllm.view.state import ViewState
    from services.run_dir import resolved_config_dict

    def world_of(preset: str) -> dict[str, object]:
        state = ViewState("v-run")
        cfg = resolved_config_dict(resolve_config(preset, overrides=[("rounds", 2)]))
        restore = m.Restore(stage="policy", round=1, epoch=1)
        state.on_config(
            keys.world_config("v-run"), m.ConfigReply(run_id="v-run", config=cfg, restore=restore), 1.0
        )
        world = state.snapshot()["run"]["config"]["world"]
        assert isinstance(world, dict)
        return world

    assert world_of("C4-obstacles")["obstacles"] == [
        [42, 32, 46, 36],
        [-26, 32, -22, 36],
        [-26, -46, -22, -42],
    ]
    assert world_of("C4") == {"min": -50, "max": 50, "topology": "box"}


# ---------------------------------------------------------------- the oracle's own rule, same hand cases


@pytest.mark.parametrize(
    ("blocks", "torus", "start", "dist", "expected"),
    [
        (((2, -1, 2, 1),), False, (0.0, 0.0, 90.0), 3.5, (1.0, 0.0)),  # blocked at the second unit step
        (((4, -1, 4, 1),), False, (0.0, 0.0, 90.0), 3.5, (3.0, 0.0)),  # the remainder jump is blocked
        (((1, -1, 1, 1),), False, (0.0, 0.0, 90.0), 2.7, (0.0, 0.0)),  # no jump past a blocked step
        (((1, 0, 1, 0),), False, (0.4, 0.0, 45.0), 1.0, (0.4 + math.sqrt(0.5), math.sqrt(0.5))),  # clip
        (((2, 0, 2, 2), (0, 2, 2, 2)), False, (0.0, 0.0, 45.0), 3.0, (math.sqrt(2.0), math.sqrt(2.0))),
        (((-50, -1, -50, 1),), True, (50.0, 0.0, 90.0), 1.5, (50.0, 0.0)),  # wrapped into an obstacle
        (((-49, -1, -49, 1),), True, (50.0, 0.0, 90.0), 1.5, (-50.0, 0.0)),
    ],
)
def test_the_oracle_and_the_world_agree_with_the_hand_values(
    blocks: tuple[tuple[int, int, int, int], ...],
    torus: bool,
    start: tuple[float, float, float],
    dist: float,
    expected: tuple[float, float],
) -> None:
    from tests.oracle import netlogo

    x, y, h = start
    grid = netlogo.Grid(torus=torus, blocks=blocks)
    assert netlogo.fd(grid, x, y, h, dist) == pytest.approx(expected, abs=1e-12)
    world = WorldSpec(topology="torus" if torus else "box", obstacles=tuple(Block(*b) for b in blocks))
    after = forward(world, Pose(x, y, h), dist)
    assert (after.x, after.y) == pytest.approx(expected, abs=1e-12)
