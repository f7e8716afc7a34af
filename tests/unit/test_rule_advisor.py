"""The rule-based advisor (issue #23): each rule with hand-computed values, its reply through the
LLM's parse / sanitize path, the data it reads being the prompt's own, its presets and the
advice-timing factor (refine_rounds)."""

from __future__ import annotations

import hashlib
import json
import re
from typing import Any

import numpy as np
import pytest

from services.llm_writers import async_writer, roster_writer, sync_writer
from shared.config import BASELINES, PRESETS, TIMING, ConfigError, preset_names, resolve_config
from shared.experiment import run_experiment
from shared.llm.advisor import describe_advisor
from shared.llm.rule import RULE_VERSION, RulePolicyWriter, rule_policy, rule_reply
from shared.llm.writers import LlmRequest, StubPolicyWriter
from shared.metrics.report_data import describe_config
from shared.policy.parsing import parse_policy_reply
from shared.policy.schema import sanitize_policy
from shared.robot.agent import RobotAgent

PAPER_RANGES = {
    "step_size": [0.5, 3.0], "near_step_size": [0.01, 1.0], "max_turn_deg": [3.0, 60.0],
    "align_threshold_deg": [1.0, 45.0], "near_distance": [1.0, 10.0],
}  # fmt: skip
CURRENT = {
    "step_size": 1.5, "near_step_size": 0.5, "max_turn_deg": 30.0, "align_threshold_deg": 10.0,
    "near_distance": 5.0, "far_misaligned": "TURN_AND_FORWARD", "far_aligned": "FORWARD",
    "near_misaligned": "TURN_ONLY", "near_aligned": "FORWARD_SMALL",
}  # fmt: skip
SHARED = {
    "step_size": 3.0, "near_step_size": 1.0, "max_turn_deg": 60.0, "align_threshold_deg": 20.0,
    "near_distance": 2.0, "far_misaligned": "TURN_ONLY", "far_aligned": "FORWARD",
    "near_misaligned": "TURN_AND_FORWARD_SMALL", "near_aligned": "FORWARD_SMALL",
}  # fmt: skip
OWN = {**CURRENT, "step_size": 2.0, "near_distance": 3.0}


