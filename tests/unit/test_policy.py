"""Policy schema, sanitizer, parser and regional rule (SPEC 2)."""

import pytest

from shared.policy.parsing import parse_policy_reply
from shared.policy.schema import (
    DEFAULT_POLICY,
    Action,
    clean_text,
    policy_from_dict,
    regional_action,
    sanitize_policy,
)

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
