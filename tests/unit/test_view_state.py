"""The live view's state (crossllm/view/state/): what each message does, the bounds, new runs,
and what a browser's cursor is sent. Every expected value is worked out by hand."""

from __future__ import annotations

import math
from typing import Any

import pytest

from contracts import keys
from contracts import messages as m
from crossllm.view.state import Cursor, ViewState
from crossllm.view.state.bounds import TRAIL_POINTS, decimate, heading_of, text
from services.run_dir import resolved_config_dict
from shared.config import resolve_config

RUN = "unit-run"
POLICY = m.PolicyFields(step_size=2.0, near_step_size=0.5, max_turn_deg=30.0, align_threshold_deg=10.0,
                        near_distance=5.0, far_misaligned="TURN_ONLY", far_aligned="FORWARD",
                        near_misaligned="TURN_ONLY", near_aligned="FORWARD_SMALL")  # fmt: skip


def _entry(robot_id: str, round_index: int) -> m.RoundSummaryMsg:
    return m.RoundSummaryMsg(
        slot=0, robot_id=robot_id, model="Phi-4", round=round_index, success=True, finish_tick=41,
        final_x=10.0, final_y=-5.0, final_heading=0.0, final_distance=0.0, policy=POLICY,
        policy_source="llm", mission="", rationale="", expected_dqn_improvement="", cross_llm_summary="",
        current_arm=None, next_arm=None, ucb_credit=None, episode_reward=None, epsilon=None,
        action_counts={}, mean_loss=None, best=None,
    )  # fmt: skip


def _cfg(**overrides: Any) -> dict[str, Any]:
    return resolved_config_dict(
        resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 100), *overrides.items()])
    )


def _config(
    state: ViewState, epoch: int = 1, stage: str = "policy", round_index: int = 1, **cfg: Any
) -> None:
    restore = m.Restore(stage=stage, round=round_index, epoch=epoch)  # type: ignore[arg-type]
    state.on_config(
        keys.world_config(RUN), m.ConfigReply(run_id=RUN, config=_cfg(**cfg), restore=restore), 100.0
    )


def _progress(round_index: int, tick: int, *poses: tuple[str, float, float]) -> m.TickProgress:
    return m.TickProgress(round=round_index, tick=tick, robots=[
        m.RobotProgress(robot_id=rid, x=x, y=y, distance=1.0, action="FORWARD", done=False)
        for rid, x, y in poses
    ])  # fmt: skip


def _end(round_index: int, *ticks: tuple[str, bool, int]) -> m.RoundEnd:
    return m.RoundEnd(round=round_index, outcomes=[
        m.OutcomeMsg(robot_id=rid, success=ok, finish_tick=t, final_x=10.0, final_y=-5.0, final_heading=-90.0,
                     final_distance=0.0) for rid, ok, t in ticks
    ])  # fmt: skip


def _llm(
    rid: str, round_index: int, latency: float, stage: str = "init", fallback: str = "none"
) -> m.LlmCallRow:
    return m.LlmCallRow(robot_id=rid, model="x", round=round_index, stage=stage, mode="m", latency_ms=latency,  # type: ignore[arg-type]
                        prompt_tokens=10, completion_tokens=5, http_status=200, retries=0, parsed=True,
                        fallback=fallback, error=None, policy_source="llm", clamped=[], defaulted=[],  # type: ignore[arg-type]
                        messages=[{"role": "user", "content": "x" * 1000}], reply="{}")  # fmt: skip


def test_the_configuration_puts_the_roster_at_its_starts_facing_the_goal() -> None:
    state = ViewState(RUN)
    _config(state)
    run = state.section("run")
    assert (
        run["config"]["rounds"] == 3
        and run["config"]["max_ticks"] == 100
        and run["config"]["goal"] == [10, -5]
    )
    robots = state.section("robots")
    assert [r["id"] for r in robots] == ["r1", "r2", "r3"]
    r1 = robots[0]
    assert (r1["x"], r1["y"]) == (49.0, 40.0)  # the paper's start of r1
    # facing the goal (10, -5) from (49, 40): dx = -39, dy = -45 -> atan2(-39, -45) = 220.91 degrees
    assert r1["heading"] == pytest.approx(math.degrees(math.atan2(-39, -45)) % 360)
    assert r1["heading"] == pytest.approx(220.914, abs=1e-3)


