"""The rows the browser's tables show: a robot (`RobotView`, the robots table and the arena) and
one robot's round (`Cell`, the rounds table)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal


@dataclass
class RobotView:
    robot_id: str
    slot: int
    model: str = ""
    start: tuple[float, float] = (0.0, 0.0)
    start_heading: float = 0.0
    x: float = 0.0
    y: float = 0.0
    heading: float | None = None
    heading_from: Literal["start", "motion", "exact", "world"] = "start"
    distance: float | None = None
    action: str | None = None
    done: bool = False
    policy: dict[str, Any] | None = None  # the values of policy `policy_values_round`, from the board
    policy_values_round: int = 0  # (PolicyReady announces a policy, its values stay with the robot)
    policy_round: int = 0
    source: str | None = None
    arm: str | None = None
    next_arm: str | None = None
    credit: float | None = None
    arm_round: int = 0
    last_call: dict[str, Any] | None = None
    tick_calls: int = 0
    cost_usd: float = 0.0  # what its LLM calls cost so far (llm.prices)
    advice: dict[str, Any] | None = None  # the latest installed advice (crossllm/advice.py)
    announced: dict[str, Any] | None = None  # the values of policy `announced_round`, from PolicyReady
    announced_round: int = 0
    pending: dict[str, Any] | None = None  # the LLM call in flight: round, stage, since_ms
    trail: list[tuple[float, float]] = field(default_factory=list)
    trail_gen: int = 0
    trail_round: int = 0
    trail_exact: bool = False

    def to_start(self) -> None:
        self.x, self.y = self.start
        self.heading, self.heading_from = self.start_heading, "start"
        self.distance, self.action, self.done = None, None, False

    def new_trail(self, round_index: int, points: list[tuple[float, float]], exact: bool = False) -> None:
        self.trail = points
        self.trail_gen += 1
        self.trail_round = round_index
        self.trail_exact = exact

    def public(self) -> dict[str, Any]:
        return {
            "id": self.robot_id, "slot": self.slot, "model": self.model, "start": list(self.start),
            "x": self.x, "y": self.y, "heading": self.heading, "heading_from": self.heading_from,
            "distance": self.distance, "action": self.action, "done": self.done, "policy": self.policy,
            "policy_values_round": self.policy_values_round, "policy_round": self.policy_round,
            "source": self.source, "arm": self.arm,
            "next_arm": self.next_arm, "credit": self.credit, "arm_round": self.arm_round,
            "last_call": self.last_call, "tick_calls": self.tick_calls, "pending": self.pending,
            "cost_usd": self.cost_usd, "advice": self.advice,
            "trail_round": self.trail_round, "trail_exact": self.trail_exact,
        }  # fmt: skip


@dataclass
class Cell:
    """One robot's round: its outcome and the UCB arm it ran under."""

    success: bool | None = None
    finish_tick: int | None = None
    arm: str | None = None
    next_arm: str | None = None
    credit: float | None = None

    def public(self) -> dict[str, Any]:
        return {"ok": self.success, "tick": self.finish_tick, "arm": self.arm, "next": self.next_arm,
                "credit": self.credit}  # fmt: skip
