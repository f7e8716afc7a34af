"""Core objects <-> contract messages. Pure conversions; the round trips are exact.

Floats travel as JSON numbers with round-trip precision, so a distributed run rebuilds exactly
the objects (and prompts) an in-process run has.
"""

from __future__ import annotations

from contracts import messages as m
from shared.control.types import Choice
from shared.policy.schema import Action
from shared.robot.board import Board
from shared.world.geometry import Motion, Pose
from shared.world.rollout import Observation, Outcome, Transition


def observation_msg(obs: Observation) -> m.ObservationMsg:
    p = obs.pose
    return m.ObservationMsg(
        x=p.x, y=p.y, heading=p.heading, distance=obs.distance, angle_error=obs.angle_error
    )


def observation_of(msg: m.ObservationMsg, robot_id: str, round_index: int, tick: int) -> Observation:
    return Observation(
        robot_id, round_index, tick, Pose(msg.x, msg.y, msg.heading), msg.distance, msg.angle_error
    )


def transition_msg(t: Transition) -> m.TransitionMsg:
    return m.TransitionMsg(
        action=t.action.value,
        turn_deg=t.turn_deg,
        forward=t.forward,
        x_next=t.after.x,
        y_next=t.after.y,
        heading_next=t.after.heading,
        distance_next=t.distance_next,
        angle_error_next=t.angle_error_next,
        on_goal_next=t.on_goal_next,
        timeout_next=t.timeout_next,
    )


def transition_of(msg: m.TransitionMsg, before: Observation) -> Transition:
    return Transition(
        before=before,
        action=Action(msg.action),
        turn_deg=msg.turn_deg,
        forward=msg.forward,
        after=Pose(msg.x_next, msg.y_next, msg.heading_next),
        distance_next=msg.distance_next,
        angle_error_next=msg.angle_error_next,
        on_goal_next=msg.on_goal_next,
        timeout_next=msg.timeout_next,
    )


def action_msg(round_index: int, tick: int, decided: tuple[Choice, Motion] | None) -> m.ActionMsg:
    """The reply to a Step: the robot's choice and the motion it commands (None: an acknowledgement)."""
    if decided is None:
        return m.ActionMsg(round=round_index, tick=tick, action=None, turn_deg=None, forward=None)
    choice, motion = decided
    return m.ActionMsg(
        round=round_index,
        tick=tick,
        action=choice.action.value,
        turn_deg=motion.turn_deg,
        forward=motion.forward,
        llm_action=choice.llm_action.value,
        epsilon=choice.epsilon,
    )


def choice_of(msg: m.ActionMsg) -> Choice:
    if msg.action is None or msg.llm_action is None:
        raise ValueError(f"round {msg.round} tick {msg.tick}: an acknowledgement carries no action")
    return Choice(Action(msg.action), Action(msg.llm_action), msg.epsilon)


def motion_of(msg: m.ActionMsg | m.EvalAction) -> Motion:
    """The motion an action message commands (an acknowledgement commands none)."""
    if msg.turn_deg is None or msg.forward is None:
        raise ValueError(f"round {msg.round} tick {msg.tick}: an acknowledgement commands no motion")
    return Motion(msg.turn_deg, msg.forward)


def outcome_msg(o: Outcome) -> m.OutcomeMsg:
    p = o.final_pose
    return m.OutcomeMsg(
        robot_id=o.robot_id,
        success=o.success,
        finish_tick=o.finish_tick,
        final_x=p.x,
        final_y=p.y,
        final_heading=p.heading,
        final_distance=o.final_distance,
    )


def outcome_of(msg: m.OutcomeMsg) -> Outcome:
    pose = Pose(msg.final_x, msg.final_y, msg.final_heading)
    return Outcome(msg.robot_id, msg.success, msg.finish_tick, pose, msg.final_distance)


def board_msg(board: Board) -> m.BoardMsg:
    return m.BoardMsg(round=board.round, entries=list(board.entries), best_shared=board.best_shared)


def board_of(msg: m.BoardMsg) -> Board:
    return Board(msg.round, tuple(msg.entries), msg.best_shared)
