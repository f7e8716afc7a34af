"""Mutation-testing kills for shared/control (issue #13 item 3): the per-tick LLM baseline's prompt,
reply parsing, call cap and llm_calls rows, plus the encoders and rewards at their boundaries.

Every expected value is a literal worked out by hand from SPEC / the docstrings; the code under test
is only called, never used to compute what it should return.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from shared.config import resolve_config
from shared.control.controllers import DqnController, learner_spec
from shared.control.encoding import encode_nav, encode_policy, encode_state, prior_one_hot
from shared.control.rewards import c4_reward, progress_reward
from shared.control.tick_llm import (
    LlmTickController,
    parse_tick_reply,
    tick_messages,
)
from shared.control.types import Choice, LearnOutcome, RoundStats
from shared.llm.writers import LlmRequest, LlmResponse, WriterAbort
from shared.policy.schema import DEFAULT_POLICY, Action, Policy
from shared.world.geometry import Pose
from shared.world.rollout import Observation, Transition

# far (12.5 > d_near 5) and misaligned (|-33.3| > alpha 10): DEFAULT_POLICY's far_misaligned
OBS = Observation("r0", 2, 7, Pose(1.5, -2.25, 90.0), 12.5, -33.3)

SYSTEM = (
    "You control a mobile robot one tick at a time. Pick exactly one action from: FORWARD, "
    "FORWARD_SMALL, TURN_ONLY, TURN_AND_FORWARD, TURN_AND_FORWARD_SMALL. TURN_* rotate toward the "
    "goal; FORWARD moves step_size, *_SMALL moves near_step_size. "
    'Reply with JSON {"action": "<ACTION>"}.'
)
CONTEXT = (
    '{"actions":["FORWARD","FORWARD_SMALL","TURN_ONLY","TURN_AND_FORWARD","TURN_AND_FORWARD_SMALL"],'
    '"angle_error":-33.3,"current_policy":{"align_threshold_deg":10.0,"far_aligned":"FORWARD",'
    '"far_misaligned":"TURN_AND_FORWARD","max_turn_deg":30.0,"near_aligned":"FORWARD_SMALL",'
    '"near_distance":5.0,"near_misaligned":"TURN_ONLY","near_step_size":0.5,"step_size":1.5},'
    '"distance":12.5,"goal":[4,-5],"heading":90.0,"regional_action":"TURN_AND_FORWARD",'
    '"robot_id":"r0","round":2,"stage":"tick","tick":7,"x":1.5,"y":-2.25}'
)
USER = "Distance to goal 12.50, angle error -33.3 deg. Next action?\n<context>\n" + CONTEXT + "\n</context>"


def test_tick_prompt_is_exactly_the_documented_text() -> None:
    messages = tick_messages("r0", DEFAULT_POLICY, OBS, (4, -5))
    assert messages == ({"role": "system", "content": SYSTEM}, {"role": "user", "content": USER})


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (None, None),
        ("", None),
        ('{"action": " turn_only "}', Action.TURN_ONLY),  # stripped, upper-cased
        ('{"action": "GO", "note": "FORWARD"}', None),  # a named but invalid action: no word search
        ('{"action": 3, "note": "turn_only"}', Action.TURN_ONLY),  # not a string: the first action word
        ("I pick turn_and_forward_small now", Action.TURN_AND_FORWARD_SMALL),  # the longest word wins
        ("then forward_small, then FORWARD", Action.FORWARD_SMALL),
        ("xFORWARD_FAST", None),  # no whole action word
        ("nothing here", None),
    ],
)
def test_tick_reply_parsing(text: str | None, expected: Action | None) -> None:
    assert parse_tick_reply(text) is expected


class Writer:
    def __init__(self, *replies: LlmResponse | Exception) -> None:
        self.replies = list(replies)
        self.requests: list[LlmRequest] = []

    def complete(self, request: LlmRequest) -> LlmResponse:
        self.requests.append(request)
        reply = self.replies.pop(0)
        if isinstance(reply, Exception):
            raise reply
        return reply


def controller(writer: Writer, cap: int) -> LlmTickController:
    return LlmTickController(writer, "r0", "m-1", (4, -5), cap)


def test_tick_controller_asks_then_falls_back_at_the_cap_and_on_errors() -> None:
    ok = LlmResponse('{"action": "FORWARD"}', 12.5, 30, 4, 200, 1)
    writer = Writer(ok, RuntimeError("boom"), LlmResponse("no idea"))
    ctl = controller(writer, cap=3)
    assert ctl.blocking is True
    ctl.begin_round()
    rule = Action.TURN_AND_FORWARD
    assert ctl.choose(DEFAULT_POLICY, OBS) == Choice(Action.FORWARD, rule, None)
    assert ctl.choose(DEFAULT_POLICY, OBS) == Choice(rule, rule, None)  # the writer raised
    assert ctl.choose(DEFAULT_POLICY, OBS) == Choice(rule, rule, None)  # no action word
    assert ctl.choose(DEFAULT_POLICY, OBS) == Choice(rule, rule, None)  # cap reached: no call
    assert ctl.calls_made == 3
    assert len(writer.requests) == 3
    req = writer.requests[0]
    assert (req.robot_id, req.model, req.policy_round, req.stage, req.mode, req.tick) == (
        "r0",
        "m-1",
        2,
        "tick",
        None,
        7,
    )
    assert req.messages[1]["content"] == USER
    assert ctl.learn(DEFAULT_POLICY, None) == LearnOutcome(None, None)  # type: ignore[arg-type]
    assert ctl.round_stats() == RoundStats(None, None, None)

    rows = [row.model_dump(exclude={"schema_version"}) for row in ctl.drain_tick_calls()]
    assert ctl.drain_tick_calls() == []  # drained
    common: dict[str, object] = {
        "robot_id": "r0",
        "model": "m-1",
        "round": 2,
        "stage": "tick",
        "mode": "",
        "tick": 7,
    }
    common |= {"policy_source": "", "clamped": [], "defaulted": [], "truncated": False}
    assert rows[0] == {
        **common,
        "latency_ms": 12.5,
        "prompt_tokens": 30,
        "completion_tokens": 4,
        "http_status": 200,
        "retries": 1,
        "parsed": True,
        "fallback": "none",
        "error": None,
        "messages": [{"role": "system", "content": SYSTEM}, {"role": "user", "content": USER}],
        "reply": '{"action": "FORWARD"}',
    }
    failed: dict[str, object] = {
        "latency_ms": 0.0,
        "prompt_tokens": None,
        "completion_tokens": None,
        "http_status": None,
    }
    failed |= {"retries": 0, "parsed": False, "fallback": "rule"}
    assert {k: v for k, v in rows[1].items() if k != "messages"} == {
        **common,
        **failed,
        "error": "RuntimeError: boom",
        "reply": None,
    }
    assert rows[2]["reply"] == "no idea"
    assert (rows[2]["parsed"], rows[2]["fallback"], rows[2]["error"]) == (False, "rule", None)
    assert {k: v for k, v in rows[3].items() if k != "messages"} == {
        **common,
        **failed,
        "error": "tick call cap reached",
        "reply": None,
    }
    assert rows[3]["messages"] == rows[0]["messages"]


def test_tick_controller_state_and_abort() -> None:
    ctl = controller(Writer(WriterAbort("replay diverged")), cap=2)
    with pytest.raises(WriterAbort, match="replay diverged"):
        ctl.choose(DEFAULT_POLICY, OBS)
    assert ctl.state_dict() == {"calls_made": 1}
    ctl.load_state_dict({"calls_made": "2"})
    assert ctl.calls_made == 2
    assert type(ctl.calls_made) is int
    assert ctl.choose(DEFAULT_POLICY, OBS) == Choice(Action.TURN_AND_FORWARD, Action.TURN_AND_FORWARD, None)


def f32(values: list[float]) -> np.ndarray:
    return np.array(values, dtype=np.float32)


POLICY = Policy(2.4, 0.25, 48.0, 9.0, 4.0, Action.TURN_AND_FORWARD, Action.FORWARD, Action.TURN_ONLY,
                Action.FORWARD_SMALL)  # fmt: skip


def test_encoders_scale_by_the_range_maxima() -> None:
    # [d/100, e/180, near, aligned, d_prev/100]: d = 4 = d_near (near), |e| = 9 = alpha (aligned)
    np.testing.assert_array_equal(encode_nav(POLICY, 4.0, -9.0, 6.0), f32([0.04, -0.05, 1, 1, 0.06]))
    np.testing.assert_array_equal(encode_nav(POLICY, 4.5, 9.5, 4.0), f32([0.045, 9.5 / 180, 0, 0, 0.04]))
    # [delta/3, delta_near/1, omega/60, alpha/45, d_near/10]
    np.testing.assert_array_equal(encode_policy(POLICY), f32([0.8, 0.25, 0.8, 0.2, 0.4]))
    np.testing.assert_array_equal(prior_one_hot(POLICY, 4.0, 20.0), f32([0, 0, 1, 0, 0]))  # TURN_ONLY
    full = encode_state(15, POLICY, 30.0, 0.0, 31.5)
    assert full.dtype == np.float32
    np.testing.assert_array_equal(
        full,
        f32([0.3, 0, 0, 1, 0.315, 0.8, 0.25, 0.8, 0.2, 0.4, 1, 0, 0, 0, 0]),  # far aligned: FORWARD
    )
    assert encode_state(5, POLICY, 30.0, 0.0, 31.5).shape == (5,)
    with pytest.raises(ValueError, match="state_dim must be 5 or 15, got 7"):
        encode_state(7, POLICY, 30.0, 0.0, 31.5)


@pytest.mark.parametrize(
    ("action", "d_t", "e_t", "d_next", "e_next", "goal", "timeout", "expected"),
    [
        # away by exactly eps_d is not away: base only (far, FORWARD)
        (Action.FORWARD, 10.0, 0.0, 10.0 + 1e-6, 0.0, False, False, -0.01),
        # away by 2e-6, far: -0.01 - 0.02
        (Action.FORWARD, 10.0, 0.0, 10.0 + 2e-6, 0.0, False, False, -0.03),
        # d_t = d_near exactly is near; away: -0.01 - 0.02 - 0.05, near large motion -0.01
        (Action.TURN_AND_FORWARD, 5.0, 0.0, 5.5, 0.0, False, False, -0.09),
        # near, FORWARD_SMALL is not a large motion; reaches the goal: -0.01 + 1
        (Action.FORWARD_SMALL, 1.0, 0.0, 0.2, 0.0, True, False, 0.99),
        # near FORWARD onto the goal: no large-motion penalty; and a timeout too: -0.01 + 1 - 1
        (Action.FORWARD, 2.0, 0.0, 0.0, 0.0, True, True, -0.01),
        # corrective turn: |e_t| = 20 > alpha 10 and |e_next| = 5 < 20 - eps_e: -0.01 + 0.005
        (Action.TURN_ONLY, 20.0, -20.0, 20.0, 5.0, False, False, -0.005),
        # turn at |e_t| = alpha exactly is not corrective: -0.01 - 0.01
        (Action.TURN_ONLY, 20.0, 10.0, 20.0, 0.0, False, False, -0.02),
        # |e_next| = |e_t| - eps_e exactly is not a correction: -0.02
        (Action.TURN_ONLY, 20.0, 30.0, 20.0, 30.0 - 1e-6, False, False, -0.02),
        # far timeout: -0.01 - 1
        (Action.TURN_AND_FORWARD_SMALL, 20.0, 0.0, 19.0, 0.0, False, True, -1.01),
    ],
)
def test_c4_reward_boundaries(
    action: Action,
    d_t: float,
    e_t: float,
    d_next: float,
    e_next: float,
    goal: bool,
    timeout: bool,
    expected: float,
) -> None:
    assert c4_reward(DEFAULT_POLICY, action, d_t, e_t, d_next, e_next, goal, timeout) == pytest.approx(
        expected, abs=1e-12
    )


def test_progress_reward() -> None:
    assert progress_reward(10.0, 8.0, False, False) == pytest.approx(0.19, abs=1e-12)  # -0.01 + 0.1 * 2
    assert progress_reward(10.0, 11.0, False, True) == pytest.approx(-1.11, abs=1e-12)  # -0.01 - 0.1 - 1
    assert progress_reward(1.0, 0.0, True, False) == pytest.approx(1.09, abs=1e-12)  # -0.01 + 0.1 + 1


def test_tick_context_is_valid_json_with_the_policy() -> None:
    user = tick_messages("r0", DEFAULT_POLICY, OBS, (4, -5))[1]["content"]
    ctx = json.loads(user.split("<context>\n")[1].split("\n</context>")[0])
    assert ctx["goal"] == [4, -5]
    assert ctx["current_policy"]["step_size"] == 1.5


def _dqn(preset: str = "C4", *overrides: tuple[str, object]) -> DqnController:
    cfg = resolve_config(preset, overrides=[("rounds", 2), ("max_ticks", 50), *overrides])
    return DqnController(cfg, learner_spec(cfg), np.random.default_rng(0))


def test_learner_spec_double_only_for_double_dqn_and_the_backend_kept() -> None:
    c4 = resolve_config("C4", overrides=[("learner_backend", "reference")])
    assert (learner_spec(c4).double, learner_spec(c4).backend) == (True, "reference")
    c1 = resolve_config("C1")
    assert (learner_spec(c1).double, learner_spec(c1).backend) == (False, "fast")


def test_dqn_controller_uses_its_generator_and_the_prior_when_greedy() -> None:
    rng = np.random.default_rng(3)
    cfg = resolve_config("C4", overrides=[("beta", 1000.0)])
    ctl = DqnController(cfg, learner_spec(cfg), rng)
    assert ctl.agent.rng is rng
    ctl.agent._epsilon = 0.0  # greedy: argmax Q + 1000 * prior, the prior's action whatever Q is
    rule = Action.TURN_AND_FORWARD  # OBS: far, misaligned
    assert ctl.choose(DEFAULT_POLICY, OBS) == Choice(rule, rule, 0.0)
    near = Observation("r0", 2, 8, Pose(3.0, -5.0, 0.0), 1.0, 0.0)  # near, aligned: FORWARD_SMALL
    assert ctl.choose(DEFAULT_POLICY, near) == Choice(Action.FORWARD_SMALL, Action.FORWARD_SMALL, 0.0)


def test_vanilla_learn_adds_the_arrival_bonus_and_refuses_without_choose() -> None:
    ctl = _dqn("C1")
    with pytest.raises(RuntimeError, match=r"^learn\(\) called without a preceding choose\(\)$"):
        ctl.learn(DEFAULT_POLICY, None)  # type: ignore[arg-type]
    before = Observation("r0", 1, 4, Pose(4.0, -4.2, 180.0), 0.8, 0.0)
    ctl.choose(DEFAULT_POLICY, before)
    arrival = Transition(
        before, Action.FORWARD_SMALL, 0.0, 0.5, Pose(4.0, -4.7, 180.0), 0.3, 0.0, True, False
    )
    # progress reward: -0.01 + 0.1 * (0.8 - 0.3) + 1 = 1.04
    assert ctl.learn(DEFAULT_POLICY, arrival).reward == pytest.approx(1.04, abs=1e-12)


def test_dqn_round_stats_mean_loss_and_state_round_trip() -> None:
    ctl = _dqn()
    assert ctl.round_stats() == RoundStats(0.0, 1.0, None)  # no loss yet; epsilon starts at 1.0
    ctl._losses = [0.5, 1.5]
    ctl._episode_reward = -0.25
    assert ctl.round_stats() == RoundStats(-0.25, 1.0, 1.0)  # mean of 0.5 and 1.5
    assert type(ctl.round_stats().mean_loss) is float
    state = ctl.state_dict()
    state["epsilon"] = 0.25
    state["updates"] = 7
    other = _dqn()
    other.load_state_dict(state)
    assert (other.agent.epsilon, other.agent.updates) == (0.25, 7)


def test_tick_calls_keep_the_executed_action() -> None:
    # TickCall.action: the reply's action, else the rule's (no exporter reads it yet: see the report)
    ok = LlmResponse('{"action": "FORWARD"}')
    ctl = controller(Writer(ok, LlmResponse("?")), cap=2)
    for _ in range(3):
        ctl.choose(DEFAULT_POLICY, OBS)
    calls = ctl.drain()
    rule = Action.TURN_AND_FORWARD
    assert [(c.action, c.parsed, c.fallback, c.tick) for c in calls] == [
        (Action.FORWARD, True, "none", 7),
        (rule, False, "rule", 7),
        (rule, False, "rule", 7),  # the cap
    ]
    assert calls[2].response is None
