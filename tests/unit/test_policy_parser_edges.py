"""Survivors of the first full `make mutation` run in policy (issue #13 item 3): the parser's
trailing-comma fallback, span budget, escapes, nesting, doubled braces, an empty object, fenced
JSON against prose; the sanitizer's hyphenated action names, nestings, platform caps and text cap;
the system prompt's exact lines (paper world; obstacles and a noisy platform) and the refinement
prompt's board and roles.

Expected values are literals written by hand from SPEC section 2 and the docstrings.
"""

from __future__ import annotations

import json
import re
from typing import Any

import pytest

from contracts import messages as m
from shared.policy.parsing import parse_policy_reply, recover_dicts
from shared.policy.prompts import init_messages, refine_messages
from shared.policy.schema import (
    DEFAULT_POLICY,
    Action,
    PlatformCaps,
    clamp_to_platform,
    clean_text,
    sanitize_policy,
)
from shared.robot.board import Board
from shared.robot.ucb import Arm

# ---- parsing ----------------------------------------------------------------------------------


def test_trailing_commas_are_dropped_when_json_literals_rule_out_a_python_dict() -> None:
    # `true` / `null` are not Python, so only the third attempt (JSON minus trailing commas) reads it
    reply = '{"step_size": 2.0, "far_aligned": "FORWARD", "ok": true, "seen": [1, 2,], "x": null,}'
    assert parse_policy_reply(reply) == {
        "step_size": 2.0, "far_aligned": "FORWARD", "ok": True, "seen": [1, 2], "x": None,
    }  # fmt: skip
    assert parse_policy_reply('Reply: {"step_size": 2.0, "ok": false,\n} end') == {
        "step_size": 2.0,
        "ok": False,
    }


def test_a_comma_before_a_bracket_inside_a_string_is_text_and_kept() -> None:
    # the reply is read by the trailing-comma attempt (`true`, the final `,}`); the strings are not edited
    assert parse_policy_reply('{"mission": "stop ,} here", "ok": true,}') == {
        "mission": "stop ,} here",
        "ok": True,
    }
    reply = '{"mission": "say \\"x ,]\\" now", "rationale": "", "ok": true, "l": [1 ,\n],}'
    assert parse_policy_reply(reply) == {"mission": 'say "x ,]" now', "rationale": "", "ok": True, "l": [1]}


def test_at_most_64_brace_positions_are_tried() -> None:
    # 63 unclosable `{` first: the object's `{` is the 64th tried and is read
    assert parse_policy_reply("{ " * 63 + '{"step_size": 2.0}') == {"step_size": 2.0}
    # 64 of them: the object's `{` would be the 65th, past the budget
    assert parse_policy_reply("{ " * 64 + '{"step_size": 2.0}') is None


def test_each_object_in_prose_is_found_once() -> None:
    assert recover_dicts('Reply: {"step_size": 2.0} done') == [{"step_size": 2.0}]
    assert recover_dicts('x{"a": 1} and {"b": 2}') == [{"a": 1}, {"b": 2}]


def test_an_empty_object_before_prose_is_a_dict_not_an_unparseable_reply() -> None:
    # a dict with no policy field: every field defaults (SPEC 2), no fallback to the old policy
    assert recover_dicts("{} is all I can say") == [{}]
    assert parse_policy_reply("{} is all I can say") == {}


def test_a_doubled_opening_brace_still_yields_the_object_inside() -> None:
    # `{{` as a format-string escape: the outer `{` never closes, the inner one is the object
    assert parse_policy_reply('Here: {{"step_size": 2.0}') == {"step_size": 2.0}


def test_an_escaped_quote_inside_a_string_does_not_end_it() -> None:
    reply = 'Policy: {"mission": "a \\"b", "step_size": 2.0} done'
    assert parse_policy_reply(reply) == {"mission": 'a "b', "step_size": 2.0}


