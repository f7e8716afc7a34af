"""Contract tests: every wire message, the key registry, the generated documents, import direction."""

from __future__ import annotations

import typing
from collections.abc import Callable
from pathlib import Path

import orjson
import pytest
from pydantic import ValidationError

from contracts import docs, keys
from contracts import messages as m
from contracts.registry import TOPICS, InvalidMessage, Topic, decode, decode_as, encode, topic_for
from shared import exports
from shared.evaluation import EVAL_COLUMNS
from shared.policy import schema as policy
from shared.robot import ucb
from tests.helpers import REPO

RUN, ROBOT = "run-7.a", "r_1"


# -- one example per model -----------------------------------------------------------------
def _policy() -> m.PolicyFields:
    return m.PolicyFields(
        step_size=2.5,
        near_step_size=0.75,
        max_turn_deg=30.0,
        align_threshold_deg=12.5,
        near_distance=6.0,
        far_misaligned="TURN_ONLY",
        far_aligned="FORWARD",
        near_misaligned="TURN_AND_FORWARD_SMALL",
        near_aligned="FORWARD_SMALL",
    )


def _observation() -> m.ObservationMsg:
    return m.ObservationMsg(x=49.0, y=40.0, heading=359.99, distance=12.041594578792296, angle_error=-45.0)


def _transition() -> m.TransitionMsg:
    return m.TransitionMsg(
        action="TURN_AND_FORWARD",
        turn_deg=-30.0,
        forward=2.5,
        x_next=47.5,
        y_next=38.0,
        heading_next=329.99,
        distance_next=9.6,
        angle_error_next=-15.000000000000002,
        on_goal_next=False,
        timeout_next=True,
    )


def _outcome() -> m.OutcomeMsg:
    return m.OutcomeMsg(
        robot_id=ROBOT, success=True, finish_tick=17, final_x=0.1, final_y=-0.2,
        final_heading=225.0, final_distance=0.223606797749979,
    )  # fmt: skip


def _best() -> m.BestRecordMsg:
    return m.BestRecordMsg(robot_id=ROBOT, round=3, finish_tick=17, policy=_policy())


def _summary() -> m.RoundSummaryMsg:
    return m.RoundSummaryMsg(
        slot=0, robot_id=ROBOT, model="Llama-3.3-70B-Instruct", round=4, success=True, finish_tick=17,
        final_x=0.1, final_y=-0.2, final_heading=225.0, final_distance=0.2236, policy=_policy(),
        policy_source="llm", mission="reach the goal", rationale="turn first — then go ✓",
        expected_dqn_improvement="fewer turns", cross_llm_summary="r2 was faster",
        current_arm="SMALL_MUTATION", next_arm="ADOPT_BEST_SHARED", ucb_credit=0.529412,
        episode_reward=-3.25, epsilon=0.05, action_counts={"FORWARD": 10, "TURN_ONLY": 7},
        mean_loss=None, best=_best(),
    )  # fmt: skip


def _board() -> m.BoardMsg:
    return m.BoardMsg(round=4, entries=[_summary()], best_shared=_best())


def _tick_row() -> m.TickRow:
    return m.TickRow(
        run_id=RUN, robot_id=ROBOT, round=1, tick=0, x=49.0, y=40.0, heading=0.0, action="FORWARD",
        turn_deg=0.0, forward=3.0, x_next=49.0, y_next=43.0, heading_next=0.0, distance=64.0,
        angle_error=180.0, distance_next=61.0, angle_error_next=180.0, on_goal_next=False,
        timeout_next=False, reward=None, epsilon=1.0, llm_action="TURN_ONLY",
    )  # fmt: skip