def test_a_run_goes_through_its_phases() -> None:
    state = ViewState(RUN)
    assert state.phase == "idle"
    _config(state)
    state.on_status(
        keys.world_status(RUN), m.RunStatus(phase="waiting", message="waiting for robot/r1"), 100.0
    )
    assert state.phase == "joining" and state.message == "waiting for robot/r1"
    boundary = m.RunStatus(phase="running", round=0, message="boundary writing the policy of round 1")
    state.on_status(keys.world_status(RUN), boundary, 101.0)
    assert state.phase == "boundary"
    inflight = state.section("llm")["inflight"]
    assert [(c["robot"], c["round"], c["stage"], c["since_ms"]) for c in inflight] == [
        ("r1", 1, "init", 101_000.0), ("r2", 1, "init", 101_000.0), ("r3", 1, "init", 101_000.0)]  # fmt: skip
    state.on_llm_call(keys.telemetry_llm(RUN, "r1"), _llm("r1", 1, 812.0), 101.9)
    state.on_policy(keys.robot_policy(RUN, "r1"), m.PolicyReady(robot_id="r1", round=1, source="llm"), 102)
    state.on_policy(
        keys.robot_policy(RUN, "r2"),
        m.PolicyReady(robot_id="r2", round=1, source="llm"),
        102.5,
    )
    llm = state.section("llm")
    assert [c["robot"] for c in llm["inflight"]] == ["r3"]
    assert llm["calls"] == 1 and llm["latency_p50"] == 812.0
    r2 = state.robots["r2"].last_call
    assert r2 is not None and r2["latency_ms"] == 1500.0 and r2["measured"] == "view"  # 102.5 s - 101 s
    state.on_status(keys.world_status(RUN), m.RunStatus(phase="running", round=1), 103.0)
    assert state.phase == "running" and state.round == 1 and state.section("llm")["inflight"] == []
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 7, ("r1", 45.0, 37.0)), 103.1)
    assert (state.round, state.tick) == (1, 7)
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 5, ("r1", 0.0, 0.0)), 103.2)  # overtaken
    assert state.tick == 7 and (state.robots["r1"].x, state.robots["r1"].y) == (45.0, 37.0)
    state.on_round_end(
        keys.world_round_end(RUN), _end(1, ("r1", True, 41), ("r2", False, 100), ("r3", True, 12)), 104
    )
    assert state.phase == "committing" and state.tick == 100
    assert state.robots["r1"].heading == 270.0 and state.robots["r1"].heading_from == "exact"  # -90 -> 270
    rounds = state.section("rounds")
    assert rounds == [{"round": 1, "cells": {
        "r1": {"ok": True, "tick": 41, "arm": None, "next": None, "credit": None},
        "r2": {"ok": False, "tick": 100, "arm": None, "next": None, "credit": None},
        "r3": {"ok": True, "tick": 12, "arm": None, "next": None, "credit": None}}}]  # fmt: skip
    board = m.BoardMsg(round=1, entries=[_entry("r1", 1)], best_shared=None)
    state.on_board(keys.board_round(RUN), board, 105.0)
    assert state.phase == "boundary" and {c["round"] for c in state.section("llm")["inflight"]} == {2}
    r1 = state.section("robots")[0]  # PolicyReady announces policy 1, the board shows its values
    assert r1["policy"] == POLICY.model_dump(exclude={"schema_version"}) and r1["policy_values_round"] == 1
    assert r1["policy_round"] == 1 and r1["source"] == "llm" and state.robots["r2"].policy is None
    state.on_status(keys.world_status(RUN), m.RunStatus(phase="done", round=3), 120.0)
    assert state.phase == "done" and state.section("llm")["inflight"] == []


def test_the_heading_comes_from_the_motion_until_an_exact_one_arrives() -> None:
    assert heading_of(101.0, False, 0, 0, 0, 1) == 0.0  # north
    assert heading_of(101.0, False, 0, 0, 1, 0) == 90.0  # east
    assert heading_of(101.0, False, 0, 0, -1, -1) == 225.0  # south-west
    assert heading_of(101.0, False, 3, 3, 3, 3) is None  # no move, no heading
    # on a torus of 101 patches, 50 -> -50 is one patch east, not 100 west
    assert heading_of(101.0, True, 50.0, 0.0, -50.0, 0.0) == pytest.approx(90.0)
    state = ViewState(RUN)
    _config(state)
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 3, ("r1", 49.0, 39.0)), 1.0)  # moved south
    assert state.robots["r1"].heading == 180.0 and state.robots["r1"].heading_from == "motion"
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 4, ("r1", 49.0, 39.0)), 1.1)  # stood still
    assert state.robots["r1"].heading == 180.0


