"""Policy schema, sanitizer, parser and regional rule (SPEC 2)."""

from typing import Any

import pytest

from shared.policy.parsing import parse_policy_reply, unparseable_reason
from shared.policy.prompts import init_messages, policy_json_schema, refine_messages
from shared.policy.schema import (
    DEFAULT_POLICY,
    Action,
    clean_text,
    policy_from_dict,
    regional_action,
    sanitize_policy,
)
from shared.robot.ucb import Arm

GOOD = {
    "step_size": 2.0,
    "near_step_size": 0.3,
    "max_turn_deg": 45,
    "align_threshold_deg": 12.5,
    "near_distance": 4,
    "far_misaligned": "TURN_AND_FORWARD",
    "far_aligned": "FORWARD",
    "near_misaligned": "TURN_ONLY",
    "near_aligned": "FORWARD_SMALL",
}


def test_default_policy_is_the_spec_decision() -> None:
    assert DEFAULT_POLICY.numeric_vector() == (1.5, 0.5, 30.0, 10.0, 5.0)
    assert (DEFAULT_POLICY.far_misaligned, DEFAULT_POLICY.far_aligned) == (
        Action.TURN_AND_FORWARD,
        Action.FORWARD,
    )
    assert (DEFAULT_POLICY.near_misaligned, DEFAULT_POLICY.near_aligned) == (
        Action.TURN_ONLY,
        Action.FORWARD_SMALL,
    )


def test_action_order_is_the_paper_order() -> None:
    assert [a.value for a in Action] == [
        "FORWARD", "FORWARD_SMALL", "TURN_ONLY", "TURN_AND_FORWARD", "TURN_AND_FORWARD_SMALL",
    ]  # fmt: skip
    assert Action.TURN_ONLY.position == 2


def test_sanitize_clamps_each_range_and_reports_it() -> None:
    raw = {**GOOD, "step_size": 9, "near_step_size": 0.001, "max_turn_deg": 61, "align_threshold_deg": 0,
           "near_distance": 10.5}  # fmt: skip
    policy, report = sanitize_policy(raw)
    assert policy.numeric_vector() == (3.0, 0.01, 60.0, 1.0, 10.0)
    assert set(report.clamped) == {
        "step_size",
        "near_step_size",
        "max_turn_deg",
        "align_threshold_deg",
        "near_distance",
    }
    assert report.defaulted == ()


def test_sanitize_keeps_per_field_defaults_for_missing_or_invalid() -> None:
    raw = {
        "step_size": "2.5",
        "near_step_size": "abc",
        "max_turn_deg": True,
        "align_threshold_deg": float("nan"),
        "far_aligned": "turn only",
        "near_aligned": "JUMP",
    }
    policy, report = sanitize_policy(raw)
    assert policy.step_size == 2.5  # numeric strings validate
    assert policy.near_step_size == 0.5 and policy.max_turn_deg == 30.0 and policy.align_threshold_deg == 10.0
    assert policy.far_aligned is Action.TURN_ONLY  # case and separators normalised
    assert policy.near_aligned is Action.FORWARD_SMALL  # invalid name keeps the default
    assert set(report.defaulted) == {
        "near_step_size", "max_turn_deg", "align_threshold_deg", "near_distance",
        "far_misaligned", "near_misaligned", "near_aligned",
    }  # fmt: skip


def test_sanitize_accepts_nested_policy_and_cleans_text() -> None:
    raw = {"policy": dict(GOOD), "mission": "go\x00 to\n\tthe  goal" + "x" * 700}
    policy, report = sanitize_policy(raw)
    assert policy == policy_from_dict(GOOD)
    assert report.text["mission"].startswith("go to the goal")
    assert len(report.text["mission"]) == 600
    assert clean_text("a\x07b\x1bc") == "a b c"


def test_regional_rule_boundaries_are_inclusive() -> None:
    p = DEFAULT_POLICY  # d_near 5, alpha 10
    assert regional_action(p, 5.0, 10.0) is Action.FORWARD_SMALL  # near, aligned (both <=)
    assert regional_action(p, 5.0, -10.0001) is Action.TURN_ONLY  # near, misaligned
    assert regional_action(p, 5.0001, 10.0) is Action.FORWARD  # far, aligned
    assert regional_action(p, 60.0, 180.0) is Action.TURN_AND_FORWARD  # far, misaligned