def _record_row() -> m.RecordRow:
    p = _policy()
    return m.RecordRow(
        run_id=RUN, config="C4", seed=7, robot_id=ROBOT, model="Qwen2.5-72B", round=2, success=False,
        finish_tick=1000, start_distance=64.03124237432849, lower_bound=22, ucb_arm="EXPLORE_NEW",
        ucb_credit=0.0, next_arm=None, **p.model_dump(exclude={"schema_version"}),
        policy_source="fallback_previous", episode_reward=-12.5, epsilon_end=0.31, mean_loss=0.0123,
    )  # fmt: skip


def _llm_call() -> m.LlmCallRow:
    return m.LlmCallRow(
        robot_id=ROBOT, model="gpt-4o", round=1, stage="init", mode="init", latency_ms=812.5,
        prompt_tokens=1200, completion_tokens=None, http_status=200, retries=1, parsed=True,
        fallback="none", error=None, policy_source="llm", clamped=["step_size"], defaulted=[],
        messages=[{"role": "system", "content": "You write policies."}, {"role": "user", "content": "é"}],
        reply='{"step_size": 9}',
    )  # fmt: skip


def _eval_row() -> m.EvalRow:
    return m.EvalRow(run_id="run-1", config="C4", seed=3, robot_id="r1", after_round=5, episode=2,
                     success=True, finish_tick=41, start_distance=59.548, lower_bound=20)  # fmt: skip


EXAMPLES: dict[type[m.Message], Callable[[], m.Message]] = {
    m.PolicyFields: _policy,
    m.ConfigQuery: lambda: m.ConfigQuery(requester="robot@host-42"),
    m.ConfigReply: lambda: m.ConfigReply(
        run_id=RUN,
        config={
            "rounds": 30,
            "board": True,
            "gamma": 0.99,
            "roster": [{"robot_id": "r1", "start": [49, 40]}],
            "llm": {"backend": "stub", "stub_faults": None},
        },
    ),
    m.SlotClaim: lambda: m.SlotClaim(instance_id="host-1234-ab", slot=2),
    m.SlotAssignment: lambda: m.SlotAssignment(
        instance_id="host-1234-ab", granted=False, reason="slot taken"
    ),
    m.RunStatus: lambda: m.RunStatus(phase="running", round=3, message="round 3 of 30"),
    m.BoundaryStart: lambda: m.BoundaryStart(policy_round=1),
    m.ObservationMsg: _observation,
    m.TransitionMsg: _transition,
    m.Step: lambda: m.Step(round=2, tick=5, observation=_observation(), previous=_transition()),
    m.ActionMsg: lambda: m.ActionMsg(
        round=2,
        tick=5,
        action="TURN_AND_FORWARD",
        turn_deg=-12.5,
        forward=1.5,
        llm_action="TURN_ONLY",
        epsilon=0.25,
    ),
    m.OutcomeMsg: _outcome,
    m.RoundEnd: lambda: m.RoundEnd(round=2, outcomes=[_outcome(), _outcome()]),
    m.EvalStep: lambda: m.EvalStep(round=5, episode=2, tick=7, observation=_observation()),
    m.EvalAction: lambda: m.EvalAction(
        round=5, episode=2, tick=7, action="FORWARD_SMALL", turn_deg=0.0, forward=0.5
    ),
    m.EvalRow: lambda: _eval_row(),
    m.EvalBatch: lambda: m.EvalBatch(round=5, rows=[_eval_row(), _eval_row()]),
    m.PolicyReady: lambda: m.PolicyReady(robot_id=ROBOT, round=2, source="fallback_default"),
    m.BestRecordMsg: _best,
    m.RoundSummaryMsg: _summary,
    m.BoardMsg: _board,
    m.BoardQuery: lambda: m.BoardQuery(round=4),
    m.Restore: lambda: m.Restore(stage="policy", round=3, epoch=1_797_000_000_000),
    m.RobotJoined: lambda: m.RobotJoined(
        robot_id="r2", instance_id="host-42-1234-ab12cd", stage="round", round=2
    ),
    m.StopRequest: lambda: m.StopRequest(requester="crossllm stop", reason="Ctrl-C"),
    m.StopReply: lambda: m.StopReply(accepted=True, message="run paper-s0 stops after the next round commit"),
    m.RowsAck: lambda: m.RowsAck(robot_id="r1", ids=["ticks/3", "record/3", "llm/4/boundary"]),
    m.RejectionCount: lambda: m.RejectionCount(key="robot/*/step", reason="future", count=12),
    m.RejectionReport: lambda: m.RejectionReport(
        service="robot.r1",
        total=13,
        counts=[
            m.RejectionCount(key="robot/*/step", reason="future", count=12),
            m.RejectionCount(key="(unregistered)", reason="unregistered_key", count=1),
        ],
    ),
    m.RoundCommitted: lambda: m.RoundCommitted(round=3),
    m.MetricsStateQuery: lambda: m.MetricsStateQuery(requester="world"),
    m.MetricsState: lambda: m.MetricsState(
        run_id=RUN,
        committed=2,
        tokens_through_committed=1234,
        missing=["r2: ticks, record"],
        exports_written=False,
    ),
    m.SummariesQuery: lambda: m.SummariesQuery(requester="board"),
    m.SummariesReply: lambda: m.SummariesReply(summaries=[_summary()]),
    m.BoardHistory: lambda: m.BoardHistory(
        boards=[_board(), m.BoardMsg(round=5, entries=[], best_shared=None)]
    ),
    m.TickRow: _tick_row,
    m.TickBatch: lambda: m.TickBatch(robot_id=ROBOT, round=1, rows=[_tick_row(), _tick_row()]),
    m.RecordRow: _record_row,
    m.LlmCallRow: _llm_call,
    m.RobotProgress: lambda: m.RobotProgress(
        robot_id=ROBOT, x=1.5, y=-2.0, distance=2.5, action=None, done=True
    ),
    m.TickProgress: lambda: m.TickProgress(
        round=1,
        tick=9,
        robots=[m.RobotProgress(robot_id=ROBOT, x=1, y=2, distance=3, action="FORWARD", done=False)],
    ),
    m.ExportsWritten: lambda: m.ExportsWritten(
        out_dir="runs/c4-s7", records=90, ticks=4321, llm_calls=93, summary={"SR": 0.9, "median": 17.0}
    ),
}


