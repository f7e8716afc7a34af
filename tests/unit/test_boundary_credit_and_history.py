"""The robot's round boundary under test (issue #13 item 2): UCB credit after a fallback, the
token-budget refusal, and the refinement prompt's COMPLETE history H_i^k.

Hand values (SPEC sections 3, 4, 10): robot r1 starts at (49, 40), goal (10, -5):
d0 = sqrt(39^2 + 45^2) = sqrt(1521 + 2025) = sqrt(3546) = 59.548..., L = max(1, ceil(59.548 / 3))
= ceil(19.849) = 20. Credit R = round6(0 if failed else min(1, L / max(T, 1))). Untried arms are
chosen first in the order KEEP_CURRENT, ADOPT_BEST_SHARED, SMALL_MUTATION, EXPLORE_NEW,
HYBRID_WITH_BEST; the initial policy has no arm and is never credited. SPEC 10: "The arm that was
the advice for round k is credited even if the refinement fell back to the previous policy."
"""

from __future__ import annotations

import asyncio
import json
import threading
from typing import Any

import pytest

from contracts import keys
from contracts import messages as m
from services.bus.memory import MemoryBus, MemoryHub
from services.robot import RobotService
from shared.config import ExperimentConfig, resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import LlmRequest, LlmResponse
from shared.policy.schema import Action
from shared.robot.agent import RobotAgent
from shared.robot.boundary import install_reply
from shared.world.geometry import Pose
from shared.world.rollout import Outcome
from tests.helpers import queued

# a valid reply, away from DEFAULT_POLICY in every field so a fallback to it would show
REPLY_POLICY: dict[str, Any] = {
    "step_size": 2.0, "near_step_size": 0.25, "max_turn_deg": 45.0, "align_threshold_deg": 5.0,
    "near_distance": 4.0, "far_misaligned": "TURN_ONLY", "far_aligned": "TURN_AND_FORWARD",
    "near_misaligned": "TURN_AND_FORWARD_SMALL", "near_aligned": "FORWARD",
}  # fmt: skip
REPLY_TEXT = json.dumps({**REPLY_POLICY, "mission": "m", "rationale": "r",
                         "expected_dqn_improvement": "e", "cross_llm_summary": "c"})  # fmt: skip


def _cfg(rounds: int = 4, **over: Any) -> ExperimentConfig:
    return resolve_config("C4", overrides=[("rounds", rounds), ("max_ticks", 50), *over.items()])


def _valid() -> LlmResponse:
    return LlmResponse(REPLY_TEXT, prompt_tokens=60, completion_tokens=40)


def _outcome(success: bool, tick: int) -> Outcome:
    return Outcome("r1", success, tick, Pose(10.0, -5.0, 180.0), 0.0 if success else 12.5)


def _round(agent: RobotAgent, k: int, success: bool, tick: int) -> Any:
    agent.begin_round(k)
    return agent.end_round(_outcome(success, tick))


def _context(request: LlmRequest) -> dict[str, Any]:
    """The machine-readable JSON block of a prompt (between the <context> tags)."""
    user = request.messages[-1]["content"]
    start = user.index("<context>\n") + len("<context>\n")
    return dict(json.loads(user[start : user.index("\n</context>")]))


# ---- credit after a fallback -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "reply",
    [
        LlmResponse("I would rather not write JSON today.", completion_tokens=9),  # no recoverable dict
        LlmResponse(None, error="HTTP 503 after 3 retries"),  # the call failed
        LlmResponse(None, error="token budget exhausted: 300 of 300 tokens spent"),  # a budget refusal
    ],
    ids=["unparseable", "failed-call", "budget-refusal"],
)
def test_the_advice_arm_is_credited_after_a_fallback(reply: LlmResponse) -> None:
    agent = RobotAgent(_cfg(), 0)
    assert (agent.robot_id, agent.lower_bound) == ("r1", 20)  # L = ceil(59.548 / 3) = 20
    install_reply(agent, agent.init_request(), _valid())
    first = _round(agent, 1, True, 40)
    # the initial policy has no arm: nothing credited; every arm untried -> KEEP_CURRENT first
    assert (first.current_arm, first.ucb_credit, first.next_arm) == (None, None, "KEEP_CURRENT")
    assert agent.ucb is not None and sum(agent.ucb.counts.values()) == 0

    request = agent.refine_request(None)
    assert (request.stage, request.mode, request.policy_round) == ("refine", "KEEP_CURRENT", 2)
    call = install_reply(agent, request, reply)
    assert (call.install.source, call.install.fallback) == ("fallback_previous", "previous")
    assert agent.policy.as_dict() == REPLY_POLICY  # the previous (round-1) policy is kept

    second = _round(agent, 2, True, 40)
    # KEEP_CURRENT advised round 2 and is credited although the reply fell back:
    # R = round6(min(1, 20 / 40)) = 0.5; n = 1, Rbar = 0 + (0.5 - 0) / 1 = 0.5
    assert (second.current_arm, second.ucb_credit, second.policy_source) == (
        "KEEP_CURRENT", 0.5, "fallback_previous",
    )  # fmt: skip
    assert agent.ucb.counts == {a: (1 if a.value == "KEEP_CURRENT" else 0) for a in agent.ucb.counts}
    assert agent.ucb.means["KEEP_CURRENT"] == 0.5  # type: ignore[index]
    assert second.next_arm == "ADOPT_BEST_SHARED"  # the next untried arm
    assert agent.history[1]["arm"] == "KEEP_CURRENT" and agent.history[1]["credit"] == 0.5
    assert agent.history[1]["source"] == "fallback_previous"