@pytest.mark.parametrize(
    "text",
    [
        '{"step_size": 2.0, "far_aligned": "FORWARD"}',
        'Here is the policy:\n```json\n{"step_size": 2.0, "far_aligned": "FORWARD"}\n```\nGood luck!',
        "```\n{'step_size': 2.0, 'far_aligned': 'FORWARD', 'ok': True, 'x': None}\n```",
        "Sure! {'step_size': 2.0, 'far_aligned': 'FORWARD',} hope it helps",
        'Policy: {"step_size": 2.0, "far_aligned": "FORWARD", "note": "uses {braces} and }"}',
        '{"step_size": 2.0, "far_aligned": "FORWARD",}',
    ],
)
def test_parser_recovers_json_or_dict_literal_from_anywhere(text: str) -> None:
    raw = parse_policy_reply(text)
    assert raw is not None
    assert raw["step_size"] == 2.0 and raw["far_aligned"] == "FORWARD"


def test_parser_with_two_objects_prefers_the_one_with_policy_fields() -> None:
    text = 'Format: {"type": "object"} and the answer {"step_size": 1.0} then {"step_size": 2.0}'
    assert parse_policy_reply(text) == {"step_size": 1.0}
    assert parse_policy_reply('{"a": 1} {"b": 2}') == {"a": 1}  # none carries a field: the first


@pytest.mark.parametrize(
    "text",
    [None, "", "I cannot help with that.", '{"step_size": 2.0, "far_aligned": ', "[1, 2, 3]", "{" * 5000,
     "__import__('os').system('echo pwned')", "{'a': __import__('os')}"],
)  # fmt: skip
def test_parser_returns_none_when_no_dict_is_recoverable(text: str | None) -> None:
    assert parse_policy_reply(text) is None


def test_parser_recovers_inner_object_of_a_truncated_outer_one() -> None:
    text = '{"policy": {"step_size": 2.5, "near_distance": 3}, "mission": "unterminated'
    assert parse_policy_reply(text) == {"step_size": 2.5, "near_distance": 3}


def test_policy_from_dict_is_strict() -> None:
    with pytest.raises(ValueError, match="missing"):
        policy_from_dict({"step_size": 1.0})
    with pytest.raises(ValueError, match="invalid"):
        policy_from_dict({**GOOD, "step_size": 99})
    assert policy_from_dict(DEFAULT_POLICY.as_dict()) == DEFAULT_POLICY


# ----------------------------------------------------------------------------------------------------
# Mutation-testing kills for shared/policy (issue #13 item 3): the reply's JSON schema as sent to a
# structured-output backend, and the exact reasons given for an unparseable reply.
#
# Expected values are literals written by hand from the docstrings and SPEC section 2 / 3.


ACTION_ENUM = ["FORWARD", "FORWARD_SMALL", "TURN_ONLY", "TURN_AND_FORWARD", "TURN_AND_FORWARD_SMALL"]


def _number(lo: float, hi: float, doc: str) -> dict[str, Any]:
    return {"type": "number", "minimum": lo, "maximum": hi, "description": doc}


def _region(doc: str) -> dict[str, Any]:
    return {"type": "string", "enum": ACTION_ENUM, "description": doc}


