"""Missing hand cases of issue #13 item 6, every expectation computed by hand.

1. TURN_AND_FORWARD(_SMALL) at e != 0 earns no corrective bonus and no TURN_ONLY penalty: the turn
   term of Table I applies to TURN_ONLY only (SPEC 5).
2. `fd` when the box edge stops a move (SPEC 1 and 10): unit steps while each stays inside
   [-50.5, 50.5); a blocked unit step ends the loop; the remainder is tried once as a jump; the
   exported `forward` is the commanded distance even where the edge stops the move.
3. epsilon is recorded (in the Choice and in ticks.csv) BEFORE the update that follows the action.

DEFAULT_POLICY: delta 1.5, delta_near 0.5, omega 30, alpha 10, d_near 5; goal (10, -5).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.config import resolve_config
from shared.control.controllers import DqnController, learner_spec
from shared.control.rewards import c4_reward
from shared.experiment import run_experiment
from shared.exports import tick_row
from shared.llm.writers import StubPolicyWriter
from shared.policy.schema import DEFAULT_POLICY, Action
from shared.world.geometry import Pose, WorldSpec, forward
from shared.world.rollout import Rollout

GOAL = (10, -5)
BOX = WorldSpec()  # patches -50..50, edge at -50.5 / +50.5


def _step(start: Pose, action: Action, max_ticks: int = 1000):  # type: ignore[no-untyped-def]
    rollout = Rollout(BOX, GOAL, max_ticks, 1, [("r1", start)])
    return rollout.step("r1", action, rollout.policy_motion("r1", action, DEFAULT_POLICY))


# ---- 1. TURN_AND_FORWARD without the corrective bonus ----------------------------------------------
def test_turn_and_forward_far_at_e30_is_the_base_penalty_only() -> None:
    # (10, 15) heading 150: towards 180, d = 20, e = 30. TAF: turn +30 -> 180, fd 1.5 -> (10, 13.5)
    t = _step(Pose(10.0, 15.0, 150.0), Action.TURN_AND_FORWARD)
    assert (t.before.distance, t.before.angle_error, t.turn_deg, t.forward) == (20.0, 30.0, 30.0, 1.5)
    assert t.after.y == pytest.approx(13.5, abs=1e-12) and t.after.heading == 180.0
    assert t.distance_next == pytest.approx(18.5, abs=1e-12)
    assert t.angle_error_next == pytest.approx(0.0, abs=1e-9)
    # -0.01 base only: not away, far, and a TURN_AND_FORWARD gets neither +0.005 (corrective: it
    # would be |30| > 10 and |0| < 30) nor -0.01 (the non-corrective TURN_ONLY penalty)
    r = c4_reward(DEFAULT_POLICY, t.action, 20.0, 30.0, t.distance_next, t.angle_error_next, False, False)
    assert r == pytest.approx(-0.01, abs=1e-12)


def test_turn_and_forward_near_at_e30_pays_the_large_motion_penalty_but_gets_no_bonus() -> None:
    # (10, -1) heading 150: d = 4 (near), e = 30. TAF -> heading 180, fd 1.5 -> (10, -2.5): d = 2.5
    t = _step(Pose(10.0, -1.0, 150.0), Action.TURN_AND_FORWARD)
    assert t.distance_next == pytest.approx(2.5, abs=1e-12)
    # -0.01 base - 0.01 near large motion (d_t = 4 <= 5, not on goal, TAF) = -0.02 (a bonus: -0.015)
    r = c4_reward(DEFAULT_POLICY, t.action, 4.0, 30.0, t.distance_next, t.angle_error_next, False, False)
    assert r == pytest.approx(-0.02, abs=1e-12)
    # TURN_AND_FORWARD_SMALL from the same pose: fd 0.5 -> (10, -1.5), d = 3.5; not a large motion
    # and no turn term: -0.01 base only
    small = _step(Pose(10.0, -1.0, 150.0), Action.TURN_AND_FORWARD_SMALL)
    assert small.distance_next == pytest.approx(3.5, abs=1e-12)
    r = c4_reward(DEFAULT_POLICY, small.action, 4.0, 30.0, small.distance_next, small.angle_error_next,
                  False, False)  # fmt: skip
    assert r == pytest.approx(-0.01, abs=1e-12)


def test_turn_and_forward_near_moving_away_at_e150(monkeypatch: pytest.MonkeyPatch) -> None:
    # (10, -1) heading 30: towards 180, d = 4, e = 180 - 30 = 150. TAF: turn +min(30, 150) = 30 ->
    # heading 60, fd 1.5 -> x = 10 + 1.5 sin 60 = 11.2990381, y = -1 + 1.5 cos 60 = -0.25;
    # d' = sqrt(1.2990381^2 + 4.75^2) = sqrt(1.6875 + 22.5625) = sqrt(24.25) = 4.9244289;
    # towards' = atan2(-1.2990381, -4.75) = 195.2953443 deg, e' = 195.2953443 - 60 = 135.2953443
    t = _step(Pose(10.0, -1.0, 30.0), Action.TURN_AND_FORWARD)
    assert (t.turn_deg, t.forward, t.after.heading) == (30.0, 1.5, 60.0)
    assert t.after.x == pytest.approx(11.2990381057, abs=1e-9)
    assert t.after.y == pytest.approx(-0.25, abs=1e-12)
    assert t.distance_next == pytest.approx(4.9244289009, abs=1e-9)
    assert t.angle_error_next == pytest.approx(135.2953443014, abs=1e-9)
    # -0.01 base - 0.02 away (4.924 > 4) - 0.05 near-away (d_t = 4 <= 5) - 0.01 near large motion
    # = -0.09; |e| fell from 150 to 135.3, so a (wrong) corrective bonus would give -0.085
    expected = -0.09
    r = c4_reward(DEFAULT_POLICY, t.action, 4.0, 150.0, t.distance_next, t.angle_error_next, False, False)
    assert r == pytest.approx(expected, abs=1e-12)
    # the same number through the controller's learn (the glue)
    cfg = resolve_config("C4", overrides=[("rounds", 1), ("max_ticks", 50)])
    controller = DqnController(cfg, learner_spec(cfg), np.random.default_rng(0))
    controller.choose(DEFAULT_POLICY, t.before)
    assert controller.learn(DEFAULT_POLICY, t).reward == pytest.approx(expected, abs=1e-12)


# ---- 2. fd at the box edge ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("x", "heading", "dist", "x_after"),
    [
        # 49.8 + 1 = 50.8 >= 50.5: the unit step is blocked; the jump 49.8 + 1.5 = 51.3 too: no move
        (49.8, 90.0, 1.5, 49.8),
        # 48.2 -> 49.2 -> 50.2 (both < 50.5), remainder 0.5: 50.7 blocked -> stops at 50.2
        (48.2, 90.0, 2.5, 50.2),
        # 48.0 -> 49.0 -> 50.0, remainder 0.4: 50.4 < 50.5 fits -> 50.4
        (48.0, 90.0, 2.4, 50.4),
        # 49.5 + 1 = 50.5 is outside the half-open box: blocked; the jump is the same 50.5: no move
        (49.5, 90.0, 1.0, 49.5),
        # 49.9 + 0.5 = 50.4 fits (a move shorter than 1 is only the jump)
        (49.9, 90.0, 0.5, 50.4),
        # west: -49.5 - 1 = -50.5 is inside (the lower edge belongs to the box) -> -50.5
        (-49.5, 270.0, 1.0, -50.5),
        # west: -49.9 - 1 = -50.9 blocked; jump -49.9 - 0.7 = -50.6 < -50.5 blocked: no move
        (-49.9, 270.0, 0.7, -49.9),
        # a blocked unit step ends the loop even when a shorter remainder would have fitted: 49.6 + 1
        # = 50.6 blocked, then the WHOLE remaining 1.2 is tried: 50.8 blocked -> no move
        (49.6, 90.0, 1.2, 49.6),
    ],
)
def test_forward_at_the_box_edge(x: float, heading: float, dist: float, x_after: float) -> None:
    moved = forward(BOX, Pose(x, 0.0, heading), dist)
    assert moved.x == pytest.approx(x_after, abs=1e-9)
    assert moved.y == pytest.approx(0.0, abs=1e-9) and moved.heading == heading


def test_forward_at_the_top_edge_with_a_diagonal_heading() -> None:
    # heading 0 (north) from y = 49.7: 50.7 blocked; 1.5 jump 51.2 blocked: no move
    assert forward(BOX, Pose(0.0, 49.7, 0.0), 1.5) == Pose(0.0, 49.7, 0.0)
    # heading 45 from (49.0, 0.0), fd 1.5: unit step (49.7071, 0.7071) fits; remainder 0.5 ->
    # (49.7071 + 0.3536, ...) = (50.0607, 1.0607) fits -> x = 49 + 1.5 * sin 45 = 50.0606602
    moved = forward(BOX, Pose(49.0, 0.0, 45.0), 1.5)
    assert moved.x == pytest.approx(49.0 + 1.5 * math.sqrt(0.5), abs=1e-9)
    assert moved.y == pytest.approx(1.5 * math.sqrt(0.5), abs=1e-9)
    # heading 45 from (49.5, 0.0), fd 1.5: unit step x = 50.2071 fits; the jump to x = 50.5607
    # does not -> stops after the unit step at (50.2071068, 0.7071068)
    moved = forward(BOX, Pose(49.5, 0.0, 45.0), 1.5)
    assert moved.x == pytest.approx(50.2071067812, abs=1e-9)
    assert moved.y == pytest.approx(0.7071067812, abs=1e-9)


def test_a_move_stopped_by_the_edge_exports_the_commanded_forward() -> None:
    # (50.2, 0) heading 90, FORWARD: 51.2 and 51.7 both blocked -> the robot stays where it is
    t = _step(Pose(50.2, 0.0, 90.0), Action.FORWARD)
    assert (t.after.x, t.after.y, t.after.heading) == (50.2, 0.0, 90.0)
    assert t.forward == 1.5  # SPEC 10: the commanded distance, not the 0 actually moved
    # d = sqrt(40.2^2 + 5^2) before and after: not away -> only the -0.01 base
    assert t.distance_next == t.before.distance == pytest.approx(40.5097519, abs=1e-6)
    cfg = resolve_config("C4", overrides=[("rounds", 1), ("max_ticks", 50)])
    controller = DqnController(cfg, learner_spec(cfg), np.random.default_rng(0))
    choice = controller.choose(DEFAULT_POLICY, t.before)
    learned = controller.learn(DEFAULT_POLICY, t)
    assert learned.reward == pytest.approx(-0.01, abs=1e-12)
    row = tick_row("edge", t, choice, learned)
    assert (row.x, row.x_next, row.forward, row.turn_deg) == (50.2, 50.2, 1.5, 0.0)


# ---- 3. epsilon recorded before its update -----------------------------------------------------------
def test_epsilon_in_the_choice_is_the_one_used_before_the_update() -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 1), ("max_ticks", 50)])
    controller = DqnController(cfg, learner_spec(cfg), np.random.default_rng(3))
    t = _step(Pose(10.0, 15.0, 150.0), Action.TURN_AND_FORWARD)
    seen = []
    for _ in range(34):
        choice = controller.choose(DEFAULT_POLICY, t.before)
        learned = controller.learn(DEFAULT_POLICY, t)
        seen.append((choice.epsilon, learned.loss is not None, controller.agent.epsilon))
    # transitions 1..31: stored, no update (fewer than 32), epsilon stays 1.0
    assert seen[:31] == [(1.0, False, 1.0)] * 31
    # the 32nd is chosen with 1.0; its learn runs the first update: max(0.05, 0.997 * 1.0) = 0.997
    assert seen[31] == (1.0, True, 0.997)
    # the 33rd is chosen with 0.997, then 0.997^2 = 0.994009; the 34th with 0.994009
    assert seen[32][0] == 0.997 and seen[32][2] == pytest.approx(0.994009, abs=1e-15)
    assert seen[33][0] == pytest.approx(0.994009, abs=1e-15)
    assert seen[33][2] == pytest.approx(0.991026973, abs=1e-15)  # 0.997^3


def test_ticks_csv_epsilon_is_the_value_before_each_update() -> None:
    # RL-only (no LLM, DEFAULT_POLICY), 36 ticks: every start is sqrt(39^2 + 45^2) = 59.55 from the
    # goal and 36 * 1.5 = 54 < 59.55, so every robot acts at all 36 ticks and times out
    cfg = resolve_config("RL-only", overrides=[("rounds", 1), ("max_ticks", 36), ("seed", 5)])
    result = run_experiment(cfg, StubPolicyWriter(cfg.seed), "eps")
    for robot in ("r1", "r2", "r3"):
        rows = sorted((r for r in result.ticks if r.robot_id == robot), key=lambda r: r.tick)
        assert [r.tick for r in rows] == list(range(36))
        eps = [r.epsilon for r in rows]
        # ticks 0..31: 1.0 (the update after the 32nd stored transition comes after its selection);
        # tick 32: 0.997; 33: 0.997^2 = 0.994009; 34: 0.997^3 = 0.991026973; 35: 0.997^4 = 0.988053892081
        assert eps[:32] == [1.0] * 32
        assert eps[32:] == pytest.approx([0.997, 0.994009, 0.991026973, 0.988053892081], abs=1e-15)
        (record,) = [r for r in result.records if r.robot_id == robot]
        # 5 updates (after transitions 32..36): epsilon_end = 0.997^5 = 0.985089730404757
        assert record.epsilon_end == pytest.approx(0.985089730404757, abs=1e-15)
        assert (record.success, record.finish_tick) == (False, 36)
