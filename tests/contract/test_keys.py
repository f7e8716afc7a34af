"""Key builders and parsers: what services build keys with and read ids back out of keys with."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from contracts import keys
from contracts.registry import TOPICS, topic_for

RUN, ROBOT = "run-1", "r2"

PER_ROBOT: dict[str, tuple[Callable[[str, str], str], Callable[[str], str]]] = {
    "robot_step": (keys.robot_step, keys.robot_step_all),
    "robot_action": (keys.robot_action, keys.robot_action_all),
    "robot_policy": (keys.robot_policy, keys.robot_policy_all),
    "robot_joined": (keys.robot_joined, keys.robot_joined_all),
    "metrics_ack": (keys.metrics_ack, keys.metrics_ack_all),
    "board_summary": (keys.board_summary, keys.board_summary_all),
    "telemetry_ticks": (keys.telemetry_ticks, keys.telemetry_ticks_all),
    "telemetry_record": (keys.telemetry_record, keys.telemetry_record_all),
    "telemetry_llm": (keys.telemetry_llm, keys.telemetry_llm_all),
}
RUN_LEVEL: tuple[Callable[[str], str], ...] = (
    keys.world_config, keys.world_claim, keys.world_status, keys.world_boundary, keys.world_round_end,
    keys.board_round, keys.board_history, keys.telemetry_progress, keys.metrics_done,
)  # fmt: skip


def test_every_wildcard_builder_is_listed_here() -> None:
    listed = {wild.__name__ for _, wild in PER_ROBOT.values()}
    assert {name for name in vars(keys) if name.endswith("_all") and name != "alive_all"} == listed


@pytest.mark.parametrize("name", sorted(PER_ROBOT))
def test_wildcard_is_the_registry_pattern_of_one_run(name: str) -> None:
    one, every = PER_ROBOT[name]
    pattern = every(RUN)
    topic = topic_for(one(RUN, ROBOT))
    assert topic is not None
    assert pattern == topic.pattern.replace("crossllm/@v1/*/", f"crossllm/@v1/{RUN}/", 1)
    assert keys.matches(pattern, one(RUN, ROBOT)) and keys.matches(pattern, one(RUN, "other"))
    assert not keys.matches(pattern, one("other-run", ROBOT))
    assert keys.every_run(every) == topic.pattern


def test_every_run_widens_run_level_keys_to_the_registry_patterns() -> None:
    patterns = {t.pattern for t in TOPICS}
    for build in RUN_LEVEL:
        widened = keys.every_run(build)
        assert widened in patterns, build.__name__
        assert keys.matches(widened, build(RUN)) and keys.matches(widened, build("another"))
    assert keys.every_run(keys.world_status) == "crossllm/@v1/*/world/status"


def test_every_run_refuses_a_builder_outside_the_run_prefix() -> None:
    with pytest.raises(ValueError, match="does not build a key"):
        keys.every_run(lambda run_id: f"elsewhere/{run_id}")


@pytest.mark.parametrize("name", sorted(PER_ROBOT))
@pytest.mark.parametrize("robot_id", [ROBOT, "robot", "summary", "a.b-c_9", "x" * 64])
def test_robot_of_round_trips_every_per_robot_key(name: str, robot_id: str) -> None:
    one, _ = PER_ROBOT[name]
    key = one(RUN, robot_id)
    assert keys.robot_of(key) == robot_id
    assert keys.run_of(key) == RUN


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "crossllm",
        f"crossllm/{RUN}",
        f"crossllm/@v1/{RUN}",
        f"crossllm/{RUN}/robot/{ROBOT}/step",  # the unversioned layout (wire version 0)
        f"crossllm/@v2/{RUN}/robot/{ROBOT}/step",
        f"other/{RUN}/robot/{ROBOT}/step",
        keys.world_status(RUN),
        keys.board_round(RUN),
        keys.telemetry_progress(RUN),
        keys.alive(RUN, "robot", ROBOT),
        f"{keys.prefix(RUN)}/robot/{ROBOT}",
        f"{keys.prefix(RUN)}/robot/{ROBOT}/step/extra",
        f"{keys.prefix(RUN)}/robot/{ROBOT}/jump",
        f"{keys.prefix(RUN)}/board/summary/{ROBOT}/extra",
        f"{keys.prefix(RUN)}/board/summary",
        keys.robot_policy_all(RUN),  # a pattern, not a key
        keys.every_run(keys.robot_policy_all),
        f"{keys.prefix(RUN)}/robot/a b/step",
        f"{keys.prefix(RUN)}/robot//step",
    ],
)
def test_robot_of_rejects_anything_but_a_per_robot_key(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.robot_of(bad)


@pytest.mark.parametrize(
    "bad",
    ["", "crossllm", "crossllm/run", "crossllm/run/world/status", "crossllm/@v1/run",
     "other/run/world/status",
     "crossllm/@v1/a b/x", "crossllm/@wire/run/v1/world"],
)  # fmt: skip
def test_run_of_rejects_keys_outside_one_run(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.run_of(bad)


def test_every_key_carries_the_wire_version_chunk() -> None:
    assert keys.world_status(RUN) == f"crossllm/@v1/{RUN}/world/status"
    assert keys.robot_step(RUN, ROBOT) == f"crossllm/@v1/{RUN}/robot/{ROBOT}/step"
    assert keys.alive(RUN, "robot", ROBOT) == f"crossllm/@v1/{RUN}/alive/robot/{ROBOT}"
    assert keys.everything(RUN) == f"crossllm/@v1/{RUN}/**"
    assert keys.everything() == "crossllm/@v1/**"
    assert keys.run_of(f"crossllm/@v1/{RUN}/board/round") == RUN


def test_a_key_of_another_wire_version_is_named_as_such() -> None:
    with pytest.raises(ValueError, match="wire version v2; this crossllm speaks v1"):
        keys.run_of(f"crossllm/@v2/{RUN}/world/status")


def test_wildcards_never_match_a_verbatim_chunk() -> None:
    key = keys.world_status(RUN)
    assert not keys.matches("crossllm/**", key)  # `**` does not cross `@v1` (Zenoh's rule)
    assert not keys.matches("crossllm/*/*/world/status", key)
    assert keys.matches("crossllm/@v1/**", key)
    assert keys.matches("crossllm/@v1/*/world/status", key)
    assert not keys.matches("crossllm/@v1/**", f"crossllm/@v2/{RUN}/world/status")


def test_tail_of_and_with_run_move_a_key_to_another_run() -> None:
    key = keys.robot_step(RUN, ROBOT)
    assert keys.tail_of(key) == f"robot/{ROBOT}/step"
    assert keys.with_run(key, "fresh") == f"crossllm/@v1/fresh/robot/{ROBOT}/step"
    with pytest.raises(ValueError):
        keys.with_run(key, "a/b")


def test_wire_tokens_name_their_version_outside_every_versioned_space() -> None:
    token = keys.wire_token(RUN, "world")
    assert token == f"crossllm/@wire/{RUN}/v1/world"
    assert keys.wire_version_of(token) == 1
    assert keys.wire_version_of(keys.wire_token(RUN, "robot.r1", version=2)) == 2
    assert keys.wire_version_of(f"crossllm/{RUN}/alive/world") == 0  # a run from before versions
    assert keys.matches(keys.wire_tokens(RUN), keys.wire_token(RUN, "board", version=7))
    assert keys.matches(keys.legacy_tokens(RUN), f"crossllm/{RUN}/alive/robot/r1")
    for bad in ("crossllm/@wire/run/x1/world", "crossllm/@v1/run/world/status", "crossllm/@wire/run"):
        with pytest.raises(ValueError):
            keys.wire_version_of(bad)


@pytest.mark.parametrize(
    ("role", "name"), [("robot", ROBOT), ("board", None), ("metrics", None), ("world", None)]
)
def test_alive_of_round_trips(role: str, name: str | None) -> None:
    parsed = keys.alive_of(keys.alive(RUN, role, name))
    assert parsed == keys.Alive(RUN, role, name)
    assert parsed.who == (f"{role}/{name}" if name else role)
    assert keys.alive(parsed.run_id, parsed.role, parsed.name) == keys.alive(RUN, role, name)
    assert keys.matches(keys.alive_all(RUN), keys.alive(RUN, role, name))


@pytest.mark.parametrize(
    "bad",
    [
        keys.robot_step(RUN, ROBOT),
        f"{keys.prefix(RUN)}/alive",
        f"{keys.prefix(RUN)}/alive/robot/{ROBOT}/extra",
        keys.alive_all(RUN),
        f"{keys.prefix(RUN)}/alive/*",
        f"other/{RUN}/alive/board",
        "",
    ],
)
def test_alive_of_rejects_anything_but_a_liveliness_key(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.alive_of(bad)