def _schema(text_max: int, **numeric: dict[str, Any]) -> dict[str, Any]:
    props = {
        "step_size": _number(0.5, 3.0, "delta, forward distance of FORWARD and TURN_AND_FORWARD"),
        "near_step_size": _number(
            0.01, 1.0, "delta_near, forward distance of FORWARD_SMALL and TURN_AND_FORWARD_SMALL"
        ),
        "max_turn_deg": _number(3.0, 60.0, "omega, largest rotation toward the goal per tick, degrees"),
        "align_threshold_deg": _number(1.0, 45.0, "alpha, |angle error| <= alpha counts as aligned, degrees"),
        "near_distance": _number(1.0, 10.0, "d_near, distance <= d_near counts as near"),
    }
    props |= numeric
    props |= {
        "far_misaligned": _region("action when far and misaligned"),
        "far_aligned": _region("action when far and aligned"),
        "near_misaligned": _region("action when near and misaligned"),
        "near_aligned": _region("action when near and aligned"),
    }
    for name in ("mission", "rationale", "expected_dqn_improvement", "cross_llm_summary"):
        props[name] = {"type": "string", "maxLength": text_max}
    return {
        "type": "object",
        "properties": props,
        "required": [
            "step_size",
            "near_step_size",
            "max_turn_deg",
            "align_threshold_deg",
            "near_distance",
            "far_misaligned",
            "far_aligned",
            "near_misaligned",
            "near_aligned",
            "mission",
            "rationale",
            "expected_dqn_improvement",
            "cross_llm_summary",
        ],
        "additionalProperties": False,
    }


def test_the_reply_schema_by_default_and_with_integer_fields() -> None:
    schema = policy_json_schema()
    assert schema == _schema(600)
    assert list(schema["properties"]) == list(_schema(600)["properties"])
    integer = policy_json_schema(["max_turn_deg", "step_size"], text_max_chars=40)
    assert integer == _schema(
        40,
        # whole-number bounds: ceil(0.5) = 1, floor(3.0) = 3; ceil(3.0) = 3, floor(60.0) = 60
        step_size={"type": "integer", "minimum": 1, "maximum": 3,
                   "description": "delta, forward distance of FORWARD and TURN_AND_FORWARD"},
        max_turn_deg={"type": "integer", "minimum": 3, "maximum": 60,
                      "description": "omega, largest rotation toward the goal per tick, degrees"},
    )  # fmt: skip
    assert type(integer["properties"]["step_size"]["minimum"]) is int


def test_non_numeric_integer_fields_are_refused_by_name() -> None:
    with pytest.raises(ValueError) as info:
        policy_json_schema(["mission", "far_aligned"])
    assert str(info.value) == (
        "integer_fields ['far_aligned', 'mission'] are not numeric policy fields "
        "['step_size', 'near_step_size', 'max_turn_deg', 'align_threshold_deg', 'near_distance']"
    )


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (None, "no reply"),
        (" \n ", "unparseable reply: empty"),
        ("[1, 2]", "unparseable reply: valid JSON but a list, not an object (6 chars)"),
        ("null", "unparseable reply: valid JSON but a null, not an object (4 chars)"),
        ("hello", "unparseable reply: no JSON object or Python dict in it (5 chars)"),
        ("{oops", "unparseable reply: no JSON object or Python dict could be read (5 chars)"),
        ("(" * 101 + "x", "unparseable reply: brackets nested 101 deep (102 chars)"),
        # 100 deep is not "too deep"; a closing bracket at depth 0 stays at 0
        (")" + "(" * 100, "unparseable reply: no JSON object or Python dict in it (101 chars)"),
        # closing brackets lower the depth: 100, back to 95, then 96
        ("(" * 100 + ")" * 5 + "(", "unparseable reply: no JSON object or Python dict in it (106 chars)"),
        ("X" * 101 + "(", "unparseable reply: no JSON object or Python dict in it (102 chars)"),
        ("a" * 50_000, "unparseable reply: no JSON object or Python dict in it (50000 chars)"),
        (
            "a" * 50_001,
            "unparseable reply: no JSON object or Python dict in it"
            " (50001 chars, parsed only the first 50000)",
        ),
    ],
)
def test_unparseable_reasons(text: str | None, reason: str) -> None:
    assert unparseable_reason(text) == reason


def test_objects_right_after_another_and_empty_string_keys_are_found() -> None:
    # the second object starts at the character right after the first one's closing brace
    assert parse_policy_reply('x {"a": 1}{"step_size": 2.0}') == {"step_size": 2.0}
    # an empty string literal: its closing quote is not an escaped character
    assert parse_policy_reply('Here: {"": 0, "step_size": 2.0} done') == {"": 0, "step_size": 2.0}