def _all_models() -> set[type[m.Message]]:
    """Every Message subclass: those defined in messages.py, and any imported from anywhere."""
    found = {
        obj for obj in vars(m).values()
        if isinstance(obj, type) and issubclass(obj, m.Message) and obj is not m.Message
    }  # fmt: skip
    todo = list(m.Message.__subclasses__())
    while todo:
        cls = todo.pop()
        if cls.__module__.split(".")[0] in {"contracts", "shared", "services"}:  # not test doubles
            found.add(cls)
        todo.extend(cls.__subclasses__())
    return found


MODELS = sorted(_all_models(), key=lambda cls: cls.__name__)
REGISTERED = [(t, t.model) for t in TOPICS] + [(t, t.reply) for t in TOPICS if t.reply is not None]


def _key(pattern: str) -> str:
    """A concrete key for a registry pattern: the run id after the root, a robot id elsewhere."""
    chunks = pattern.split("/")
    return "/".join(RUN if i == 1 else ROBOT if c == "*" else c for i, c in enumerate(chunks))


def _payload(message: m.Message) -> dict[str, object]:
    return dict(orjson.loads(encode(message)))


def test_every_model_has_an_example() -> None:
    missing = sorted(cls.__name__ for cls in set(MODELS) - set(EXAMPLES))
    assert not missing, f"add an example to EXAMPLES in tests/contract/test_contracts.py for: {missing}"
    assert all(cls.__module__ == m.__name__ for cls in MODELS), "wire models live in contracts/messages.py"
    assert set(docs.message_models()) == set(MODELS)
    for cls, make in EXAMPLES.items():
        assert type(make()) is cls


