"""The robot's fields and the helper every part of it uses.

`RobotState` holds the fields of `RobotService` (services/robot/service.py), which adds, one
module each, checkpoints and the restore point (`recovery`), the lock-step ticks (`ticks`) and
the round boundaries (`boundary`) on top of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from contracts import messages as m
from services.bus import Bus, Subscription
from services.bus.core import Closeable
from services.checkpoint import Saved
from services.llm_writers import AsyncWriter
from services.robot.outbox import Outbox
from shared.config import ExperimentConfig
from shared.control.types import Choice
from shared.llm.writers import PolicyWriter
from shared.robot.agent import RobotAgent
from shared.world.rollout import Observation

RESEND_S = 2.0  # a row metrics has not acknowledged after this long is sent again


@dataclass
class RobotState:
    """The robot's fields (`RobotService` is the state machine built on them)."""

    bus: Bus
    run_id: str
    cfg: ExperimentConfig
    slot: int
    writer: AsyncWriter
    checkpoint_dir: Path | None = None
    tick_writer: PolicyWriter | None = None
    instance_id: str = "robot"
    resend_s: float = RESEND_S
    token: Closeable | None = None  # its liveliness token, when the process declared it (at the claim)
    rides: bool = False  # the loop may park while a round's Steps are handled inline (ticks.py `_ride`)
    agent: RobotAgent = field(init=False)
    installed: int = 0
    ended: int = 0
    tokens_spent: int = 0
    cost_spent_usd: float = 0.0
    ready: m.PolicyReady | None = None
    outbox: Outbox = field(default_factory=Outbox)
    _board: m.BoardMsg | None = None
    _rows: list[m.TickRow] = field(default_factory=list)
    _last: tuple[Observation, Choice] | None = None
    _begun: int = 0  # the round whose tick loop has begun here
    _expected_tick: int = 0
    _rolled: int = 0  # the round whose terminal transition arrived
    _replay: int = 0  # a round this robot lost mid-way (restored before it): the world replays it
    _answered: tuple[int, int, m.ActionMsg] | None = None
    _inbox: Subscription | None = None  # the world's messages to this robot (service.py `run`)
    _base: Saved | None = None  # the last round checkpoint written (recovery.py `_checkpoint`)
    rode: tuple[int, int] = (0, 0)  # (rides, Steps handled on the network thread in them)
    _tick_calls: int = 0
    _epoch: int = -1
    _announced_at: float = 0.0
    _verified_at: float = -1e9
    _redelivered_at: float = -1e9
    stage: tuple[m.Stage, int] = ("fresh", 0)

    def __post_init__(self) -> None:
        self.agent = RobotAgent(self.cfg, self.slot, tick_writer=self.tick_writer)
        self.robot_id = self.agent.robot_id
        self.rejections = self.bus.stats.rejections

    def _reject(self, key: str, reason: str, detail: str) -> None:
        """A message that does not fit this robot's protocol state: ignored, counted, no side effect."""
        self.rejections.note(key, reason, f"{self.robot_id}: {detail}")