def test_a_nested_object_is_kept_whole_with_its_outer_text_fields() -> None:
    reply = 'Reply: {"mission": "m", "policy": {"step_size": 2.0}} end'
    assert parse_policy_reply(reply) == {"mission": "m", "policy": {"step_size": 2.0}}


def test_a_whole_json_reply_wins_over_a_fence_quoted_in_one_of_its_strings() -> None:
    reply = '{"rationale": "as in ```{\'x\': 1}```", "step_size": 2.0}'
    assert parse_policy_reply(reply) == {"rationale": "as in ```{'x': 1}```", "step_size": 2.0}


def test_a_fenced_object_wins_over_a_policy_restated_in_the_prose_before_it() -> None:
    reply = 'Old: {"step_size": 1.0}\n```json\n{"step_size": 2.0}\n```'
    assert recover_dicts(reply) == [{"step_size": 2.0}]
    assert parse_policy_reply(reply) == {"step_size": 2.0}


# ---- schema -----------------------------------------------------------------------------------


def test_hyphenated_action_names_are_read() -> None:
    policy, report = sanitize_policy({"far_aligned": "turn-only", "far_misaligned": " Forward-Small "})
    assert policy.far_aligned is Action.TURN_ONLY
    assert policy.far_misaligned is Action.FORWARD_SMALL
    assert "far_aligned" not in report.defaulted and "far_misaligned" not in report.defaulted


@pytest.mark.parametrize("nest", ["policy", "motion", "parameters", "regional_actions", "rho", "actions"])
def test_every_nesting_models_write_is_flattened(nest: str) -> None:
    policy, report = sanitize_policy({nest: {"step_size": 2.5, "far_aligned": "TURN_ONLY"}})
    assert policy.step_size == 2.5 and policy.far_aligned is Action.TURN_ONLY
    assert report.defaulted == (
        "near_step_size", "max_turn_deg", "align_threshold_deg", "near_distance",
        "far_misaligned", "near_misaligned", "near_aligned",
    )  # fmt: skip


def test_a_value_exactly_at_the_platform_cap_is_not_reported_clamped() -> None:
    caps = PlatformCaps(max_step=2.0, max_turn_deg=30.0)
    policy, report = sanitize_policy({"step_size": 2.0}, caps=caps)
    assert policy.step_size == 2.0 and policy.max_turn_deg == 30.0  # the default omega = the cap
    assert report.clamped == ()
    assert clamp_to_platform(DEFAULT_POLICY, PlatformCaps(max_step=1.5, max_turn_deg=30.0)) == (
        DEFAULT_POLICY,
        (),
    )
    # one above: moved and named
    moved, names = clamp_to_platform(DEFAULT_POLICY, PlatformCaps(max_step=1.0, max_turn_deg=30.0))
    assert names == ("step_size",) and moved.step_size == 1.0