def test_a_trail_is_bounded_and_a_cursor_gets_only_what_is_new() -> None:
    state = ViewState(RUN)
    _config(state, max_ticks=5000)
    cursor = Cursor()
    first = cursor.diff(state, 1.0)
    assert (
        first is not None
        and first["reset"] is True
        and set(first) >= {"run", "robots", "rounds", "llm", "trails"}
    )
    assert first["trails"]["r1"] == {"gen": state.robots["r1"].trail_gen, "from": 0, "points": [[49.0, 40.0]]}
    assert cursor.diff(state, 1.0) is None  # nothing changed
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 1, ("r1", 48.0, 40.0)), 2.0)
    second = cursor.diff(state, 2.0)
    assert second is not None and "reset" not in second and set(second["trails"]) == {"r1", "r2", "r3"}
    gen = state.robots["r1"].trail_gen
    assert second["trails"]["r1"] == {
        "gen": gen,
        "from": 0,
        "points": [[49.0, 40.0], [48.0, 40.0]],
    }  # new round
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 2, ("r1", 47.0, 40.0)), 3.0)
    third = cursor.diff(state, 3.0)
    assert third is not None and third["trails"] == {"r1": {"gen": gen, "from": 2, "points": [[47.0, 40.0]]}}
    assert "rounds" not in third and "llm" not in third  # unchanged sections are not sent again
    for t in range(3, 3 + 2 * TRAIL_POINTS):
        state.on_progress(keys.telemetry_progress(RUN), _progress(1, t, ("r1", 47.0 - t * 0.01, 40.0)), 4.0)
    assert len(state.robots["r1"].trail) <= TRAIL_POINTS
    # a thousand updates later the cursor gets one diff: the newest tick and the (new) trail
    last = cursor.diff(state, 5.0)
    assert last is not None and last["run"]["tick"] == 2 + 2 * TRAIL_POINTS
    assert last["trails"]["r1"]["from"] == 0 and len(last["trails"]["r1"]["points"]) == len(
        state.robots["r1"].trail
    )
    assert decimate([(float(i), 0.0) for i in range(10)], 4) == [
        (0.0, 0.0),
        (3.0, 0.0),
        (6.0, 0.0),
        (9.0, 0.0),
    ]


def test_the_exact_trail_of_a_round_replaces_the_sampled_one() -> None:
    state = ViewState(RUN)
    _config(state)
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 1, ("r2", -28.0, 39.0)), 1.0)
    rows = [m.TickRow(run_id=RUN, robot_id="r2", round=1, tick=t, x=-29.0 + t, y=40.0 - t, heading=135.0,
                      action="FORWARD", turn_deg=0.0, forward=1.0, x_next=-28.0 + t, y_next=39.0 - t,
                      heading_next=135.0 + t, distance=9.0, angle_error=0.0, distance_next=8.0,
                      angle_error_next=0.0, on_goal_next=False, timeout_next=False, reward=None, epsilon=None,
                      llm_action="FORWARD") for t in range(3)]  # fmt: skip
    state.on_ticks(keys.telemetry_ticks(RUN, "r2"), m.TickBatch(robot_id="r2", round=1, rows=rows), 2.0)
    r2 = state.robots["r2"]
    assert r2.trail == [(-29.0, 40.0), (-28.0, 39.0), (-27.0, 38.0), (-26.0, 37.0)] and r2.trail_exact
    assert (r2.x, r2.y, r2.heading, r2.heading_from) == (-26.0, 37.0, 137.0, "exact")


