"""One composite robot r_i = <T_i, M_i, U_i, D_i> minus the turtle (the world owns poses).

A pure state machine driven by the runner or by the robot service: it writes its LLM requests,
installs sanitized replies, picks tick actions with its controller, learns from transitions and
closes rounds (UCB credit, next advice, best-so-far records, history).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from contracts import messages as m
from shared.config import ExperimentConfig, RobotSlot
from shared.control.factory import make_controller
from shared.control.types import Choice, Controller, LearnOutcome
from shared.llm.writers import LlmRequest, LlmResponse, PolicyWriter
from shared.policy.context import init_context, refine_context
from shared.policy.parsing import parse_policy_reply
from shared.policy.prompts import init_messages, refine_messages
from shared.policy.schema import (
    ACTIONS,
    DEFAULT_POLICY,
    TEXT_FIELDS,
    PlatformCaps,
    Policy,
    SanitizeReport,
    clamp_to_platform,
    policy_from_dict,
    sanitize_policy,
)
from shared.robot.board import Board, best_dict
from shared.robot.ucb import Arm, UcbState, platform_lower_bound, ucb_credit
from shared.world.geometry import Pose, towards
from shared.world.rollout import Observation, Outcome, Transition

PolicySource = Literal["llm", "default", "fallback_default", "fallback_previous"]
Fallback = Literal["none", "default", "previous"]


@dataclass(frozen=True)
class PolicyInstall:
    """The result of loading one LLM reply (one line of llm_calls.jsonl)."""

    request: LlmRequest
    response: LlmResponse
    policy: Policy
    source: PolicySource
    parsed: bool
    fallback: Fallback
    report: SanitizeReport | None


def start_pose(cfg: ExperimentConfig, slot: RobotSlot) -> Pose:
    """The slot's start position, facing the goal unless a heading is configured."""
    x, y = slot.start
    heading = slot.heading if slot.heading is not None else towards(cfg.world_spec, x, y, *cfg.goal)
    return Pose(x, y, heading or 0.0)