WORLD = {"min": -50, "max": 50, "topology": "box"}
START = {"x": 1.0, "y": -2.5, "heading": 90.0, "distance": 12.25}
CTX_HEAD = (
    '{"actions":["FORWARD","FORWARD_SMALL","TURN_ONLY","TURN_AND_FORWARD","TURN_AND_FORWARD_SMALL"],'
    '"best_own":null,"best_shared":null,"board":null,'
)
CTX_TAIL = (
    '"model":"m","policy_round":{round},"ranges":{{"align_threshold_deg":[1.0,45.0],'
    '"max_turn_deg":[3.0,60.0],"near_distance":[1.0,10.0],"near_step_size":[0.01,1.0],'
    '"step_size":[0.5,3.0]}},"robot_id":"r0","rounds_total":30,"stage":"{stage}",'
    '"start":{{"distance":12.25,"heading":90.0,"x":1.0,"y":-2.5}},'
    '"world":{{"max":50,"min":-50,"topology":"box"}}}}'
)


def test_the_init_prompt_user_message_and_its_context() -> None:
    messages = init_messages(
        robot_id="r0", model="m", rounds_total=30, goal=(10, -5), world=WORLD, max_ticks=1000, start=START
    )
    context = (
        CTX_HEAD
        + '"current_policy":null,"goal":[10,-5],"history":[],"mode":null,'
        + CTX_TAIL.format(round=1, stage="init")
    )
    assert [m["role"] for m in messages] == ["system", "user"]
    assert messages[1]["content"] == (
        "You are robot r0. Start: x=1.00, y=-2.50, heading 90.0 deg, distance to goal 12.25. "
        "Write the initial policy for round 1 of 30.\n<context>\n" + context + "\n</context>"
    )


@pytest.mark.parametrize(
    ("success", "mode", "said", "advice", "mode_json"),
    [
        (False, Arm.SMALL_MUTATION, "timed out",
         "SMALL_MUTATION: apply a small numerical mutation to the current policy.", '"SMALL_MUTATION"'),
        (True, None, "reached the goal at tick 41",
         "Refine the current policy using your own history of completed rounds.", "null"),
    ],
)  # fmt: skip
def test_the_refine_prompt_without_a_board(
    success: bool, mode: Arm | None, said: str, advice: str, mode_json: str
) -> None:
    history = [{"round": 3, "success": success, "finish_tick": 41 if success else 1000}]
    messages = refine_messages(
        robot_id="r0", model="m", policy_round=4, rounds_total=30, goal=(10, -5), world=WORLD,
        max_ticks=1000, start=START, current_policy={"step_size": 1.5}, history=history,
        best_own=None, board=None, mode=mode,
    )  # fmt: skip
    tick = 41 if success else 1000
    context = (
        CTX_HEAD
        + '"current_policy":{"step_size":1.5},"goal":[10,-5],'
        + f'"history":[{{"finish_tick":{tick},"round":3,"success":{"true" if success else "false"}}}],'
        + f'"mode":{mode_json},'
        + CTX_TAIL.format(round=4, stage="refine")
    )
    assert messages[1]["content"] == (
        f"You are robot r0. Write the policy for round 4 of 30.\nLast round (3) you {said}.\n"
        f"Refinement advice: {advice}\n<context>\n{context}\n</context>"
    )


def test_the_system_prompt_keeps_its_sentences_verbatim() -> None:
    system = init_messages(
        robot_id="r0", model="m", rounds_total=30, goal=(10, -5), world=WORLD, max_ticks=1000, start=START
    )[0]["content"]
    assert system.startswith(
        "You write the navigation policy of one mobile robot in a 2-D grid world. "
        "The world spans patches -50..50 on x and y (box edges). The goal is the patch (10, -5); "
    )
    assert (
        "\nYour policy recommends an action per region: near = distance <= near_distance, aligned = "
        "|e| <= align_threshold_deg. A learned controller uses it as a prior and may deviate.\n"
    ) in system
    assert (
        "\nAlso write four short texts for the other robots: mission, rationale, "
        "expected_dqn_improvement, cross_llm_summary.\n"
    ) in system
