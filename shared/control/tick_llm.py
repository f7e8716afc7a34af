"""The per-tick LLM baseline (the paper's Future Work): the LLM picks every action.

This is what the paper's architecture avoids: a model call inside the tick loop. It exists to be
compared against. Calls are counted and capped per robot (`llm.tick_call_cap`); past the cap, or
when a reply names no valid action, the robot executes its policy's regional action, and every
such fallback is counted in llm_calls.jsonl (stage `tick`).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any, Literal

from contracts import messages as m
from shared.control.types import Choice, LearnOutcome, RoundStats
from shared.llm.writers import LlmRequest, LlmResponse, PolicyWriter, WriterAbort
from shared.policy.parsing import parse_policy_reply
from shared.policy.schema import ACTIONS, Action, Policy, regional_action
from shared.world.rollout import Observation, Transition

_ACTION_WORD = re.compile(
    r"\b(" + "|".join(sorted((a.value for a in ACTIONS), key=len, reverse=True)) + r")\b"
)


def tick_messages(
    robot_id: str, policy: Policy, obs: Observation, goal: tuple[int, int]
) -> tuple[dict[str, str], ...]:
    """A short prompt per tick: the state, the active policy, the action vocabulary."""
    context = {
        "stage": "tick",
        "robot_id": robot_id,
        "round": obs.round,
        "tick": obs.tick,
        "goal": list(goal),
        "x": obs.pose.x,
        "y": obs.pose.y,
        "heading": obs.pose.heading,
        "distance": obs.distance,
        "angle_error": obs.angle_error,
        "current_policy": policy.as_dict(),
        "regional_action": regional_action(policy, obs.distance, obs.angle_error).value,
        "actions": [a.value for a in ACTIONS],
    }
    system = (
        "You control a mobile robot one tick at a time. Pick exactly one action from: "
        + ", ".join(a.value for a in ACTIONS)
        + ". TURN_* rotate toward the goal; FORWARD moves step_size, *_SMALL moves near_step_size. "
        'Reply with JSON {"action": "<ACTION>"}.'
    )
    user = (
        f"Distance to goal {obs.distance:.2f}, angle error {obs.angle_error:.1f} deg. Next action?\n"
        "<context>\n" + json.dumps(context, sort_keys=True, separators=(",", ":")) + "\n</context>"
    )
    return ({"role": "system", "content": system}, {"role": "user", "content": user})


def parse_tick_reply(text: str | None) -> Action | None:
    """The action a tick reply names: a JSON/dict `action` field, else the first action word."""
    if not text:
        return None
    obj = parse_policy_reply(text)
    if obj is not None and isinstance(obj.get("action"), str):
        try:
            return Action(obj["action"].strip().upper())
        except ValueError:
            return None
    match = _ACTION_WORD.search(text.upper())
    return Action(match.group(1)) if match else None


@dataclass
class TickCall:
    """One tick-level call, kept for llm_calls.jsonl / llm_transcripts.jsonl."""

    request: LlmRequest
    response: LlmResponse | None  # None: not made (cap reached)
    tick: int
    action: Action
    parsed: bool
    fallback: Literal["none", "rule"]


@dataclass
class LlmTickController:
    """Asks the robot's LLM for every action; the regional rule stands in when it cannot."""

    writer: PolicyWriter
    robot_id: str
    model: str
    goal: tuple[int, int]
    cap: int
    calls_made: int = 0
    pending: list[TickCall] = field(default_factory=list)
    blocking = True  # every choose() is an LLM call (not a dataclass field: no annotation)

    def begin_round(self) -> None:
        pass

    def choose(self, policy: Policy, obs: Observation) -> Choice:
        rule = regional_action(policy, obs.distance, obs.angle_error)
        messages = tick_messages(self.robot_id, policy, obs, self.goal)
        request = LlmRequest(self.robot_id, self.model, obs.round, "tick", None, messages, tick=obs.tick)
        if self.calls_made >= self.cap:
            self.pending.append(TickCall(request, None, obs.tick, rule, False, "rule"))
            return Choice(rule, rule, None)
        self.calls_made += 1
        try:
            response = self.writer.complete(request)
        except WriterAbort:
            raise
        except Exception as exc:  # an unreachable LLM is a failed call, never a crashed run
            response = LlmResponse(text=None, error=f"{type(exc).__name__}: {exc}")
        action = parse_tick_reply(response.text)
        self.pending.append(TickCall(request, response, obs.tick, action or rule, action is not None,
                                     "none" if action else "rule"))  # fmt: skip
        return Choice(action or rule, rule, None)

    def learn(self, policy: Policy, transition: Transition) -> LearnOutcome:
        return LearnOutcome(None, None)

    def round_stats(self) -> RoundStats:
        return RoundStats(None, None, None)

    def drain(self) -> list[TickCall]:
        calls, self.pending = self.pending, []
        return calls

    def drain_tick_calls(self) -> list[m.LlmCallRow]:
        """The drained calls as llm_calls rows with their transcript (`messages`, `reply`)."""
        return [tick_call_row(call) for call in self.drain()]

    def state_dict(self) -> Any:
        return {"calls_made": self.calls_made}

    def load_state_dict(self, state: Any) -> None:
        self.calls_made = int(state["calls_made"])


def tick_call_row(call: TickCall) -> m.LlmCallRow:
    """The row of a tick call (the boundary calls' fields, stage `tick`) with its transcript."""
    resp = call.response
    return m.LlmCallRow(
        robot_id=call.request.robot_id,
        model=call.request.model,
        round=call.request.policy_round,
        stage="tick",
        mode="",
        latency_ms=resp.latency_ms if resp else 0.0,
        prompt_tokens=resp.prompt_tokens if resp else None,
        completion_tokens=resp.completion_tokens if resp else None,
        http_status=resp.http_status if resp else None,
        retries=resp.retries if resp else 0,
        parsed=call.parsed,
        fallback=call.fallback,
        error=(resp.error if resp else "tick call cap reached"),
        policy_source="",
        clamped=[],
        defaulted=[],
        messages=[dict(message) for message in call.request.messages],
        reply=resp.text if resp else None,
        truncated=resp.truncated if resp else False,
        tick=call.tick,
    )