def test_a_fallback_at_every_refinement_still_credits_every_advised_arm() -> None:
    agent = RobotAgent(_cfg(rounds=4), 0)
    install_reply(agent, agent.init_request(), _valid())
    _round(agent, 1, True, 40)
    credits = []
    for k, (success, tick) in zip((2, 3, 4), ((True, 25), (False, 50), (True, 20)), strict=True):
        install_reply(agent, agent.refine_request(None), LlmResponse(None, error="down"))
        credits.append((_round(agent, k, success, tick).current_arm, agent.history[-1]["credit"]))
    # round 2 KEEP_CURRENT: min(1, 20/25) = 0.8; round 3 ADOPT_BEST_SHARED: failed -> 0.0;
    # round 4 SMALL_MUTATION: min(1, 20/20) = 1.0
    assert credits == [("KEEP_CURRENT", 0.8), ("ADOPT_BEST_SHARED", 0.0), ("SMALL_MUTATION", 1.0)]
    assert agent.ucb is not None
    assert {a.value: n for a, n in agent.ucb.counts.items()} == {
        "KEEP_CURRENT": 1, "ADOPT_BEST_SHARED": 1, "SMALL_MUTATION": 1, "EXPLORE_NEW": 0,
        "HYBRID_WITH_BEST": 0,
    }  # fmt: skip
    assert agent.next_arm is not None and agent.next_arm.value == "EXPLORE_NEW"


# ---- the prompt's complete history -----------------------------------------------------------------
def test_the_refinement_prompt_carries_every_completed_round() -> None:
    agent = RobotAgent(_cfg(rounds=4), 0)
    install_reply(agent, agent.init_request(), _valid())
    _round(agent, 1, True, 40)
    install_reply(agent, agent.refine_request(None), _valid())
    _round(agent, 2, False, 50)
    install_reply(agent, agent.refine_request(None), _valid())
    _round(agent, 3, True, 25)
    request = agent.refine_request(None)
    # KEEP_CURRENT (round 2) and ADOPT_BEST_SHARED (round 3) tried: SMALL_MUTATION is the next untried
    assert (request.policy_round, request.mode) == (4, "SMALL_MUTATION")
    context = _context(request)
    # H^3: one entry per completed round, oldest first; the controller learned nothing (no ticks
    # were run), so the DQN episode reward is 0.0 each round
    assert context["history"] == [
        {"round": 1, "policy": REPLY_POLICY, "source": "llm", "arm": None, "success": True,
         "finish_tick": 40, "credit": None, "episode_reward": 0.0, "final_distance": 0.0},
        # KEEP_CURRENT, timed out: credit 0.0
        {"round": 2, "policy": REPLY_POLICY, "source": "llm", "arm": "KEEP_CURRENT", "success": False,
         "finish_tick": 50, "credit": 0.0, "episode_reward": 0.0, "final_distance": 12.5},
        # ADOPT_BEST_SHARED, T = 25: round6(min(1, 20 / 25)) = 0.8
        {"round": 3, "policy": REPLY_POLICY, "source": "llm", "arm": "ADOPT_BEST_SHARED", "success": True,
         "finish_tick": 25, "credit": 0.8, "episode_reward": 0.0, "final_distance": 0.0},
    ]  # fmt: skip
    # best own so far: the lowest successful finish tick, 25 in round 3
    assert context["best_own"] == {"robot_id": "r1", "round": 3, "finish_tick": 25, "policy": REPLY_POLICY}
    assert "Last round (3) you reached the goal at tick 25." in request.messages[-1]["content"]
    # the init prompt has no history at all
    assert _context(agent.init_request())["history"] == []


# ---- the token budget --------------------------------------------------------------------------------
class CountingWriter:
    """A PolicyWriter answering every call with the same valid reply (60 + 40 tokens)."""

    def __init__(self) -> None:
        self.requests: list[LlmRequest] = []
        self._lock = threading.Lock()

    def complete(self, request: LlmRequest) -> LlmResponse:
        with self._lock:
            self.requests.append(request)
        return _valid()