class RobotAgent:
    """Policy, UCB1 state, controller, history and best-so-far record of one robot."""

    def __init__(
        self, cfg: ExperimentConfig, slot_index: int, tick_writer: PolicyWriter | None = None
    ) -> None:
        self.cfg = cfg
        self.slot_index = slot_index
        self.slot = cfg.robots[slot_index]
        self.robot_id = self.slot.robot_id
        self.start = start_pose(cfg, self.slot)
        self.start_distance = cfg.start_distance(self.slot)
        platform = self.slot.platform
        # issue #11: a platform caps the policy (sanitizer, defaults, fallbacks) and delta_max of L
        self.caps = PlatformCaps(platform.max_step, platform.max_turn_deg) if platform else None
        self.default_policy = clamp_to_platform(DEFAULT_POLICY, self.caps)[0]
        self.lower_bound = platform_lower_bound(self.start_distance, platform.max_step if platform else None)
        seeds = np.random.SeedSequence([cfg.seed, slot_index]).spawn(1)
        self.controller: Controller = make_controller(
            cfg, np.random.default_rng(seeds[0]), self.slot, tick_writer
        )
        self.ucb = UcbState(c=cfg.ucb_c) if cfg.ucb else None
        self.policy: Policy = self.default_policy
        self.policy_source: PolicySource = "default"
        self.texts: dict[str, str] = dict.fromkeys(TEXT_FIELDS, "")
        self.current_arm: Arm | None = None  # z^k: the advice that produced the active policy
        self.next_arm: Arm | None = None  # z^{k+1}
        self.history: list[dict[str, Any]] = []
        self.best: m.BestRecordMsg | None = None
        self._round = 0
        self._actions: Counter[str] = Counter()

    # ---- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything that persists across rounds (SPEC 5): restoring it continues identically."""
        return {
            "robot_id": self.robot_id,
            "round": self._round,
            "policy": self.policy.as_dict(),
            "policy_source": self.policy_source,
            "texts": dict(self.texts),
            "current_arm": self.current_arm.value if self.current_arm else None,
            "next_arm": self.next_arm.value if self.next_arm else None,
            "ucb": self.ucb.to_dict() if self.ucb else None,
            "history": list(self.history),
            "best": best_dict(self.best),
            "controller": self.controller.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["robot_id"] != self.robot_id:
            raise ValueError(f"checkpoint of {state['robot_id']} cannot restore {self.robot_id}")
        self._round = int(state["round"])
        self.policy = policy_from_dict(state["policy"])
        self.policy_source = state["policy_source"]
        self.texts = dict(state["texts"])
        self.current_arm = Arm(state["current_arm"]) if state["current_arm"] else None
        self.next_arm = Arm(state["next_arm"]) if state["next_arm"] else None
        self.ucb = UcbState.from_dict(state["ucb"]) if state["ucb"] else None
        self.history = list(state["history"])
        self.best = m.BestRecordMsg.model_validate(state["best"]) if state["best"] else None
        self.controller.load_state_dict(state["controller"])

    # ---- round-level path -------------------------------------------------------------
    def _common_prompt_args(self) -> dict[str, Any]:
        cfg = self.cfg
        return {
            "robot_id": self.robot_id,
            "model": self.slot.model,
            "rounds_total": cfg.rounds,
            "goal": cfg.goal,
            # the paper's open world reads as before; obstacles only when there are some
            "world": cfg.world.model_dump(exclude={"obstacles"} if not cfg.world.obstacles else None),
            "max_ticks": cfg.max_ticks,
            # a robot with a platform reads its limits; the paper's robots read as before
            **({"platform": self.slot.platform.model_dump()} if self.slot.platform else {}),
            "start": {
                "x": self.start.x,
                "y": self.start.y,
                "heading": self.start.heading,
                "distance": self.start_distance,
            },
        }

    def init_request(self) -> LlmRequest:
        args = self._common_prompt_args()
        messages = init_messages(**args)
        context = init_context(**{k: v for k, v in args.items() if k != "max_ticks"})
        return LlmRequest(self.robot_id, self.slot.model, 1, "init", None, tuple(messages), context=context)

    def refine_request(self, board: Board | None) -> LlmRequest:
        """After round k < K: H^k, theta^k, B^k (None when the board is off) and z^{k+1}."""
        policy_round = self._round + 1
        args = {
            **self._common_prompt_args(),
            "policy_round": policy_round,
            "current_policy": self.policy.as_dict(),
            "history": self.history,
            "best_own": self.best,
            "board": board if self.cfg.board else None,
            "mode": self.next_arm,
        }
        messages = refine_messages(**args, history_form=self.cfg.llm.prompt_history)
        context = refine_context(**{k: v for k, v in args.items() if k != "max_ticks"})
        mode = self.next_arm.value if self.next_arm else None
        return LlmRequest(
            self.robot_id, self.slot.model, policy_round, "refine", mode, tuple(messages), context=context
        )

    def install(self, request: LlmRequest, response: LlmResponse) -> PolicyInstall:
        """S[reply]: sanitize from DEFAULT_POLICY, or the stage-dependent fallback (SPEC 2)."""
        raw = parse_policy_reply(response.text)
        report: SanitizeReport | None = None
        fallback: Fallback = "none"
        if raw is not None:
            policy, report = sanitize_policy(raw, caps=self.caps)
            source: PolicySource = "llm"
            self.texts = {name: report.text.get(name, "") for name in TEXT_FIELDS}
        elif request.stage == "init":
            policy, source, fallback = self.default_policy, "fallback_default", "default"
            self.texts = dict.fromkeys(TEXT_FIELDS, "")
        else:
            policy, source, fallback = self.policy, "fallback_previous", "previous"
        self.policy, self.policy_source = policy, source
        # SPEC 10: the advice arm is credited for round k+1 even when the reply fell back.
        self.current_arm = Arm(request.mode) if request.mode else None
        return PolicyInstall(request, response, policy, source, raw is not None, fallback, report)

    def install_default(self) -> Policy:
        """No LLM at all (the RL-only baseline): DEFAULT_POLICY, source `default`, no call."""
        self.policy, self.policy_source = self.default_policy, "default"
        self.texts = dict.fromkeys(TEXT_FIELDS, "")
        self.current_arm = None
        return self.policy

    def keep_policy(self) -> Policy:
        """Past the advice timing M (`refine_rounds`): the policy stays, with its source, and no
        advice produced it, so no UCB arm is credited for the round."""
        self.current_arm = None
        return self.policy

    # ---- tick-level loop ------------------------------------------------------------
    def begin_round(self, round_index: int) -> None:
        """Reset round-specific statistics; networks, replay, epsilon, UCB, history persist."""
        self._round = round_index
        self._actions = Counter()
        self.controller.begin_round()

    def act(self, obs: Observation) -> Choice:
        choice = self.controller.choose(self.policy, obs)
        self._actions[choice.action.value] += 1
        return choice

    def learn(self, transition: Transition) -> LearnOutcome:
        return self.controller.learn(self.policy, transition)

    @property
    def blocking(self) -> bool:
        """Whether act() may block on I/O (a tick-level LLM call): run it off an event loop."""
        return self.controller.blocking

    def drain_tick_calls(self) -> list[m.LlmCallRow]:
        """The rows (with their transcripts) of the tick-level LLM calls since the last drain."""
        return self.controller.drain_tick_calls()

    def end_round(self, outcome: Outcome) -> m.RoundSummaryMsg:
        """Credit z^k, select z^{k+1}, update best-so-far, append to H (paper Algorithm 1)."""
        credit: float | None = None
        if self.ucb is not None and self.current_arm is not None:
            credit = ucb_credit(outcome.success, outcome.finish_tick, self.lower_bound)
            self.ucb.credit(self.current_arm, credit)
        advised = self.cfg.refine_rounds is None or self._round <= self.cfg.refine_rounds
        self.next_arm = self.ucb.select() if self.ucb is not None and advised else None  # none past M
        policy_dict = self.policy.as_dict()
        policy = m.PolicyFields(**policy_dict)
        if outcome.success and (self.best is None or outcome.finish_tick < self.best.finish_tick):
            self.best = m.BestRecordMsg(
                robot_id=self.robot_id, round=self._round, finish_tick=outcome.finish_tick, policy=policy
            )
        stats = self.controller.round_stats()
        self.history.append(
            {
                "round": self._round,
                "policy": policy_dict,
                "source": self.policy_source,
                "arm": self.current_arm.value if self.current_arm else None,
                "success": outcome.success,
                "finish_tick": outcome.finish_tick,
                "credit": credit,
                "episode_reward": stats.episode_reward,
                "final_distance": outcome.final_distance,
            }
        )
        return m.RoundSummaryMsg(
            slot=self.slot_index,
            robot_id=self.robot_id,
            model=self.slot.model,
            round=self._round,
            success=outcome.success,
            finish_tick=outcome.finish_tick,
            final_x=outcome.final_pose.x,
            final_y=outcome.final_pose.y,
            final_heading=outcome.final_pose.heading,
            final_distance=outcome.final_distance,
            policy=policy,
            policy_source=self.policy_source,
            mission=self.texts["mission"],
            rationale=self.texts["rationale"],
            expected_dqn_improvement=self.texts["expected_dqn_improvement"],
            cross_llm_summary=self.texts["cross_llm_summary"],
            current_arm=self.current_arm.value if self.current_arm else None,
            next_arm=self.next_arm.value if self.next_arm else None,
            ucb_credit=credit,
            episode_reward=stats.episode_reward,
            epsilon=stats.epsilon,
            action_counts={a.value: self._actions.get(a.value, 0) for a in ACTIONS},
            mean_loss=stats.mean_loss,
            best=self.best,
        )