def test_platform_caps_at_the_schema_minimum_are_allowed() -> None:
    caps = PlatformCaps(max_step=0.5, max_turn_deg=3.0)
    assert caps.ranges() == {
        "step_size": (0.5, 0.5), "near_step_size": (0.01, 0.5), "max_turn_deg": (3.0, 3.0),
        "align_threshold_deg": (1.0, 45.0), "near_distance": (1.0, 10.0),
    }  # fmt: skip


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_step": 3.5}, "platform max_step 3.5 is outside (0.5, 3.0)"),
        ({"max_step": 0.25}, "platform max_step 0.25 is outside (0.5, 3.0)"),
        ({"max_turn_deg": 61.0}, "platform max_turn_deg 61.0 is outside (3.0, 60.0)"),
    ],
)
def test_platform_caps_outside_the_schema_are_refused_by_name(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        PlatformCaps(**kwargs)


def test_a_non_string_text_is_capped_before_its_whitespace_collapses() -> None:
    # str() = "['" + 20 spaces + "abc']" (27 chars); the first 4 * 5 = 20 are "['" and 18 spaces
    assert clean_text([" " * 20 + "abc"], limit=5) == "['"
    assert clean_text([" " * 10 + "abc"], limit=5) == "[' ab"  # 17 chars, all kept, then cut to 5


def test_a_value_too_large_to_print_is_written_empty() -> None:
    assert clean_text(10**5000) == ""  # str() of an int past 4300 digits raises ValueError


# ---- prompts ----------------------------------------------------------------------------------

WORLD = {"min": -50, "max": 50, "topology": "box"}
START = {"x": 1.0, "y": -2.5, "heading": 90.0, "distance": 12.25}
POLICY = {"step_size": 1.5, "near_step_size": 0.5, "max_turn_deg": 30.0, "align_threshold_deg": 10.0,
          "near_distance": 5.0, "far_misaligned": "TURN_AND_FORWARD", "far_aligned": "FORWARD",
          "near_misaligned": "TURN_ONLY", "near_aligned": "FORWARD_SMALL"}  # fmt: skip

HEAD = [
    "You write the navigation policy of one mobile robot in a 2-D grid world. The world spans patches "
    "-50..50 on x and y (box edges). The goal is the patch (10, -5); a round succeeds when the robot's "
    "patch equals the goal patch and times out after 1000 ticks. Headings are degrees, 0 = north (+y), "
    "90 = east (+x), clockwise; the angle error e is the signed turn from the heading to the goal "
    "direction, in (-180, 180].",
    "Actions (the local controller picks one per tick): FORWARD, FORWARD_SMALL, TURN_ONLY, "
    "TURN_AND_FORWARD, TURN_AND_FORWARD_SMALL. FORWARD moves step_size; FORWARD_SMALL moves "
    "near_step_size; TURN_ONLY rotates toward the goal by min(max_turn_deg, |e|); "
    "TURN_AND_FORWARD(_SMALL) rotates the same way, then moves.",
    "Your policy recommends an action per region: near = distance <= near_distance, aligned = "
    "|e| <= align_threshold_deg. A learned controller uses it as a prior and may deviate.",
]
TAIL = [
    "Regional actions (one of the action names):",
    "- far_misaligned: action when far and misaligned",
    "- far_aligned: action when far and aligned",
    "- near_misaligned: action when near and misaligned",
    "- near_aligned: action when near and aligned",
    "Also write four short texts for the other robots: mission, rationale, expected_dqn_improvement, "
    "cross_llm_summary.",
    "Reply with ONE JSON object with exactly these keys: step_size, near_step_size, max_turn_deg, "
    "align_threshold_deg, near_distance, far_misaligned, far_aligned, near_misaligned, near_aligned, "
    "mission, rationale, expected_dqn_improvement, cross_llm_summary. No other text.",
]


def _ranges(step: float, turn: float, near: float) -> list[str]:
    return [
        "Numeric fields (values outside the range are clamped):",
        f"- step_size in [0.5, {step}]: delta, forward distance of FORWARD and TURN_AND_FORWARD",
        f"- near_step_size in [0.01, {near}]: delta_near, forward distance of FORWARD_SMALL and "
        "TURN_AND_FORWARD_SMALL",
        f"- max_turn_deg in [3.0, {turn}]: omega, largest rotation toward the goal per tick, degrees",
        "- align_threshold_deg in [1.0, 45.0]: alpha, |angle error| <= alpha counts as aligned, degrees",
        "- near_distance in [1.0, 10.0]: d_near, distance <= d_near counts as near",
    ]


def test_the_paper_system_prompt_line_by_line() -> None:
    messages = init_messages(
        robot_id="r0", model="m", rounds_total=30, goal=(10, -5), world=WORLD, max_ticks=1000, start=START
    )
    assert messages[0]["role"] == "system"
    assert messages[0]["content"].split("\n") == HEAD + _ranges(3.0, 60.0, 1.0) + TAIL


def _best(rid: str, round_index: int, tick: int) -> m.BestRecordMsg:
    return m.BestRecordMsg(robot_id=rid, round=round_index, finish_tick=tick, policy=POLICY)


def _entry(
    rid: str, success: bool, tick: int, arms: tuple[str | None, str | None], mission: str
) -> m.RoundSummaryMsg:
    return m.RoundSummaryMsg(
        slot=0,
        robot_id=rid, model="m", round=1, success=success, finish_tick=tick, final_x=0.0, final_y=0.0,
        final_heading=0.0, final_distance=0.0, policy=POLICY, policy_source="llm", mission=mission,
        rationale="", expected_dqn_improvement="", cross_llm_summary="s" if mission else "",
        current_arm=arms[0], next_arm=arms[1], ucb_credit=None, episode_reward=None, epsilon=None,
        action_counts={}, mean_loss=None, best=_best(rid, 1, tick) if success else None,
    )  # fmt: skip


def _refine(
    world: dict[str, Any],
    platform: dict[str, Any] | None,
    board: Board | None,
    best_own: m.BestRecordMsg | None = None,
) -> list[dict[str, str]]:
    return refine_messages(
        robot_id="r1", model="m", policy_round=2, rounds_total=3, goal=(10, -5), world=world,
        max_ticks=1000, start=START, current_policy=POLICY, history=[], best_own=best_own, board=board,
        mode=Arm.KEEP_CURRENT, platform=platform,
    )  # fmt: skip


def test_obstacles_and_a_step_noise_platform_in_the_system_prompt_line_by_line() -> None:
    world = {
        **WORLD,
        "obstacles": [{"x0": 1, "y0": 2, "x1": 3, "y1": 4}, {"x0": -5, "y0": -5, "x1": -5, "y1": 0}],
    }
    platform = {"max_step": 2.0, "max_turn_deg": 45.0, "step_noise": 0.1, "turn_noise_deg": 0.0}
    system = _refine(world, platform, None)[0]["content"]
    obstacles = (
        "Obstacles (rectangles of patches, inclusive): x 1..3, y 2..4; x -5..-5, y -5..0. A move stops "
        "before a unit step that would end on an obstacle patch, as it stops at the world's edge, and the "
        "robot keeps its heading: a robot facing an obstacle that lies toward the goal stays stuck until "
        "the controller moves it on a heading off the goal direction (FORWARD while misaligned)."
    )
    platform_line = (
        "Your robot's platform moves at most 2.0 per tick and turns at most 45.0 deg per tick: step_size "
        "and near_step_size above 2.0, and max_turn_deg above 45.0, are clamped to them. Actuation is "
        "noisy: the executed step deviates by a relative sd of 0.1, the executed turn by an sd of 0.0 deg."
    )
    assert system.split("\n") == [*HEAD, obstacles, platform_line, *_ranges(2.0, 45.0, 1.0), *TAIL]


def test_the_refinement_prompt_board_lines_roles_and_context_board() -> None:
    board = Board(
        1,
        (
            _entry("r1", True, 40, (None, None), ""),
            _entry("r2", False, 1000, ("SMALL_MUTATION", "EXPLORE_NEW"), "go"),
        ),
        _best("r1", 1, 40),
    )
    messages = _refine(WORLD, None, board, _best("r1", 1, 33))
    assert [sorted(m) for m in messages] == [["content", "role"], ["content", "role"]]
    assert [m["role"] for m in messages] == ["system", "user"]
    user = messages[1]["content"]
    assert user.startswith(
        "You are robot r1. Write the policy for round 2 of 3.\nYour best so far: tick 33 in round 1.\n"
    )
    assert (
        "\nShared board after round 1:\n"
        "- r1 (m): reached the goal at tick 40; advice - -> -; mission: -; summary: -\n"
        "- r2 (m): timed out (1000); advice SMALL_MUTATION -> EXPLORE_NEW; mission: go; summary: s\n"
        "Best shared policy: r1, tick 40.\n"
    ) in user
    context = json.loads(user.split("<context>\n", 1)[1].split("\n</context>", 1)[0])
    assert [(e["robot_id"], e["success"], e["finish_tick"], e["mission"]) for e in context["board"]] == [
        ("r1", True, 40, ""),
        ("r2", False, 1000, "go"),
    ]