@pytest.mark.parametrize("model", MODELS, ids=lambda cls: cls.__name__)
def test_round_trip(model: type[m.Message]) -> None:
    message = EXAMPLES[model]()
    payload = encode(message)
    again = decode_as(model, payload)
    assert again == message
    assert encode(again) == payload


@pytest.mark.parametrize(("topic", "model"), REGISTERED, ids=lambda x: getattr(x, "__name__", ""))
def test_round_trip_through_the_registry(topic: Topic, model: type[m.Message]) -> None:
    key = _key(topic.pattern)
    assert topic_for(key) is topic
    message = EXAMPLES[model]()
    # a query's reply travels on the request's key; the querier decodes it as the reply model
    decoded = decode(key, encode(message)) if model is topic.model else decode_as(model, encode(message), key)
    assert type(decoded) is model
    assert decoded == message


# -- rejection -----------------------------------------------------------------------------
@pytest.mark.parametrize("model", MODELS, ids=lambda cls: cls.__name__)
def test_extra_fields_and_other_versions_are_rejected(model: type[m.Message]) -> None:
    payload = _payload(EXAMPLES[model]())
    with pytest.raises(InvalidMessage, match="unexpected"):
        decode_as(model, orjson.dumps({**payload, "unexpected": 1}))
    for version in (0, 2, "1", None):
        with pytest.raises(InvalidMessage, match="schema_version"):
            decode_as(model, orjson.dumps({**payload, "schema_version": version}))


@pytest.mark.parametrize("model", MODELS, ids=lambda cls: cls.__name__)
def test_wrong_types_are_rejected_naming_the_field(model: type[m.Message]) -> None:
    payload = _payload(EXAMPLES[model]())
    for field in model.model_fields:
        bad = orjson.dumps({**payload, field: [[1]]})  # no field of any model accepts a list of lists
        with pytest.raises(InvalidMessage) as info:
            decode_as(model, bad, "some/key")
        assert f"invalid {model.__name__}: {field}" in str(info.value)
        assert str(info.value).startswith("some/key: ")


def test_error_messages_name_nested_fields() -> None:
    step = _payload(EXAMPLES[m.Step]())
    with pytest.raises(InvalidMessage, match=r"invalid Step: tick: .*integer"):
        decode_as(m.Step, orjson.dumps({**step, "tick": "soon"}))
    with pytest.raises(InvalidMessage, match=r"invalid Step: observation\.x: "):
        decode_as(m.Step, orjson.dumps({**step, "observation": {**step["observation"], "x": "far"}}))  # type: ignore[dict-item]
    with pytest.raises(InvalidMessage, match=r"invalid ActionMsg: action: "):
        decode_as(m.ActionMsg, orjson.dumps({"round": 1, "tick": 0, "action": "JUMP"}))
    with pytest.raises(InvalidMessage, match=r"invalid Step: round: .*greater than or equal to 1"):
        decode_as(m.Step, orjson.dumps({**step, "round": 0}))
    with pytest.raises(InvalidMessage, match=r"invalid Step: previous: Field required"):
        decode_as(m.Step, orjson.dumps({k: v for k, v in step.items() if k != "previous"}))


@pytest.mark.parametrize(
    "payload", [b"", b"not json", b"\xff\xfe", b'{"round": 1', b"{'round': 1}", b"NaN x"]
)
def test_non_json_bytes_are_rejected(payload: bytes) -> None:
    with pytest.raises(InvalidMessage, match="not JSON"):
        decode(keys.world_status(RUN), payload)


@pytest.mark.parametrize("payload", [b"[]", b"1", b'"running"', b"null"])
def test_json_that_is_not_an_object_is_rejected(payload: bytes) -> None:
    with pytest.raises(InvalidMessage, match=r"invalid RunStatus: \(top level\)"):
        decode(keys.world_status(RUN), payload)