def test_a_spent_budget_makes_no_call_and_records_a_refusal_credited_to_its_arm() -> None:
    # budget 300: the init boundary (spent 0 < 300) calls all 3 robots -> 3 * (60 + 40) = 300 spent;
    # at the next boundaries 300 < 300 is false: every robot is refused, no call at all
    cfg = _cfg(rounds=3, **{"llm.token_budget": 300, "max_ticks": 5})
    writer = CountingWriter()
    result = run_experiment(cfg, writer, "budget")
    assert sorted((r.robot_id, r.stage) for r in writer.requests) == [
        ("r1", "init"), ("r2", "init"), ("r3", "init"),
    ]  # fmt: skip
    assert result.tokens_spent == 300
    calls = [(c.robot_id, c.round, c.stage, c.mode, c.parsed, c.fallback,
              c.policy_source, c.prompt_tokens, c.completion_tokens, c.error)
             for c in result.llm_calls]  # fmt: skip
    refusal = "token budget exhausted: 300 of 300 tokens spent"
    assert calls == [
        *[(r, 1, "init", "", True, "none", "llm", 60, 40, None) for r in ("r1", "r2", "r3")],
        # round 2's advice: KEEP_CURRENT (every arm untried); round 3's: ADOPT_BEST_SHARED
        *[(r, 2, "refine", "KEEP_CURRENT", False, "previous", "fallback_previous", None, None, refusal)
          for r in ("r1", "r2", "r3")],
        *[(r, 3, "refine", "ADOPT_BEST_SHARED", False, "previous", "fallback_previous", None, None, refusal)
          for r in ("r1", "r2", "r3")],
    ]  # fmt: skip
    # each robot keeps the round-1 policy, and the refused rounds' arms are credited: every robot
    # times out in 5 ticks (d0 = 59.5 > 5 * 2.0), so R = 0.0 for both arms
    rows = [(r.robot_id, r.round, r.ucb_arm, r.ucb_credit, r.next_arm, r.policy_source,
             r.step_size, r.success, r.finish_tick) for r in result.records]  # fmt: skip
    assert rows == [
        *[(r, 1, None, None, "KEEP_CURRENT", "llm", 2.0, False, 5) for r in ("r1", "r2", "r3")],
        *[(r, 2, "KEEP_CURRENT", 0.0, "ADOPT_BEST_SHARED", "fallback_previous", 2.0, False, 5)
          for r in ("r1", "r2", "r3")],
        *[(r, 3, "ADOPT_BEST_SHARED", 0.0, "SMALL_MUTATION", "fallback_previous", 2.0, False, 5)
          for r in ("r1", "r2", "r3")],
    ]  # fmt: skip


def test_a_budget_just_above_the_spent_tokens_still_calls() -> None:
    # budget 301: after init 300 < 301 -> round 2's boundary calls (3 more, 600 spent); then
    # 600 >= 301 -> round 3's boundary is refused: 6 calls in all
    cfg = _cfg(rounds=3, **{"llm.token_budget": 301, "max_ticks": 5})
    writer = CountingWriter()
    result = run_experiment(cfg, writer, "budget")
    assert sorted((r.policy_round, r.robot_id) for r in writer.requests) == [
        (1, "r1"), (1, "r2"), (1, "r3"), (2, "r1"), (2, "r2"), (2, "r3"),
    ]  # fmt: skip
    assert result.tokens_spent == 600
    errors = [c.error for c in result.llm_calls if c.round == 3]
    assert errors == ["token budget exhausted: 600 of 301 tokens spent"] * 3


class CountingAsyncWriter:
    def __init__(self) -> None:
        self.requests: list[LlmRequest] = []

    async def complete(self, request: LlmRequest) -> LlmResponse:
        self.requests.append(request)
        return _valid()


def test_the_robot_service_refuses_its_call_when_the_world_says_the_budget_is_spent() -> None:
    cfg = _cfg(rounds=3, **{"llm.token_budget": 100})

    async def scenario() -> tuple[CountingAsyncWriter, RobotService, list[m.Message]]:
        hub = MemoryHub()
        writer = CountingAsyncWriter()
        robot = RobotService(MemoryBus(hub), "budget", cfg, 0, writer)
        ready = MemoryBus(hub).subscribe(keys.robot_policy("budget", "r1"))
        key = keys.world_boundary("budget")
        await robot._on_boundary_start(key, m.BoundaryStart(policy_round=1, tokens_spent=100))
        await asyncio.sleep(0)
        return writer, robot, queued(ready)

    writer, robot, ready = asyncio.run(scenario())
    assert writer.requests == []  # 100 of 100 spent: no call
    (msg,) = ready
    assert isinstance(msg, m.PolicyReady)
    assert (msg.round, msg.source, msg.tokens) == (1, "fallback_default", 0)
    assert robot.agent.policy.far_misaligned == Action.TURN_AND_FORWARD  # DEFAULT_POLICY
    (entry,) = robot.outbox.entries.values()
    row = entry[1]
    assert isinstance(row, m.LlmCallRow)
    assert (row.stage, row.round, row.parsed, row.fallback, row.policy_source, row.prompt_tokens) == (
        "init", 1, False, "default", "fallback_default", None,
    )  # fmt: skip
    assert row.error == "token budget exhausted: 100 of 100 tokens spent"
