"""A valid example of every message model, with plausible values: what the flood corrupts and mutates."""

from __future__ import annotations

import functools
import types
import typing
from collections.abc import Callable
from typing import Any

import orjson

from contracts import messages as m


# -- valid examples of every model ------------------------------------------------------------------
def _policy() -> m.PolicyFields:
    return m.PolicyFields(
        step_size=1.5, near_step_size=0.5, max_turn_deg=30.0, align_threshold_deg=12.5, near_distance=6.0,
        far_misaligned="TURN_ONLY", far_aligned="FORWARD", near_misaligned="TURN_AND_FORWARD_SMALL",
        near_aligned="FORWARD_SMALL",
    )  # fmt: skip


def _summary(robot_id: str, round_index: int) -> m.RoundSummaryMsg:
    best = m.BestRecordMsg(robot_id=robot_id, round=round_index, finish_tick=42, policy=_policy())
    return m.RoundSummaryMsg(
        slot=0, robot_id=robot_id, model="Llama-3.3-70B-Instruct", round=round_index, success=True,
        finish_tick=42, final_x=1.0, final_y=-2.0, final_heading=90.0, final_distance=0.5, policy=_policy(),
        policy_source="llm", mission="reach the goal", rationale="closer", expected_dqn_improvement="some",
        cross_llm_summary="-", current_arm="KEEP_CURRENT", next_arm="EXPLORE_NEW", ucb_credit=0.25,
        episode_reward=3.5, epsilon=0.9, action_counts={"FORWARD": 40, "TURN_ONLY": 2}, mean_loss=0.01,
        best=best,
    )  # fmt: skip


def _tick_row(run_id: str, robot_id: str, round_index: int, tick: int) -> m.TickRow:
    return m.TickRow(
        run_id=run_id, robot_id=robot_id, round=round_index, tick=tick, x=1.0, y=2.0, heading=45.0,
        action="FORWARD", turn_deg=0.0, forward=1.0, x_next=1.7, y_next=2.7, heading_next=45.0,
        distance=30.0, angle_error=3.0, distance_next=29.0, angle_error_next=3.0, on_goal_next=False,
        timeout_next=False, reward=0.5, epsilon=0.99, llm_action="FORWARD",
    )  # fmt: skip


