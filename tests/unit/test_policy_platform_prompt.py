"""Survivors of `make mutation` in policy and world after issue #11 landed (a seeded sample of 80,
seed 1): the platform and board parts of the refinement prompt, the parser's nesting scan and key
union, the text cleaner. Expected values are written out by hand."""

from __future__ import annotations

import json
from typing import Any

from contracts import messages as m
from shared.policy.parsing import _carries_policy, _nesting_depth
from shared.policy.prompts import refine_messages
from shared.policy.schema import clean_text
from shared.robot.board import Board
from shared.robot.ucb import Arm

POLICY = {"step_size": 1.5, "near_step_size": 0.5, "max_turn_deg": 30.0, "align_threshold_deg": 10.0,
          "near_distance": 5.0, "far_misaligned": "TURN_AND_FORWARD", "far_aligned": "FORWARD",
          "near_misaligned": "TURN_ONLY", "near_aligned": "FORWARD_SMALL"}  # fmt: skip
SLOW = {"max_step": 1.0, "max_turn_deg": 30.0, "step_noise": 0.0, "turn_noise_deg": 5.0}


def _entry(rid: str, next_arm: str | None) -> m.RoundSummaryMsg:
    return m.RoundSummaryMsg(
        slot=0,
        robot_id=rid, model="m", round=1, success=True, finish_tick=40, final_x=0.0, final_y=0.0,
        final_heading=0.0, final_distance=0.0, policy=POLICY, policy_source="llm", mission="",
        rationale="", expected_dqn_improvement="", cross_llm_summary="", current_arm=None,
        next_arm=next_arm, ucb_credit=None, episode_reward=None, epsilon=None, action_counts={},
        mean_loss=None, best=m.BestRecordMsg(robot_id=rid, round=1, finish_tick=40, policy=POLICY),
    )  # fmt: skip


def _refine(platform: dict[str, Any] | None, board: Board | None) -> tuple[str, str, dict[str, Any]]:
    messages = refine_messages(
        robot_id="r1", model="m", policy_round=2, rounds_total=3, goal=(10, -5),
        world={"min": -50, "max": 50, "topology": "box"}, max_ticks=1000,
        start={"x": 49.0, "y": 40.0, "heading": 225.0, "distance": 58.0}, current_policy=POLICY,
        history=[], best_own=None, board=board, mode=Arm.KEEP_CURRENT, platform=platform,
    )  # fmt: skip
    system, user = messages[0]["content"], messages[1]["content"]
    context = json.loads(user.split("<context>\n", 1)[1].split("\n</context>", 1)[0])
    return system, user, context


def test_the_refinement_context_carries_the_platform_and_its_capped_ranges() -> None:
    _, _, context = _refine(SLOW, None)
    assert context["platform"] == SLOW
    # the schema's ranges capped: step 0.5..3 -> 0.5..1, near 0.01..1 stays, turn 3..60 -> 3..30
    assert context["ranges"]["step_size"] == [0.5, 1.0]
    assert context["ranges"]["near_step_size"] == [0.01, 1.0]
    assert context["ranges"]["max_turn_deg"] == [3.0, 30.0]
    _, _, plain = _refine(None, None)
    assert "platform" not in plain and plain["ranges"]["step_size"] == [0.5, 3.0]


def test_turn_noise_alone_is_stated_and_no_noise_adds_nothing() -> None:
    system, _, _ = _refine(SLOW, None)
    assert "Actuation is noisy" in system and "an sd of 5.0 deg" in system
    quiet, _, _ = _refine({**SLOW, "turn_noise_deg": 0.0}, None)
    assert "Actuation is noisy" not in quiet and "None" not in quiet
    assert "are clamped to them.\n" in quiet


def test_the_board_in_the_prompt_shows_a_missing_next_arm_as_a_dash_and_the_best_shared() -> None:
    board = Board(
        1,
        (_entry("r1", None), _entry("r2", "EXPLORE_NEW")),
        m.BestRecordMsg(robot_id="r2", round=1, finish_tick=33, policy=POLICY),
    )
    _, user, context = _refine(None, board)
    assert "- r1 (m): reached the goal at tick 40; advice - -> -; mission: -; summary: -" in user
    assert "- r2 (m): reached the goal at tick 40; advice - -> EXPLORE_NEW;" in user
    assert context["best_shared"] == {"robot_id": "r2", "round": 1, "finish_tick": 33, "policy": POLICY}


def test_the_nesting_scan_counts_one_level_per_bracket_and_only_brackets() -> None:
    assert _nesting_depth("[[[]" + "[[") == 4  # 1 2 3, back to 2, then 3 4
    assert _nesting_depth("[[X[") == 3  # a letter closes nothing
    assert _nesting_depth("{}{}") == 1


def test_policy_keys_of_every_nesting_count() -> None:
    # the motion nesting carries a policy field, the later regional one does not: still a policy
    assert _carries_policy({"motion": {"step_size": 1.0}, "regional_actions": {"note": "x"}})
    assert not _carries_policy({"motion": {"note": "x"}, "regional_actions": {"other": 1}})


def test_a_non_string_text_value_is_written_as_its_own_str() -> None:
    assert clean_text(12.5) == "12.5"
    assert clean_text(["go", "north"]) == "['go', 'north']"