@pytest.mark.parametrize(
    "key",
    [
        f"crossllm/{RUN}/nope",
        f"crossllm/{RUN}/robot/{ROBOT}",
        f"crossllm/{RUN}/robot/{ROBOT}/step/extra",
        f"crossllm/{RUN}/world/status/extra",
        f"other/{RUN}/world/status",
        "crossllm/world/status",
        f"crossllm/{RUN}/alive/robot/{ROBOT}",
        "",
    ],
)
def test_unknown_keys_are_rejected(key: str) -> None:
    assert topic_for(key) is None
    with pytest.raises(InvalidMessage, match="no message is registered"):
        decode(key, encode(EXAMPLES[m.RunStatus]()))


def test_a_message_on_the_wrong_key_is_rejected() -> None:
    with pytest.raises(InvalidMessage, match="invalid RunStatus"):
        decode(keys.world_status(RUN), encode(EXAMPLES[m.Step]()))


# -- model hygiene -------------------------------------------------------------------------
@pytest.mark.parametrize("model", MODELS, ids=lambda cls: cls.__name__)
def test_models_are_frozen_strict_about_extras_versioned_and_documented(model: type[m.Message]) -> None:
    assert model.model_config.get("frozen") is True
    assert model.model_config.get("extra") == "forbid"
    assert model.model_fields["schema_version"].default == m.SCHEMA_VERSION
    doc = model.__dict__.get("__doc__")  # its own docstring, not the Message base's
    assert doc and doc.strip(), f"{model.__name__} needs a class docstring"
    message = EXAMPLES[model]()
    for field in model.model_fields:
        with pytest.raises(ValidationError, match="frozen"):
            setattr(message, field, getattr(message, field))


def test_schema_version_is_documented_and_pinned() -> None:
    field = m.Message.model_fields["schema_version"]
    assert field.description
    assert typing.get_args(field.annotation) == (m.SCHEMA_VERSION,)


# -- keys ----------------------------------------------------------------------------------
BUILT: dict[str, str] = {
    "world_config": keys.world_config(RUN),
    "world_claim": keys.world_claim(RUN),
    "world_status": keys.world_status(RUN),
    "world_boundary": keys.world_boundary(RUN),
    "world_round_end": keys.world_round_end(RUN),
    "world_restore": keys.world_restore(RUN),
    "world_stop": keys.world_stop(RUN),
    "world_evals": keys.world_evals(RUN),
    "robot_eval_step": keys.robot_eval_step(RUN, ROBOT),
    "robot_eval_action": keys.robot_eval_action(RUN, ROBOT),
    "robot_joined": keys.robot_joined(RUN, ROBOT),
    "robot_step": keys.robot_step(RUN, ROBOT),
    "robot_action": keys.robot_action(RUN, ROBOT),
    "robot_policy": keys.robot_policy(RUN, ROBOT),
    "board_summary": keys.board_summary(RUN, ROBOT),
    "board_round": keys.board_round(RUN),
    "board_history": keys.board_history(RUN),
    "telemetry_ticks": keys.telemetry_ticks(RUN, ROBOT),
    "telemetry_record": keys.telemetry_record(RUN, ROBOT),
    "telemetry_llm": keys.telemetry_llm(RUN, ROBOT),
    "telemetry_progress": keys.telemetry_progress(RUN),
    "telemetry_rejections": keys.telemetry_rejections(RUN, "robot.r1"),
    "metrics_done": keys.metrics_done(RUN),
    "metrics_ack": keys.metrics_ack(RUN, ROBOT),
    "metrics_committed": keys.metrics_committed(RUN),
    "metrics_state": keys.metrics_state(RUN),
    "metrics_summaries": keys.metrics_summaries(RUN),
}
NOT_TOPICS = {"check_chunk", "prefix", "alive", "alive_all", "everything", "matches", "every_run"}
NOT_TOPICS |= {"telemetry_rejections_any"}  # the pattern of every service's rejection counts
NOT_TOPICS |= {name for name in vars(keys) if name.endswith("_all")}  # patterns (tests/contract/test_keys.py)
NOT_TOPICS |= {"run_of", "robot_of", "alive_of", "Alive"}  # parsers


