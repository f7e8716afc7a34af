"""Algorithm 1 of the paper for one configuration, in one process (SPEC sections 1-5).

Exactly K LLM calls per robot: one initialisation before round 1 and one refinement after every
non-final round, the N calls of a boundary issued concurrently; none inside the tick loop, none
after round K. Everything is seeded: the same configuration and seed give the same rows.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from crossllm.shared.config import ExperimentConfig
from crossllm.shared.exports import llm_call_row, record_row, tick_row
from crossllm.shared.llm.writers import (
    LlmRequest,
    PolicyWriter,
    budget_refusal,
    calls_allowed,
    complete_all,
    tokens_of,
)
from crossllm.shared.metrics.summary import RoundOutcome, summarize
from crossllm.shared.robot.agent import RobotAgent
from crossllm.shared.robot.board import RoundSummary, build_board
from crossllm.shared.world.rollout import Rollout


@dataclass
class RunResult:
    """Everything one run exports, as rows ready for the SPEC section 9 files."""

    config: ExperimentConfig
    run_id: str
    records: list[dict[str, Any]] = field(default_factory=list)
    ticks: list[dict[str, Any]] = field(default_factory=list)
    llm_calls: list[dict[str, Any]] = field(default_factory=list)
    transcripts: list[dict[str, Any]] = field(default_factory=list)
    outcomes: list[RoundOutcome] = field(default_factory=list)
    tokens_spent: int = 0

    def summary(self) -> dict[str, Any]:
        cfg = self.config
        order = [slot.robot_id for slot in cfg.robots]
        return summarize(self.outcomes, cfg.rounds, cfg.max_ticks, order)


ProgressFn = Callable[[int, Sequence[RoundSummary]], None]


def _boundary(
    writer: PolicyWriter, robots: Sequence[RobotAgent], requests: Sequence[LlmRequest], result: RunResult
) -> None:
    """Query the N dedicated LLMs concurrently; each reply is loaded only by its own robot."""
    cfg = result.config
    if cfg.llm.backend == "none":
        for robot in robots:
            robot.install_default()
        return
    if calls_allowed(cfg.llm.token_budget, result.tokens_spent):
        responses = complete_all(writer, requests)
    else:
        responses = [budget_refusal(cfg.llm.token_budget, result.tokens_spent) for _ in requests]
    result.tokens_spent += sum(tokens_of(r) for r in responses)
    installs = [
        robot.install(req, resp) for robot, req, resp in zip(robots, requests, responses, strict=True)
    ]
    for install in installs:
        result.llm_calls.append(llm_call_row(install))
        result.transcripts.append(
            {
                "robot_id": install.request.robot_id,
                "round": install.request.policy_round,
                "stage": install.request.stage,
                "messages": list(install.request.messages),
                "reply": install.response.text,
            }
        )


def run_rollout(
    cfg: ExperimentConfig, robots: Sequence[RobotAgent], round_index: int, result: RunResult
) -> Rollout:
    """One round's tick loop: every active robot acts once per tick, then the tick advances."""
    rollout = Rollout(
        world=cfg.world_spec,
        goal=cfg.goal,
        max_ticks=cfg.max_ticks,
        round=round_index,
        starts=[(r.robot_id, r.start) for r in robots],
    )
    by_id = {r.robot_id: r for r in robots}
    for robot in robots:
        robot.begin_round(round_index)
    while not rollout.finished and rollout.ticks < cfg.max_ticks:
        for robot_id in rollout.active():
            if rollout.settle_if_on_goal(robot_id):
                continue
            robot = by_id[robot_id]
            choice = robot.act(rollout.observe(robot_id))
            transition = rollout.step(robot_id, choice.action, robot.policy)
            learned = robot.learn(transition)
            result.ticks.append(tick_row(result.run_id, transition, choice, learned))
            for call in robot.drain_tick_calls():
                keys = ("robot_id", "round", "stage", "tick")
                transcript = {k: call[k] for k in keys} | {
                    "messages": call.pop("messages"),
                    "reply": call.pop("reply"),
                }
                result.transcripts.append(transcript)
                result.llm_calls.append(call)
        rollout.advance_tick()
    return rollout


def run_experiment(
    cfg: ExperimentConfig, writer: PolicyWriter, run_id: str, progress: ProgressFn | None = None
) -> RunResult:
    """Algorithm 1: initialise, then K rounds of rollout, round processing and refinement."""
    result = RunResult(cfg, run_id)
    robots = [RobotAgent(cfg, i, tick_writer=writer) for i in range(len(cfg.robots))]
    _boundary(writer, robots, [r.init_request() for r in robots], result)
    for k in range(1, cfg.rounds + 1):
        rollout = run_rollout(cfg, robots, k, result)
        summaries = []
        for robot in robots:
            outcome = rollout.outcome(robot.robot_id)
            if outcome is None:  # unreachable: the loop ends only when every robot is terminal
                raise RuntimeError(f"round {k}: robot {robot.robot_id} never became terminal")
            summary = robot.end_round(outcome)
            summaries.append(summary)
            result.records.append(record_row(cfg, run_id, robot, summary))
            result.outcomes.append(
                RoundOutcome(robot.robot_id, k, outcome.success, outcome.finish_tick, robot.lower_bound)
            )
        if progress is not None:
            progress(k, summaries)
        if k < cfg.rounds:
            board = build_board(k, summaries) if cfg.board else None
            _boundary(writer, robots, [r.refine_request(board) for r in robots], result)
    return result
