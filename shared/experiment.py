"""Algorithm 1 of the paper for one configuration, in one process (SPEC sections 1-5).

Exactly K LLM calls per robot (M + 1 with the advice timing M, `refine_rounds`): one
initialisation before round 1 and one refinement after every non-final round (the first M), the
N calls of a boundary issued concurrently; none inside the tick loop, none after round K.
Everything is seeded: the same configuration and seed give the same rows.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from contracts import messages as m
from shared.config import ExperimentConfig
from shared.evaluation import check_eval_config, evaluates_after, run_eval_phase
from shared.exports import record_row, tick_row, transcript_line
from shared.llm.writers import LlmRequest, PolicyWriter, complete_all
from shared.metrics.summary import RoundOutcome, summarize
from shared.robot.agent import RobotAgent
from shared.robot.board import Board, board_view_rows, build_board, received_board
from shared.robot.boundary import install_reply, plan_boundary
from shared.world.geometry import action_motion
from shared.world.rollout import Rollout


@dataclass
class RunResult:
    """Everything one run exports, as the typed rows of the SPEC section 9 files (the models of
    contracts/messages.py an in-process run builds and the metrics service loads)."""

    config: ExperimentConfig
    run_id: str
    records: list[m.RecordRow] = field(default_factory=list)
    ticks: list[m.TickRow] = field(default_factory=list)
    llm_calls: list[m.LlmCallRow] = field(default_factory=list)
    """Every call with its transcript: llm_calls.jsonl and llm_transcripts.jsonl, one line each."""
    evals: list[m.EvalRow] = field(default_factory=list)
    """evals.csv rows (evaluation episodes, issue #11 item 1); empty when eval_every = 0."""
    outcomes: list[RoundOutcome] = field(default_factory=list)
    board_views: list[dict[str, Any]] = field(default_factory=list)  # only with a lossy/late board
    tokens_spent: int = 0

    @property
    def transcripts(self) -> list[dict[str, Any]]:
        """The llm_transcripts.jsonl lines."""
        return [transcript_line(row) for row in self.llm_calls]

    def summary(self) -> dict[str, Any]:
        cfg = self.config
        order = [slot.robot_id for slot in cfg.robots]
        return summarize(self.outcomes, cfg.rounds, cfg.max_ticks, order)


ProgressFn = Callable[[int, Sequence[m.RoundSummaryMsg]], None]


def _boundary(
    writer: PolicyWriter, robots: Sequence[RobotAgent], requests: Sequence[LlmRequest], result: RunResult
) -> None:
    """Query the N dedicated LLMs concurrently; each reply is loaded only by its own robot."""
    plan = plan_boundary(result.config, result.tokens_spent, requests[0].policy_round)
    if plan.kind == "default":
        for robot in robots:
            robot.install_default()
        return
    if plan.kind == "keep":
        for robot in robots:
            robot.keep_policy()
        return
    # plan.refusal: the budget is spent, every robot of the boundary is refused (and falls back)
    responses = complete_all(writer, requests) if plan.refusal is None else [plan.refusal] * len(requests)
    calls = [install_reply(r, req, resp) for r, req, resp in zip(robots, requests, responses, strict=True)]
    result.tokens_spent += sum(call.tokens for call in calls)
    result.llm_calls.extend(call.row for call in calls)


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
            obs = rollout.observe(robot_id)
            choice = robot.act(obs)
            motion = action_motion(choice.action, robot.policy, obs.angle_error)  # the robot's side
            transition = rollout.step(robot_id, choice.action, motion)
            learned = robot.learn(transition)
            result.ticks.append(tick_row(result.run_id, transition, choice, learned))
            result.llm_calls.extend(robot.drain_tick_calls())
        rollout.advance_tick()
    return rollout


def run_experiment(
    cfg: ExperimentConfig, writer: PolicyWriter, run_id: str, progress: ProgressFn | None = None
) -> RunResult:
    """Algorithm 1: initialise, then K rounds of rollout, round processing and refinement."""
    check_eval_config(cfg)
    result = RunResult(cfg, run_id)
    robots = [RobotAgent(cfg, i, tick_writer=writer) for i in range(len(cfg.robots))]
    _boundary(writer, robots, [r.init_request() for r in robots], result)
    boards: dict[int, Board] = {}  # the true boards, kept for a delayed delivery
    for k in range(1, cfg.rounds + 1):
        rollout = run_rollout(cfg, robots, k, result)
        if evaluates_after(cfg, k):  # greedy episodes with theta^k, before round k closes
            result.evals.extend(run_eval_phase(cfg, run_id, robots, k))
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
            if board is not None and not cfg.board_delivery.perfect:  # issue #11: what each robot received
                boards[k] = board
                views = [received_board(boards, i, k, cfg.board_delivery, cfg.seed, cfg.max_ticks)[0]
                         for i in range(len(robots))]  # fmt: skip
                requests = [r.refine_request(view) for r, view in zip(robots, views, strict=True)]
            else:
                requests = [r.refine_request(board) for r in robots]
            _boundary(writer, robots, requests, result)
    if boards:
        ids = [slot.robot_id for slot in cfg.robots]
        result.board_views = board_view_rows(run_id, boards, len(robots), cfg.rounds, cfg.board_delivery,
                                             cfg.seed, cfg.max_ticks, ids)  # fmt: skip
    return result