def _refine(mode: str | None, *, success: bool = True, round_: int = 2, own: bool = False,
            shared: bool = False, current: dict[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
    return {
        "stage": "refine", "robot_id": "r1", "policy_round": round_, "mode": mode,
        "ranges": PAPER_RANGES, "current_policy": dict(current or CURRENT), "goal": [10, -5],
        "history": [{"round": round_ - 1, "success": success, "finish_tick": 40 if success else 1000}],
        "best_own": {"robot_id": "r1", "round": 1, "finish_tick": 30, "policy": OWN} if own else None,
        "best_shared": {"robot_id": "r2", "round": 1, "finish_tick": 25, "policy": SHARED}
        if shared else None,
    }  # fmt: skip


def test_init_is_the_default_policy_at_full_speed() -> None:
    policy, _ = rule_policy({"stage": "init", "ranges": PAPER_RANGES}, seed=0)
    assert policy == {**CURRENT, "step_size": 3.0, "near_step_size": 1.0, "max_turn_deg": 60.0}
    slow = {
        **PAPER_RANGES,
        "step_size": [0.5, 1.0],
        "near_step_size": [0.01, 1.0],
        "max_turn_deg": [3.0, 30.0],
    }
    policy, _ = rule_policy({"stage": "init", "ranges": slow}, seed=0)  # a capped platform's ranges
    assert (policy["step_size"], policy["near_step_size"], policy["max_turn_deg"]) == (1.0, 1.0, 30.0)


def test_keep_returns_the_current_policy() -> None:
    assert rule_policy(_refine("KEEP_CURRENT", own=True, shared=True), 0)[0] == CURRENT


def test_adopt_takes_the_best_shared_then_own_best_then_current() -> None:
    assert rule_policy(_refine("ADOPT_BEST_SHARED", own=True, shared=True), 0)[0] == SHARED
    assert rule_policy(_refine("ADOPT_BEST_SHARED", own=True), 0)[0] == OWN
    assert rule_policy(_refine("ADOPT_BEST_SHARED"), 0)[0] == CURRENT


def test_small_mutation_moves_the_round_s_field_a_tenth_of_its_range() -> None:
    # round 2: step_size, range 2.5 -> step 0.25; toward speed after a success, caution after a timeout
    assert rule_policy(_refine("SMALL_MUTATION"), 0)[0] == {**CURRENT, "step_size": 1.75}
    assert rule_policy(_refine("SMALL_MUTATION", success=False), 0)[0] == {**CURRENT, "step_size": 1.25}
    # round 3: near_step_size, range 0.99 -> 0.099; round 6: near_distance, where speed is smaller
    assert rule_policy(_refine("SMALL_MUTATION", round_=3), 0)[0] == {**CURRENT, "near_step_size": 0.599}
    assert rule_policy(_refine("SMALL_MUTATION", round_=6), 0)[0] == {**CURRENT, "near_distance": 4.1}
    # round 7 cycles back to step_size; one at its bound passes the move to the next field
    at_top = {**CURRENT, "step_size": 3.0}
    policy, note = rule_policy(_refine("SMALL_MUTATION", round_=7, current=at_top), 0)
    assert policy == {**at_top, "near_step_size": 0.599}
    assert "near_step_size 0.5 -> 0.599 (toward speed)" in note


def test_explore_draws_every_number_from_the_documented_stream() -> None:
    ctx = _refine("EXPLORE_NEW", round_=4)
    text = json.dumps(["rule-explore", 7, "r1", 4], separators=(",", ":"))
    rng = np.random.default_rng(
        int.from_bytes(hashlib.blake2b(text.encode(), digest_size=16).digest(), "big")
    )
    expected = {name: round(rng.uniform(lo, hi), 6) for name, (lo, hi) in PAPER_RANGES.items()}
    policy, _ = rule_policy(ctx, seed=7)
    assert {name: policy[name] for name in PAPER_RANGES} == expected
    assert all(
        policy[k] == CURRENT[k] for k in ("far_misaligned", "far_aligned", "near_misaligned", "near_aligned")
    )
    assert rule_policy(ctx, seed=8)[0] != policy  # another seed, another draw
    assert rule_policy(ctx, seed=7)[0] == policy  # and the same one again


def test_hybrid_takes_numeric_midpoints_and_the_best_s_actions() -> None:
    policy, _ = rule_policy(_refine("HYBRID_WITH_BEST", own=True, shared=True), 0)
    assert policy == {
        "step_size": 2.25, "near_step_size": 0.75, "max_turn_deg": 45.0, "align_threshold_deg": 15.0,
        "near_distance": 3.5, "far_misaligned": "TURN_ONLY", "far_aligned": "FORWARD",
        "near_misaligned": "TURN_AND_FORWARD_SMALL", "near_aligned": "FORWARD_SMALL",
    }  # fmt: skip
    own_only, _ = rule_policy(_refine("HYBRID_WITH_BEST", own=True), 0)  # no board best: own best
    assert (own_only["step_size"], own_only["near_distance"]) == (1.75, 4.0)
    assert rule_policy(_refine("HYBRID_WITH_BEST"), 0)[0] == CURRENT


def test_without_advice_the_rule_hill_climbs_from_its_own_best() -> None:
    assert rule_policy(_refine(None, own=True), 0)[0] == {**OWN, "step_size": 2.25}
    assert rule_policy(_refine(None), 0)[0] == {**CURRENT, "step_size": 1.75}


def test_the_reply_passes_the_llm_s_parser_and_sanitizer_untouched() -> None:
    for mode in (
        "KEEP_CURRENT",
        "ADOPT_BEST_SHARED",
        "SMALL_MUTATION",
        "EXPLORE_NEW",
        "HYBRID_WITH_BEST",
        None,
    ):
        text = rule_reply(_refine(mode, own=True, shared=True), 3)
        raw = parse_policy_reply(text)
        assert raw is not None
        policy, report = sanitize_policy(raw)
        assert (report.clamped, report.defaulted) == ((), ())
        assert policy.as_dict() == rule_policy(_refine(mode, own=True, shared=True), 3)[0]
        assert RULE_VERSION in report.text["rationale"]


def test_the_writer_spends_no_tokens_and_fails_like_a_call_without_its_data() -> None:
    writer = RulePolicyWriter(seed=0)
    request = LlmRequest("r1", "m", 2, "refine", "KEEP_CURRENT", (), context=_refine("KEEP_CURRENT"))
    response = writer.complete(request)
    assert (response.prompt_tokens, response.completion_tokens, response.error) == (0, 0, None)
    bare = writer.complete(LlmRequest("r1", "m", 2, "refine", "KEEP_CURRENT", ()))
    assert bare.text is None and bare.error == "rule advisor: the request carries no prompt data"
    tick = writer.complete(LlmRequest("r1", "m", 2, "tick", None, (), context={"stage": "tick"}))
    assert (
        tick.error == "rule advisor: the rule-based advisor writes init and refine policies, not stage 'tick'"
    )


def _context_block(request: LlmRequest) -> dict[str, Any]:
    found = re.search(r"<context>\n(.*)\n</context>", request.messages[-1]["content"])
    assert found is not None
    return dict(json.loads(found[1]))


def test_the_advisor_reads_exactly_the_data_the_llm_prompt_carries() -> None:
    """The request's context is the prompt's <context> block, value for value (the full form)."""
    cfg = resolve_config("C4-rule", overrides=[("rounds", 3), ("max_ticks", 120)])
    result = run_experiment(cfg, roster_writer(cfg), "ctx")
    agent = RobotAgent(cfg, 0)
    init = agent.init_request()
    assert json.loads(json.dumps(init.context)) == _context_block(init)
    agent.history = [json.loads(json.dumps(r.model_dump())) for r in result.records[:1]]  # any history
    refine = agent.refine_request(None)
    assert json.loads(json.dumps(refine.context)) == _context_block(refine)


def test_c4_rule_is_c4_with_the_rule_writer_in_every_path() -> None:
    cfg = resolve_config("C4-rule")
    assert "C4-rule" in BASELINES and cfg.llm.backend == "rule"
    c4 = resolve_config("C4").model_dump()
    changed = {k for k, v in cfg.model_dump().items() if k != "config" and c4[k] != v}
    assert changed == {"llm"}
    assert isinstance(roster_writer(cfg), RulePolicyWriter)
    assert isinstance(sync_writer(cfg, 0), RulePolicyWriter)
    assert isinstance(async_writer(cfg, 0).stub, RulePolicyWriter)  # type: ignore[attr-defined]
    assert describe_advisor(cfg.model_dump(mode="json")) == "rule-based (crossllm rule v1)"
    assert preset_names("ablations")[-1] == "C4-rule"


def test_a_rule_run_records_every_call_as_parsed_and_free() -> None:
    cfg = resolve_config("C4-rule", overrides=[("rounds", 3), ("max_ticks", 200)])
    result = run_experiment(cfg, roster_writer(cfg), "rule")
    assert len(result.llm_calls) == 9 and all(c.parsed and c.error is None for c in result.llm_calls)
    assert result.tokens_spent == 0
    first = {c.robot_id: c for c in result.llm_calls if c.round == 1}
    assert all(json.loads(c.reply or "")["step_size"] == 3.0 for c in first.values())
    again = run_experiment(cfg, roster_writer(cfg), "rule")  # deterministic
    assert [c.reply for c in again.llm_calls] == [c.reply for c in result.llm_calls]


def test_advisor_descriptions() -> None:
    assert describe_advisor({"llm": {"backend": "stub"}}) == "LLM: stub"
    assert (
        describe_advisor({"llm": {"backend": "stub", "stub_faults": "all=0.1"}})
        == "LLM: stub (faults all=0.1)"
    )
    assert describe_advisor({"llm": {"backend": "none"}}) == "none (RL-only: DEFAULT_POLICY)"
    roster = [{"model": "SmolLM2-135M-Instruct"}, {"model": "SmolLM2-135M-Instruct"}]
    assert (
        describe_advisor({"llm": {"backend": "http"}, "roster": roster})
        == "LLM: SmolLM2-135M-Instruct (http)"
    )
    local = {"llm": {"backend": "http", "endpoint": {"base_url": "http://127.0.0.1:5/v1"}}, "roster": roster}
    assert describe_advisor(local) == "LLM: SmolLM2-135M-Instruct (http at http://127.0.0.1:5/v1)"
    roster[1] = {"model": "Phi-4", "llm": {"base_url": "https://api.example/v1"}}
    assert describe_advisor(local) == (
        "LLM: SmolLM2-135M-Instruct, Phi-4 (http at http://127.0.0.1:5/v1, https://api.example/v1)"
    )
    assert describe_advisor({"llm": {"backend": "rule"}, "refine_rounds": 5}) == (
        "rule-based (crossllm rule v1); refines after rounds 1..5, then keeps"
    )
    assert describe_advisor({"llm": {"backend": "stub"}, "refine_rounds": 0}) == (
        "LLM: stub; initial policy only, then keeps"
    )
    rule = resolve_config("C4-rule").model_dump(mode="json")
    assert describe_config(rule) == "rule advisor + shared board + UCB + Double DQN"
    assert (
        describe_config(resolve_config("RL-only").model_dump(mode="json"))
        == "no LLM (no shared board) + Double DQN"
    )


# ---- the advice-timing factor ------------------------------------------------------------------
def test_timing_presets_and_their_validation() -> None:
    assert TIMING == ("C4-M5", "C4-M10", "C4-M15")
    assert [PRESETS[name]["refine_rounds"] for name in TIMING] == [5, 10, 15]
    assert preset_names("timing") == ["C4", *TIMING]
    with pytest.raises(ConfigError, match=r"refine_rounds = 15 exceeds rounds \(K = 10\)"):
        resolve_config("C4-M15", overrides=[("rounds", 10)])
    with pytest.raises(ConfigError, match="refine_rounds: Input should be greater than or equal to 0"):
        resolve_config("C4", overrides=[("refine_rounds", -1)])
    with pytest.raises(ConfigError, match="no policy writer whose advice could be timed"):
        resolve_config("RL-only", overrides=[("refine_rounds", 3)])
    with pytest.raises(ConfigError, match="the rule-based advisor writes round policies, not per-tick"):
        resolve_config("LLM-per-tick", overrides=[("llm.backend", "rule")])


def test_past_m_rounds_every_robot_keeps_its_policy_without_a_call() -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 5), ("max_ticks", 200), ("refine_rounds", 2)])
    result = run_experiment(cfg, StubPolicyWriter(cfg.seed), "timing")
    assert sorted({(c.round, c.stage) for c in result.llm_calls}) == [
        (1, "init"),
        (2, "refine"),
        (3, "refine"),
    ]
    assert len(result.llm_calls) == 3 * 3
    by_robot: dict[str, list[Any]] = {}
    for row in result.records:
        by_robot.setdefault(row.robot_id, []).append(row)
    fields = ("step_size", "near_step_size", "max_turn_deg", "far_aligned", "policy_source")
    for rows in by_robot.values():
        assert [r.round for r in rows] == [1, 2, 3, 4, 5]
        assert all(getattr(rows[k], f) == getattr(rows[2], f) for k in (3, 4) for f in fields)
        assert [r.ucb_arm for r in rows[3:]] == [None, None]  # no advice produced a kept policy
        assert rows[2].ucb_arm is not None
        # round 2's end advises policy 3 (asked), round 3's and later advise nothing
        assert [r.next_arm is None for r in rows] == [False, False, True, True, True]