def test_what_does_not_fit_the_run_is_counted_and_changes_nothing() -> None:
    state = ViewState(RUN)
    _config(state)
    before = state.version
    state.on_policy(keys.robot_policy(RUN, "r2"), m.PolicyReady(robot_id="r1", round=1, source="llm"), 1)
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 1, ("r9", 0.0, 0.0)), 1.0)
    state.on_round_end(keys.world_round_end(RUN), _end(4, ("r1", True, 3)), 1.0)  # K = 3
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 101, ("r1", 0.0, 0.0)), 1.0)  # T_max = 100
    other = m.ConfigReply(run_id="another", config=_cfg())
    state.on_config(keys.world_config(RUN), other, 1.0)
    assert state.local_rejections == {"wrong_sender": 2, "unknown_robot": 1, "future": 1, "invalid": 1}
    assert "r9" not in state.robots and state.rounds == {} and state.robots["r1"].policy is None
    assert state.robots["r1"].x == 49.0  # r9's progress moved nobody (r1 was not in that message)
    assert state.version >= before


def test_a_re_sent_row_counts_once_and_text_is_made_safe() -> None:
    state = ViewState(RUN)
    _config(state)
    for _ in range(3):
        state.on_llm_call(keys.telemetry_llm(RUN, "r1"), _llm("r1", 1, 100.0, fallback="default"), 1.0)
    llm = state.section("llm")
    assert llm["calls"] == 1 and llm["fallbacks"] == 1 and len(llm["recent"]) == 1
    assert "messages" not in llm["recent"][0]  # the transcript is never kept
    assert text("a\x1b[2Jb\n" + "x" * 500, 10) == "a?[2Jb?xx…"
    status = m.RunStatus(phase="failed", message="\x07bell " + "y" * 1000)
    state.on_status(keys.world_status(RUN), status, 2.0)
    assert state.message.startswith("?bell ") and len(state.message) == 240


def test_a_new_run_under_the_same_id_starts_over_and_a_restarted_world_does_not() -> None:
    state = ViewState(RUN)
    _config(state, epoch=1)
    state.on_round_end(keys.world_round_end(RUN), _end(1, ("r1", True, 41)), 1.0)
    state.on_round_end(keys.world_round_end(RUN), _end(2, ("r1", True, 30)), 2.0)
    gen = state.generation
    # the world restarted after round 1 committed: it restores policy 2, round 2 runs again
    _config(state, epoch=2, stage="policy", round_index=2)
    assert sorted(state.rounds) == [1] and state.generation == gen
    state.on_status(keys.world_status(RUN), m.RunStatus(phase="done", round=3), 3.0)
    # a new run: its world has a new epoch and starts at policy 1
    state.on_status(keys.world_status(RUN), m.RunStatus(phase="waiting", message="waiting for metrics"), 4.0)
    assert state.phase == "joining" and state.want_config
    _config(state, epoch=3)
    assert state.generation == gen + 1 and state.rounds == {} and state.runs == 2 and state.phase == "idle"
    cursor_before = Cursor(generation=gen)
    diff = cursor_before.diff(state, 5.0)
    assert diff is not None and diff["reset"] is True
    # another configuration under the same id is a new run too, whatever the epoch says
    state.on_round_end(keys.world_round_end(RUN), _end(1, ("r1", True, 41)), 6.0)
    _config(state, epoch=3, seed=9)
    assert (
        state.generation == gen + 2 and state.rounds == {} and state.cfg is not None and state.cfg.seed == 9
    )


def test_round_ones_boundary_after_rounds_were_seen_is_a_new_run_without_a_configuration() -> None:
    state = ViewState(RUN)  # the view never reached the world's queryable
    state.on_progress(keys.telemetry_progress(RUN), _progress(2, 5, ("r1", 1.0, 1.0)), 1.0)
    state.on_round_end(keys.world_round_end(RUN), _end(2, ("r1", True, 9)), 2.0)
    assert list(state.robots) == ["r1"] and sorted(state.rounds) == [2]
    state.on_boundary(keys.world_boundary(RUN), m.BoundaryStart(policy_round=1), 3.0)
    assert state.rounds == {} and state.phase == "boundary" and state.generation == 1


def test_the_state_of_every_robot_round_and_service_is_bounded() -> None:
    state = ViewState(RUN)  # before the configuration: at most 64 robots
    many = [(f"x{i}", 0.0, 0.0) for i in range(100)]
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 1, *many), 1.0)
    assert len(state.robots) == 64 and state.local_rejections == {}  # a message carries at most 64
    state.on_progress(keys.telemetry_progress(RUN), _progress(1, 2, ("y1", 0.0, 0.0)), 1.0)
    assert len(state.robots) == 64 and state.local_rejections == {"unknown_robot": 1}
    for i in range(100):
        report = m.RejectionReport(service=f"svc{i}", total=i, counts=[])
        state.on_rejections(keys.telemetry_rejections(RUN, f"svc{i}"), report, 1.0)
    assert len(state.services) == 64


