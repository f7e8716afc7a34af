"""Greedy evaluation rollouts (issue #11 item 1): after every E-th round, `eval_episodes` episodes.

After round k with k % E == 0 (E = `eval_every`, 0 = off) every robot runs `eval_episodes`
evaluation episodes from its start, all robots together in the world like a round (lock-step,
the same tick accounting and T_max). An evaluation episode is a pure function of the robot's
state at the end of round k: epsilon = 0 (the greedy action argmax_a Q(s, a) + beta p_a, or the
regional rule for C3), no learning, no replay writes, no LLM call, the policy theta^k that ran
round k, and nothing of the robot's state changes. Its act path draws no random number at all
(the DQN's `select_action` always draws `rng.random()`, even at epsilon = 0, so evaluation never
calls it): records.csv and ticks.csv of a run with evaluation are byte-identical to the run
without. The one random draw an evaluation episode may need, the world's actuation noise on a
noisy platform, comes from its own stateless stream: the Rollout's `noise_tag` is
(NOISE_TAG_EVAL, episode), i.e. `default_rng([seed, slot, round, NOISE_TAG_EVAL, episode, tick])`,
never a training round's `[seed, slot, round, NOISE_TAG_TRAIN, tick]`; episodes differ only there.

[decision] The per-tick-LLM controller (`llm_tick`) has no greedy action without its LLM, and an
evaluation makes no LLM call: evaluation of that controller is refused with a ConfigError.
[decision] The evaluation rows of round k belong to round k's transaction: the world runs them
between the round's last tick and its RoundEnd, and metrics commits round k only once it holds
them. An interrupted evaluation phase is rerun from its first episode (it is deterministic).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from contracts import messages as m
from contracts.rows import columns
from shared.config import ConfigError, ExperimentConfig
from shared.control.controllers import DqnController, RuleController
from shared.control.encoding import encode_state, prior_one_hot
from shared.eval_schedule import EVAL_CONTROLLERS as EVAL_CONTROLLERS  # the schedule, re-exported
from shared.eval_schedule import check_eval_config as check_eval_config
from shared.eval_schedule import eval_rounds as eval_rounds
from shared.eval_schedule import evaluates_after as evaluates_after
from shared.metrics.summary import RoundOutcome
from shared.policy.schema import ACTIONS, Action, Policy, regional_action
from shared.robot.ucb import platform_lower_bound
from shared.world.geometry import action_motion
from shared.world.rollout import NOISE_TAG_EVAL, Observation, Outcome, Rollout

if TYPE_CHECKING:
    from shared.control.types import Controller
    from shared.robot.agent import RobotAgent

EVAL_COLUMNS = columns(m.EvalRow)
"""The columns of evals.csv: the fields of its row model."""


def greedy_action(controller: Controller, policy: Policy, obs: Observation) -> Action:
    """The controller's action at epsilon = 0, touching none of its state and drawing nothing.

    The DQN: argmax_a Q_online(s, a) + beta p_a with the state encoded as at selection (both
    distance entries d_t), ties to the lowest index (as `DqnAgent.select_action` without its
    epsilon draw). The rule controller: the policy's regional action."""
    d, e = obs.distance, obs.angle_error
    if isinstance(controller, RuleController):
        return regional_action(policy, d, e)
    if isinstance(controller, DqnController):
        agent = controller.agent
        q = agent.q_values(encode_state(controller.state_dim, policy, d, e, prev_distance=d))
        if agent.spec.beta != 0.0:
            q = q + agent.spec.beta * np.asarray(prior_one_hot(policy, d, e), dtype=q.dtype)
        return ACTIONS[int(np.argmax(q))]
    raise ConfigError(f"evaluation: controller {type(controller).__name__} has no greedy action")


def eval_rollout(cfg: ExperimentConfig, round_index: int, episode: int, starts: Sequence[Any]) -> Rollout:
    """The world of one evaluation episode after round `round_index`: every robot at its start.

    The one place an evaluation Rollout is built (in-process and by the world service): its
    actuation noise (a noisy platform only) is drawn from the evaluation stream of this episode."""
    return Rollout(
        world=cfg.world_spec,
        goal=cfg.goal,
        max_ticks=cfg.max_ticks,
        round=round_index,
        starts=list(starts),
        noise_tag=(NOISE_TAG_EVAL, episode),
    )


def eval_row(
    cfg: ExperimentConfig, run_id: str, slot: int, round_index: int, episode: int, outcome: Outcome
) -> m.EvalRow:
    """One row of evals.csv."""
    d0 = cfg.start_distance(cfg.robots[slot])
    platform = cfg.robots[slot].platform
    return m.EvalRow(
        run_id=run_id,
        config=cfg.config,
        seed=cfg.seed,
        robot_id=cfg.robots[slot].robot_id,
        after_round=round_index,
        episode=episode,
        success=outcome.success,
        finish_tick=outcome.finish_tick,
        start_distance=d0,
        lower_bound=platform_lower_bound(d0, platform.max_step if platform else None),
    )


def run_eval_phase(
    cfg: ExperimentConfig, run_id: str, robots: Sequence[RobotAgent], round_index: int
) -> list[m.EvalRow]:
    """In-process: every evaluation episode after round `round_index`, rows by episode then slot.

    The same loop as a round's (every active robot acts once per tick, then the tick advances),
    with the greedy action and nothing learned or recorded but the outcome."""
    rows: list[m.EvalRow] = []
    by_id = {r.robot_id: r for r in robots}
    for episode in range(1, cfg.eval_episodes + 1):
        rollout = eval_rollout(cfg, round_index, episode, [(r.robot_id, r.start) for r in robots])
        while not rollout.finished and rollout.ticks < cfg.max_ticks:
            for robot_id in rollout.active():
                if rollout.settle_if_on_goal(robot_id):
                    continue
                robot = by_id[robot_id]
                obs = rollout.observe(robot_id)
                action = greedy_action(robot.controller, robot.policy, obs)
                rollout.step(robot_id, action, action_motion(action, robot.policy, obs.angle_error))
            rollout.advance_tick()
        for slot, robot in enumerate(robots):
            outcome = rollout.outcome(robot.robot_id)
            if outcome is None:  # unreachable: the loop ends only when every robot is terminal
                raise RuntimeError(f"evaluation {round_index}/{episode}: {robot.robot_id} never ended")
            rows.append(eval_row(cfg, run_id, slot, round_index, episode, outcome))
    return rows


def eval_outcomes(rows: Sequence[Mapping[str, Any]]) -> list[RoundOutcome]:
    """evals.csv rows (dicts or csv text cells) as metric records: one per evaluation episode, its
    `round` the round it followed (SPEC section 7's definitions then apply over the episodes)."""

    def truth(value: Any) -> bool:
        return value is True or str(value).strip().lower() in ("1", "true")

    return [
        RoundOutcome(
            str(r["robot_id"]),
            int(r["after_round"]),
            truth(r["success"]),
            int(r["finish_tick"]),
            int(r["lower_bound"]),
        )
        for r in rows
    ]
