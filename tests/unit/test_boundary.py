"""The round-boundary step (shared/robot/boundary.py), the transcript split and the controller
protocol, checked against hand-computed rows."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from contracts import messages as m
from contracts.registry import decode_as, encode
from shared.config import ExperimentConfig, resolve_config
from shared.control.controllers import DqnController, RuleController
from shared.control.factory import calls_llm_per_tick, make_controller
from shared.control.tick_llm import LlmTickController
from shared.exports import LLM_CALL_COLUMNS, llm_call_line, transcript_line
from shared.llm.writers import LlmResponse, StubPolicyWriter
from shared.policy.schema import DEFAULT_POLICY, Action
from shared.robot.agent import RobotAgent
from shared.robot.boundary import BoundaryPlan, calls_writer, install_reply, plan_boundary
from shared.world.geometry import Pose
from shared.world.rollout import Observation


def _cfg(preset: str = "C4", **over: Any) -> ExperimentConfig:
    return resolve_config(preset, overrides=[("rounds", 3), ("max_ticks", 50), *over.items()])


# ---- plan_boundary ---------------------------------------------------------------------
def test_no_llm_installs_the_default_without_a_call() -> None:
    cfg = _cfg(**{"llm.backend": "none", "llm.token_budget": 10})
    assert plan_boundary(cfg, 0, 2) == BoundaryPlan("default")
    assert plan_boundary(cfg, 10**6, 2) == BoundaryPlan("default")  # the budget is irrelevant


def test_calls_are_made_while_the_spent_tokens_are_below_the_budget() -> None:
    assert plan_boundary(_cfg(), 10**9, 2) == BoundaryPlan("call")  # no budget: always call
    cfg = _cfg(**{"llm.token_budget": 100})
    assert plan_boundary(cfg, 0, 2) == BoundaryPlan("call")
    assert plan_boundary(cfg, 99, 2) == BoundaryPlan("call")


def test_a_spent_budget_refuses_with_no_reply() -> None:
    cfg = _cfg(**{"llm.token_budget": 100})
    plan = plan_boundary(cfg, 100, 2)
    assert plan.kind == "refuse"
    assert plan.refusal == LlmResponse(text=None, error="token budget exhausted: 100 of 100 tokens spent")
    assert plan_boundary(cfg, 250, 2).refusal == LlmResponse(
        text=None, error="token budget exhausted: 250 of 100 tokens spent"
    )


def test_past_the_advice_timing_the_policy_is_kept_without_a_call() -> None:
    """refine_rounds = M: the init call and the refinements after rounds 1..M (policies 2..M+1)
    ask the writer; every later boundary keeps (K = 3, M = 1: policies 1 and 2 call, 3 keeps)."""
    cfg = _cfg(refine_rounds=1)
    assert [plan_boundary(cfg, 0, p).kind for p in (1, 2, 3)] == ["call", "call", "keep"]
    assert [calls_writer(cfg, p) for p in (1, 2, 3)] == [True, True, False]
    initial_only = _cfg(refine_rounds=0)
    assert [plan_boundary(initial_only, 0, p).kind for p in (1, 2, 3)] == ["call", "keep", "keep"]
    assert [plan_boundary(_cfg(refine_rounds=3), 0, p).kind for p in (1, 2, 3)] == ["call"] * 3
    assert not calls_writer(_cfg(**{"llm.backend": "none"}), 1)
    # keeping beats a spent budget: nothing is asked, so nothing is refused
    assert plan_boundary(_cfg(refine_rounds=1, **{"llm.token_budget": 10}), 99, 3).kind == "keep"


# ---- install_reply ---------------------------------------------------------------------
def _refusal() -> LlmResponse:
    return LlmResponse(text=None, error="token budget exhausted: 100 of 100 tokens spent")


def test_refused_init_falls_back_to_the_default_and_records_it() -> None:
    agent = RobotAgent(_cfg(), 0)
    request = agent.init_request()
    call = install_reply(agent, request, _refusal())
    assert agent.policy == DEFAULT_POLICY and agent.policy_source == "fallback_default"
    assert call.tokens == 0
    assert llm_call_line(call.row) == {
        "robot_id": "r1",
        "model": agent.slot.model,
        "round": 1,
        "stage": "init",
        "mode": "",
        "latency_ms": 0.0,
        "prompt_tokens": None,
        "completion_tokens": None,
        "http_status": None,
        "retries": 0,
        "parsed": False,
        "fallback": "default",
        "error": "token budget exhausted: 100 of 100 tokens spent",
        "policy_source": "fallback_default",
        "clamped": [],
        "defaulted": [],
        "truncated": False,
    }
    assert list(llm_call_line(call.row)) == [*LLM_CALL_COLUMNS[:-1]]  # no tick on a boundary call
    assert transcript_line(call.row) == {
        "robot_id": "r1",
        "round": 1,
        "stage": "init",
        "messages": list(request.messages),
        "reply": None,
    }
    assert list(transcript_line(call.row)) == ["robot_id", "round", "stage", "messages", "reply"]


def test_a_valid_reply_is_installed_and_its_tokens_counted() -> None:
    agent = RobotAgent(_cfg(), 0)
    reply = {**DEFAULT_POLICY.as_dict(), "step_size": 9.0, "far_aligned": "TURN_ONLY", "mission": "go"}
    response = LlmResponse(json.dumps(reply), latency_ms=12.5, prompt_tokens=40, completion_tokens=2)
    call = install_reply(agent, agent.init_request(), response)
    assert call.tokens == 42
    assert agent.policy.step_size == 3.0  # clamped to the range's top
    assert agent.policy.far_aligned is Action.TURN_ONLY
    assert agent.texts["mission"] == "go" and agent.policy_source == "llm"
    row = call.row
    assert (row.parsed, row.fallback, row.policy_source) == (True, "none", "llm")
    assert (row.clamped, row.defaulted, row.error) == (["step_size"], [], None)
    assert (row.latency_ms, row.prompt_tokens, row.completion_tokens) == (12.5, 40, 2)
    assert row.reply == json.dumps(reply)


def test_a_failed_refine_keeps_the_previous_policy() -> None:
    cfg = _cfg()
    agent = RobotAgent(cfg, 1)
    install_reply(agent, agent.init_request(), StubPolicyWriter(cfg.seed).complete(agent.init_request()))
    before = agent.policy
    agent.begin_round(1)
    request = agent.refine_request(None)
    call = install_reply(agent, request, LlmResponse(text="no json here", completion_tokens=3))
    assert agent.policy == before and agent.policy_source == "fallback_previous"
    assert (call.row.stage, call.row.round, call.row.fallback) == ("refine", 2, "previous")
    assert (call.row.parsed, call.row.policy_source, call.tokens) == (False, "fallback_previous", 3)
    assert call.row.reply == "no json here"


def test_the_row_survives_the_wire_unchanged() -> None:
    agent = RobotAgent(_cfg(), 0)
    call = install_reply(agent, agent.init_request(), _refusal())
    assert decode_as(m.LlmCallRow, encode(call.row)) == call.row


# ---- the two lines of a call -----------------------------------------------------------
def test_the_lines_keep_the_order_and_the_tick_of_tick_calls() -> None:
    row = m.LlmCallRow(
        robot_id="R2", model="x", round=4, stage="tick", mode="", latency_ms=1.5, prompt_tokens=None,
        completion_tokens=None, http_status=200, retries=0, parsed=True, fallback="none", error=None,
        policy_source="", clamped=[], defaulted=[], messages=[{"role": "user", "content": "hi"}],
        reply="FORWARD", tick=17,
    )  # fmt: skip
    line = llm_call_line(row)
    assert list(line) == list(LLM_CALL_COLUMNS) and line["tick"] == 17 and "messages" not in line
    assert list(transcript_line(row).items()) == [
        ("robot_id", "R2"), ("round", 4), ("stage", "tick"), ("tick", 17),
        ("messages", [{"role": "user", "content": "hi"}]), ("reply", "FORWARD"),
    ]  # fmt: skip


# ---- the controller protocol -------------------------------------------------------------
def _obs() -> Observation:
    return Observation("r1", 1, 0, Pose(0.0, 0.0, 0.0), 20.0, 45.0)


def test_every_controller_drains_and_says_whether_it_blocks() -> None:
    rng = np.random.default_rng(0)
    rule, dqn = make_controller(_cfg("C3"), rng), make_controller(_cfg("C4"), rng)
    assert isinstance(rule, RuleController) and isinstance(dqn, DqnController)
    for controller in (rule, dqn):
        controller.choose(DEFAULT_POLICY, _obs())
        assert controller.blocking is False
        assert controller.drain_tick_calls() == []
    cfg = _cfg("LLM-per-tick")
    assert calls_llm_per_tick(cfg) and not calls_llm_per_tick(_cfg("C4"))
    tick = make_controller(cfg, rng, cfg.robots[0], StubPolicyWriter(cfg.seed))
    assert isinstance(tick, LlmTickController) and tick.blocking is True
    tick.choose(DEFAULT_POLICY, _obs())
    (row,) = tick.drain_tick_calls()
    assert (row.stage, row.tick, row.round) == ("tick", 0, 1)
    assert row.messages[0]["role"] == "system" and row.reply is not None
    assert tick.drain_tick_calls() == []


def test_the_tick_llm_controller_needs_a_writer() -> None:
    cfg = _cfg("LLM-per-tick")
    with pytest.raises(ValueError, match="needs its robot's slot and an LLM writer"):
        make_controller(cfg, np.random.default_rng(0), cfg.robots[0], None)