def test_every_key_builder_is_listed_here() -> None:
    builders = {
        name for name, obj in vars(keys).items()
        if callable(obj) and not name.startswith("_") and getattr(obj, "__module__", "") == keys.__name__
    }  # fmt: skip
    assert builders - NOT_TOPICS == set(BUILT), "list a new key builder in BUILT (or in NOT_TOPICS)"


def test_every_topic_has_a_builder_and_every_built_key_matches_exactly_one_topic() -> None:
    for name, key in BUILT.items():
        hits = [t.pattern for t in TOPICS if keys.matches(t.pattern, key)]
        assert len(hits) == 1, f"keys.{name}() -> {key} matches {hits}"
        assert docs.channel_id(topic_for(key)) == name  # type: ignore[arg-type]
    assert sorted(docs.channel_id(t) for t in TOPICS) == sorted(BUILT)


def test_no_key_matches_two_topics() -> None:
    for topic in TOPICS:
        key = _key(topic.pattern)
        hits = [t.pattern for t in TOPICS if keys.matches(t.pattern, key)]
        assert hits == [topic.pattern]
    assert len({t.pattern for t in TOPICS}) == len(TOPICS)


def test_every_pattern_lives_under_the_run_prefix() -> None:
    for topic in TOPICS:
        assert topic.pattern.startswith(f"{keys.ROOT}/*/"), topic.pattern
        assert "**" not in topic.pattern
        assert (topic.kind == "query") == (topic.reply is not None), topic.pattern


@pytest.mark.parametrize("good", ["r1", "run-2026.01_x", "A", "x" * 64])
def test_check_chunk_accepts_one_chunk(good: str) -> None:
    assert keys.check_chunk(good, "robot id") == good


@pytest.mark.parametrize(
    "bad", ["", "a/b", "a*", "*", "**", "$a", "a b", " r1", "r1\n", "a?b", "a#b", "x" * 65]
)
def test_check_chunk_rejects_anything_else(bad: str) -> None:
    with pytest.raises(ValueError, match="robot id"):
        keys.check_chunk(bad, "robot id")
    with pytest.raises(ValueError):
        keys.robot_step(RUN, bad)
    with pytest.raises(ValueError):
        keys.world_status(bad)


@pytest.mark.parametrize(
    ("pattern", "key", "expected"),
    [
        ("a/b/c", "a/b/c", True),
        ("a/b", "a/b/c", False),
        ("a/b/c", "a/b", False),
        ("a/*/c", "a/b/c", True),
        ("a/*/c", "a/c", False),
        ("a/*/c", "a/b/x/c", False),
        ("a/*", "a/", False),  # a chunk is never empty
        ("*/*", "a/b", True),
        ("a/**", "a", True),
        ("a/**", "a/b", True),
        ("a/**", "a/b/c/d", True),
        ("a/**", "b/a", False),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/b/c", True),
        ("a/**/c", "a/b/d/c", True),
        ("a/**/c", "a/b/d", False),
        ("**", "a/b/c", True),
        ("**/c", "c", True),
        ("a/**/*/d", "a/d", False),
        ("a/**/*/d", "a/x/y/d", True),
    ],
)
def test_matches(pattern: str, key: str, expected: bool) -> None:
    assert keys.matches(pattern, key) is expected