def example(
    model: type[m.Message], run_id: str = "run", robot_id: str = "r1", round_index: int = 1
) -> m.Message:
    """A valid message of `model` (every model of contracts/messages.py), with plausible values."""
    k, rid = round_index, robot_id
    obs = m.ObservationMsg(x=10.0, y=-5.0, heading=180.0, distance=30.5, angle_error=-12.0)
    transition = m.TransitionMsg(
        action="TURN_AND_FORWARD", turn_deg=15.0, forward=1.0, x_next=9.0, y_next=-5.0, heading_next=195.0,
        distance_next=29.5, angle_error_next=3.0, on_goal_next=False, timeout_next=False,
    )  # fmt: skip
    restore = m.Restore(stage="policy", round=k, epoch=1_700_000_000_000)
    outcome = m.OutcomeMsg(robot_id=rid, success=False, finish_tick=300, final_x=1.0, final_y=2.0,
                           final_heading=0.0, final_distance=12.0)  # fmt: skip
    board = m.BoardMsg(round=k, entries=[_summary(rid, k)], best_shared=_summary(rid, k).best)
    call = m.LlmCallRow(
        robot_id=rid, model="microsoft/phi-4", round=k, stage="refine", mode="SMALL_MUTATION", latency_ms=1.5,
        prompt_tokens=3800, completion_tokens=120, http_status=200, retries=0, parsed=True, fallback="none",
        error=None, policy_source="llm", clamped=["step_size"], defaulted=[],
        messages=[{"role": "user", "content": "<context>{}</context>"}], reply='{"step_size": 1.5}',
    )  # fmt: skip
    record = m.RecordRow(
        run_id=run_id, config="C4", seed=3, robot_id=rid, model="microsoft/phi-4", round=k, success=True,
        finish_tick=80, start_distance=64.0, lower_bound=20, ucb_arm="KEEP_CURRENT", ucb_credit=0.5,
        next_arm="SMALL_MUTATION", step_size=1.5, near_step_size=0.5, max_turn_deg=30.0,
        align_threshold_deg=12.5, near_distance=6.0, far_misaligned="TURN_ONLY", far_aligned="FORWARD",
        near_misaligned="TURN_AND_FORWARD", near_aligned="FORWARD_SMALL", policy_source="llm",
        episode_reward=4.0, epsilon_end=0.8, mean_loss=0.02,
    )  # fmt: skip
    progress = m.RobotProgress(robot_id=rid, x=1.0, y=2.0, distance=10.0, action="FORWARD", done=False)
    build: dict[type[m.Message], Callable[[], m.Message]] = {
        m.PolicyFields: _policy,
        m.ConfigQuery: lambda: m.ConfigQuery(requester="flood"),
        m.ConfigReply: lambda: m.ConfigReply(run_id=run_id, config={"config": "C4", "rounds": 4}),
        m.SlotClaim: lambda: m.SlotClaim(instance_id="flood-instance", slot=None),
        m.SlotAssignment: lambda: m.SlotAssignment(
            instance_id="x", granted=True, slot=0, robot_id=rid, restore=restore
        ),
        m.RunStatus: lambda: m.RunStatus(phase="running", round=k, message="round running"),
        m.BoundaryStart: lambda: m.BoundaryStart(policy_round=k, stage="refine", tokens_spent=10),
        m.Restore: lambda: restore,
        m.RobotJoined: lambda: m.RobotJoined(robot_id=rid, instance_id="host-1-abc", stage="round", round=k),
        m.StopRequest: lambda: m.StopRequest(requester="flood", reason="test"),
        m.StopReply: lambda: m.StopReply(accepted=False, message="not running"),
        m.ObservationMsg: lambda: obs,
        m.TransitionMsg: lambda: transition,
        m.Step: lambda: m.Step(round=k, tick=5, observation=obs, previous=transition),
        m.ActionMsg: lambda: m.ActionMsg(
            round=k, tick=5, action="FORWARD", turn_deg=0.0, forward=1.5, llm_action="TURN_ONLY", epsilon=0.5
        ),
        m.OutcomeMsg: lambda: outcome,
        m.RoundEnd: lambda: m.RoundEnd(round=k, outcomes=[outcome], tokens_spent=99),
        m.PolicyReady: lambda: m.PolicyReady(robot_id=rid, round=k, source="llm", tokens=5),
        m.BestRecordMsg: lambda: m.BestRecordMsg(robot_id=rid, round=k, finish_tick=42, policy=_policy()),
        m.RoundSummaryMsg: lambda: _summary(rid, k),
        m.BoardMsg: lambda: board,
        m.BoardQuery: lambda: m.BoardQuery(round=k),
        m.BoardHistory: lambda: m.BoardHistory(boards=[board]),
        m.TickRow: lambda: _tick_row(run_id, rid, k, 3),
        m.TickBatch: lambda: m.TickBatch(
            robot_id=rid, round=k, rows=[_tick_row(run_id, rid, k, t) for t in (0, 1)], llm_calls=0
        ),
        m.RecordRow: lambda: record,
        m.LlmCallRow: lambda: call,
        m.RobotProgress: lambda: progress,
        m.TickProgress: lambda: m.TickProgress(round=k, tick=17, robots=[progress]),
        m.RowsAck: lambda: m.RowsAck(robot_id=rid, ids=[f"ticks/{k}", f"record/{k}"]),
        m.RoundCommitted: lambda: m.RoundCommitted(round=k),
        m.MetricsStateQuery: lambda: m.MetricsStateQuery(requester="flood"),
        m.MetricsState: lambda: m.MetricsState(
            run_id=run_id,
            committed=k,
            tokens_through_committed=5,
            missing=["r2: ticks"],
            exports_written=False,
        ),
        m.SummariesQuery: lambda: m.SummariesQuery(requester="flood"),
        m.SummariesReply: lambda: m.SummariesReply(summaries=[_summary(rid, k)]),
        m.ExportsWritten: lambda: m.ExportsWritten(
            out_dir="/tmp/x", records=12, ticks=900, llm_calls=12, summary={"SR": 0.5}
        ),
    }
    made = build.get(model)
    return made() if made is not None else generic(model)


def _value(annotation: Any) -> Any:
    """A plain valid value of a field annotation (for models this module has no example of)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Literal:
        return args[0]
    if origin in (typing.Union, types.UnionType):
        return _value(next(a for a in args if a is not type(None)))
    if origin is list:
        return [_value(args[0])] if args else []
    if origin is dict:
        return {}
    if isinstance(annotation, type) and issubclass(annotation, m.Message):
        return generic(annotation)
    plain: dict[Any, Any] = {str: "x", int: 1, float: 1.0, bool: False}
    return plain.get(annotation)


def generic(model: type[m.Message]) -> m.Message:
    """A valid instance of any message model, every field given a plain value."""
    values = {
        name: _value(info.annotation) for name, info in model.model_fields.items() if name != "schema_version"
    }
    return model.model_validate(values)


@functools.lru_cache(maxsize=1024)
def _example_json(model: type[m.Message], run_id: str, robot_id: str, round_index: int) -> bytes:
    return orjson.dumps(example(model, run_id, robot_id, round_index).model_dump(mode="json"))


def example_doc(model: type[m.Message], run_id: str, robot_id: str, round_index: int) -> dict[str, Any]:
    """example(...) as a JSON document (a fresh copy: callers change it)."""
    doc: dict[str, Any] = orjson.loads(_example_json(model, run_id, robot_id, round_index))
    return doc


def message_models() -> list[type[m.Message]]:
    """Every concrete model of contracts/messages.py (the wire vocabulary)."""
    return [
        v for v in vars(m).values()
        if isinstance(v, type) and issubclass(v, m.Message) and v is not m.Message
    ]  # fmt: skip