def test_a_message_the_state_cannot_place_is_counted_and_the_view_goes_on() -> None:
    import asyncio

    from crossllm.view.bridge import dispatch_for
    from services.bus import Sample

    state = ViewState("run-x")

    def broken(key: str, msg: m.RunStatus, now: float) -> None:
        raise KeyError("r9")

    state.on_status = broken  # type: ignore[method-assign]
    dispatch = dispatch_for(state)
    key = keys.world_status("run-x")
    for _ in range(3):
        assert asyncio.run(dispatch(Sample(key, m.RunStatus(phase="running", round=1)))) is None
    assert state.local_rejections == {"unplaceable": 3}


def _ready(k: int, step: float, source: str = "llm", summary: str = "s") -> m.PolicyReady:
    policy = POLICY.model_copy(update={"step_size": step})
    mode = "SMALL_MUTATION" if k > 1 else ""
    return m.PolicyReady(robot_id="r1", round=k, source=source, cost_usd=0.25, policy=policy,  # type: ignore[arg-type]
                         mode=mode, summary=summary, rationale="r\x1b")  # fmt: skip


def test_each_robots_advice_the_changes_it_made_and_its_cost() -> None:
    """Issue #23 item 5: the advice of the newest policy, its diff against the policy before (from
    the robot's previous PolicyReady) and the LLM cost, per robot and for the run."""
    state = ViewState(RUN)
    _config(state)
    key = keys.robot_policy(RUN, "r1")
    state.on_policy(key, _ready(1, 2.0), 1.0)
    first = state.robots["r1"].advice
    assert first is not None and first["diff"] is None  # nothing before policy 1
    assert (first["round"], first["result"], first["rationale"]) == (1, "parsed", "r?")
    state.on_policy(key, _ready(2, 2.5, summary="<b>x</b>"), 2.0)
    second = state.robots["r1"].advice
    assert second is not None and second["diff"] == [["step_size", 2.0, 2.5]]
    assert (second["mode"], second["summary"]) == ("SMALL_MUTATION", "<b>x</b>")  # text; the page escapes it
    state.on_policy(key, _ready(2, 9.0), 3.0)  # a repeat of policy 2 changes nothing
    assert state.robots["r1"].advice == second
    state.on_policy(key, _ready(3, 2.5, source="fallback_previous", summary=""), 4.0)
    third = state.robots["r1"].advice
    assert third is not None and third["diff"] == [] and third["result"] == "not usable: previous policy kept"
    call = _llm("r1", 1, 100.0).model_copy(update={"cost_usd": 0.125})
    state.on_llm_call(keys.telemetry_llm(RUN, "r1"), call, 5.0)
    state.on_llm_call(keys.telemetry_llm(RUN, "r1"), call, 5.0)  # re-sent: counted once
    assert state.robots["r1"].cost_usd == 0.125 and state.section("llm")["cost_usd"] == 0.125
    assert state.section("robots")[0]["advice"] == third


def test_a_run_seen_first_by_its_boundary_is_one_run_whatever_arrives_before_its_configuration() -> None:
    """Run 2 under the same id, seen first by its round-1 boundary (a new run, the old roster
    kept); its round 1 ends before the world's configuration reply comes back (a fast run): that
    reply is run 2's own, not a third run."""
    state = ViewState(RUN)
    _config(state, epoch=1)
    state.on_round_end(keys.world_round_end(RUN), _end(1, ("r1", True, 41)), 1.0)
    state.on_status(keys.world_status(RUN), m.RunStatus(phase="done", round=1), 2.0)
    state.on_boundary(keys.world_boundary(RUN), m.BoundaryStart(policy_round=1), 3.0)
    assert state.runs == 2 and state.want_config
    state.on_round_end(keys.world_round_end(RUN), _end(1, ("r1", True, 30)), 4.0)  # run 2's data first
    _config(state, epoch=2, seed=2)  # then its configuration
    assert state.runs == 2 and state.cfg is not None and state.cfg.seed == 2
    assert sorted(state.rounds) == [1]  # run 2's round 1 is kept
    # a later configuration change with data is a new run again
    _config(state, epoch=2, seed=3)
    assert state.runs == 3 and state.rounds == {}