def test_wildcard_keys_of_one_run() -> None:
    assert keys.matches(keys.everything(RUN), keys.robot_step(RUN, ROBOT))
    assert not keys.matches(keys.everything(RUN), keys.robot_step("other", ROBOT))
    assert keys.matches(keys.everything(), keys.robot_step("other", ROBOT))
    assert keys.matches(keys.alive_all(RUN), keys.alive(RUN, "robot", ROBOT))
    assert keys.matches(keys.alive_all(RUN), keys.alive(RUN, "world"))
    assert topic_for(keys.alive(RUN, "robot", ROBOT)) is None


# -- generated documents -------------------------------------------------------------------
def test_generated_documents_are_up_to_date() -> None:
    stale = docs.stale_files(REPO)
    assert not stale, (
        f"generated contract documents are stale: {[p.as_posix() for p in stale]}; "
        "run `python -m contracts.docs` and commit the result"
    )


def test_check_mode_reports_stale_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    page = tmp_path / docs.README_FILE
    page.parent.mkdir(parents=True)
    page.write_text(f"# x\n{docs.README_START}\nold\n{docs.README_END}\ntail\n")
    assert docs.main(["--check", "--root", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "contracts/schema/asyncapi.json" in err and docs.README_FILE.as_posix() in err
    assert "python -m contracts.docs" in err
    assert docs.main(["--root", str(tmp_path)]) == 0
    assert docs.main(["--check", "--root", str(tmp_path)]) == 0
    readme = page.read_text()
    assert readme.startswith(f"# x\n{docs.README_START}\n| key expression |") and readme.endswith(
        f"{docs.README_END}\ntail\n"
    )
    assert "old" not in readme


def test_readme_without_markers_is_left_alone(tmp_path: Path) -> None:
    page = tmp_path / docs.README_FILE
    page.parent.mkdir(parents=True)
    page.write_text("# no markers\n")
    assert docs.main(["--root", str(tmp_path)]) == 0
    assert page.read_text() == "# no markers\n"
    assert docs.README_FILE not in docs.generated_files(tmp_path)


def test_documents_cover_every_model_and_topic() -> None:
    bundle = docs.schema_bundle()
    assert set(bundle["$defs"]) == {cls.__name__ for cls in MODELS}
    api = docs.asyncapi_document()
    assert api["asyncapi"] == "3.0.0"
    assert set(api["components"]["schemas"]) == {cls.__name__ for cls in MODELS}
    assert {c["address"] for c in api["channels"].values()} == {docs.address(t.pattern) for t in TOPICS}
    assert all("*" not in c["address"] for c in api["channels"].values())
    assert docs.address("crossllm/*/robot/*/step") == "crossllm/{run_id}/robot/{robot_id}/step"
    assert docs.address("crossllm/*/board/summary/*") == "crossllm/{run_id}/board/summary/{robot_id}"
    with pytest.raises(ValueError, match="no parameter name"):
        docs.address("crossllm/*/mystery/*")
    for topic in TOPICS:
        ref = f"#/channels/{docs.channel_id(topic)}"
        ops = [op for op in api["operations"].values() if op["channel"]["$ref"] == ref]
        roles = {op["tags"][0]["name"]: op["action"] for op in ops}
        owner = "receive" if topic.kind == "query" else "send"
        assert roles[topic.producer] == owner
        assert all(op.get("reply") for op in ops) == (topic.reply is not None)
    for model in {t.model for t in TOPICS} | {t.reply for t in TOPICS if t.reply}:
        assert model.__name__ in api["components"]["messages"]


def test_examples_validate_against_the_generated_schema_shape() -> None:
    # No JSON Schema validator is a dependency; check what matters most: field names and required.
    bundle = docs.schema_bundle()["$defs"]
    for model in MODELS:
        schema, payload = bundle[model.__name__], _payload(EXAMPLES[model]())
        assert schema["additionalProperties"] is False
        assert set(payload) == set(schema["properties"])
        assert set(schema.get("required", [])) <= set(payload)


# -- import direction ----------------------------------------------------------------------
# The layering rules (what may import what) are tests/contract/test_layering.py.


# -- contracts agree with the core and the exports -----------------------------------------
def _wire_fields(model: type[m.Message]) -> list[str]:
    return [name for name in model.model_fields if name != "schema_version"]


def test_the_export_columns_are_the_row_models_fields_in_the_specs_order() -> None:
    """SPEC section 9's headers, pinned: a reordered or renamed field changes every export."""
    assert ",".join(exports.TICK_COLUMNS) == (
        "run_id,robot_id,round,tick,x,y,heading,action,turn_deg,forward,x_next,y_next,heading_next,"
        "distance,angle_error,distance_next,angle_error_next,on_goal_next,timeout_next,reward,epsilon,"
        "llm_action"
    )
    assert ",".join(exports.RECORD_COLUMNS) == (
        "run_id,config,seed,robot_id,model,round,success,finish_tick,start_distance,lower_bound,ucb_arm,"
        "ucb_credit,next_arm,step_size,near_step_size,max_turn_deg,align_threshold_deg,near_distance,"
        "far_misaligned,far_aligned,near_misaligned,near_aligned,policy_source,episode_reward,epsilon_end,"
        "mean_loss"
    )
    assert ",".join(exports.LLM_CALL_COLUMNS) == (
        "robot_id,model,round,stage,mode,latency_ms,prompt_tokens,completion_tokens,http_status,retries,"
        "parsed,fallback,error,policy_source,clamped,defaulted,truncated,tick"
    )
    assert ",".join(EVAL_COLUMNS) == (
        "run_id,config,seed,robot_id,after_round,episode,success,finish_tick,start_distance,lower_bound"
    )
    assert _wire_fields(m.RecordRow)[13:22] == list(policy.POLICY_FIELDS)
    assert _wire_fields(m.PolicyFields) == list(policy.POLICY_FIELDS)


def test_motion_bounds_follow_the_policy_ranges() -> None:
    assert policy.POLICY_RANGES["max_turn_deg"][1] == m.MAX_TURN_DEG
    assert policy.POLICY_RANGES["step_size"][1] == policy.STEP_SIZE_MAX == m.MAX_FORWARD


@pytest.mark.parametrize(
    ("change", "error"),
    [
        ({"turn_deg": 60.5}, "turn_deg: .*less than or equal to 60"),
        ({"turn_deg": -61.0}, "turn_deg: .*greater than or equal to -60"),
        ({"forward": 3.01}, "forward: .*less than or equal to 3"),
        ({"forward": -0.5}, "forward: .*greater than or equal to 0"),
        ({"forward": "inf"}, "forward: "),
        ({"turn_deg": None}, "an action carries turn_deg and forward"),
        ({"action": None}, "an action carries turn_deg and forward"),
        ({"forward": None, "turn_deg": None}, "an action carries turn_deg and forward"),
    ],
)
def test_a_motion_out_of_bounds_or_of_another_action_is_rejected(
    change: dict[str, object], error: str
) -> None:
    payload = {**_payload(EXAMPLES[m.ActionMsg]()), **change}
    with pytest.raises(InvalidMessage, match=f"invalid ActionMsg: .*{error}"):
        decode_as(m.ActionMsg, orjson.dumps(payload))
    ack = {"round": 1, "tick": 0, "action": None, "turn_deg": None, "forward": None}
    assert decode_as(m.ActionMsg, orjson.dumps(ack)).turn_deg is None
    with pytest.raises(InvalidMessage, match=r"invalid EvalAction: forward: .*less than or equal to 3"):
        decode_as(m.EvalAction, orjson.dumps({**_payload(EXAMPLES[m.EvalAction]()), "forward": 4.0}))


def test_action_and_arm_names_follow_the_core() -> None:
    assert typing.get_args(m.ActionName) == tuple(a.value for a in policy.ACTIONS)
    assert typing.get_args(m.ArmName) == tuple(a.value for a in ucb.ARMS)
