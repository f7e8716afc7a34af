"""The world's state and the small helpers every part of it uses.

`WorldState` holds the fields of `WorldService` (services/world/service.py), which adds, one
module each, the roster (`roster`), one tick's exchange (`ticks`) and one round's transaction
(`rounds`) on top of it.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from contracts import keys
from contracts import messages as m
from services.bus import Bus, Subscription
from services.run_dir import resolved_config_dict
from shared.config import ExperimentConfig
from shared.control.factory import calls_llm_per_tick
from shared.evaluation import check_eval_config
from shared.policy.schema import Action

Phase = Literal["waiting", "running", "done", "failed", "stopped"]


class RunFailed(RuntimeError):
    """The run cannot go on (a participant vanished and did not come back, or stopped answering)."""


class Unrecoverable(RunFailed):
    """A failure no restart of the world can mend (a robot with no usable checkpoint left, two
    conflicting authentic messages): the world process exits EXIT_FATAL (services/runtime.py),
    which the launcher never restarts, so the run stops at once with this message instead of every
    service failing five times (or a restarted world resuming as if nothing had happened)."""


class RunConflict(Unrecoverable):
    """Two conflicting authentic messages (two boards of one round): a protocol violation."""


class RollBack(RunFailed):
    """A robot came back restored to an older stage than the run is at (its newer checkpoints
    were unusable): the run goes back to the start of `round`, every robot restores its checkpoint
    of that point (they keep several) and the rounds from there are replayed exactly. A RunFailed,
    so it leaves the round's tasks like one; `WorldService.run` catches it first."""

    def __init__(self, joined: m.RobotJoined, round_index: int) -> None:
        super().__init__(f"{joined.robot_id} came back restored to {joined.stage} {joined.round}")
        self.joined, self.round = joined, round_index


MAX_ROLLBACKS = 16  # each one set aside a corrupt checkpoint: a bound, not a budget


def older_restore(joined: m.RobotJoined, needed: str) -> RunFailed:
    """What a robot that came back restored to before `needed` (e.g. "round 9's end") means: a
    RollBack to the start of the round after what it restored (policy k: round k; round k: round
    k+1), or, when it restored nothing at all, a RunFailed naming the checkpoints it found
    unusable (a fresh state replayed from round 1 would hide a lost volume)."""
    if joined.stage != "fresh":
        return RollBack(joined, joined.round if joined.stage == "policy" else joined.round + 1)
    if joined.unusable:
        return Unrecoverable(
            f"{joined.robot_id} has no usable checkpoint to resume from (needed: {needed}); set "
            f"aside as unusable: {', '.join(joined.unusable)} (see its log for why)"
        )
    return RunFailed(f"{joined.robot_id} came back restored to fresh 0, not to {needed} (are its "
                     "checkpoints on a volume that survives restarts?)")  # fmt: skip


@dataclass
class WorldTimeouts:
    join_s: float = 120.0  # robots, board and metrics to appear
    step_s: float = 60.0  # one tick's reply (re-sent every resend_s meanwhile)
    boundary_s: float = 1800.0  # one LLM boundary (real models can be slow)
    board_s: float = 60.0  # a round's board and commit after its end
    recover_s: float = 60.0  # a vanished participant to come back (restarted or reconnected)
    exports_s: float = 120.0  # metrics to write the exports after the last commit
    resend_s: float = 2.0  # re-send an unanswered Step
    retrigger_s: float = 5.0  # repeat a BoundaryStart while policies are missing
    claim_s: float = 30.0  # a granted slot whose robot shows no liveliness token by then is free again


@dataclass
class WorldState:
    """The world's fields (`WorldService` is the coordinator built on them)."""

    bus: Bus
    cfg: ExperimentConfig
    run_id: str
    timeouts: WorldTimeouts = field(default_factory=WorldTimeouts)
    progress_every_s: float = 0.1
    boundary_ms: list[float] = field(default_factory=list)
    config_doc: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.order = [slot.robot_id for slot in self.cfg.robots]
        check_eval_config(self.cfg)
        self._evals: m.EvalBatch | None = None  # the evaluation episodes of the round committing
        if calls_llm_per_tick(self.cfg):  # a Step's answer waits for an LLM call
            self.timeouts.step_s = max(self.timeouts.step_s, self.timeouts.boundary_s)
        if not self.config_doc:  # what robots, board and metrics resolve their configuration from
            self.config_doc = resolved_config_dict(self.cfg)
        self.claims: dict[str, int] = {}  # instance id -> slot
        self._claimed_at: dict[str, float] = {}
        self.instance_of: dict[str, str] = {}  # robot id -> the instance that holds its slot
        self._announced: set[str] = set()  # instances whose RobotJoined this world handled
        self.rejections = self.bus.stats.rejections
        self._hinted: tuple[object, float] = (None, -1e9)  # what the last hint was about, and when
        self.alive: set[str] = set()
        self.lost_since: dict[str, float] = {}
        self.running = False
        self._joined = asyncio.Event()
        self._inbox: dict[str, Subscription] = {}
        self._last_actions: dict[str, Action] = {}
        self._handled: set[tuple[str, str, str, int]] = set()
        self.tokens_spent = 0
        self.cost_nano = 0  # what the boundary calls cost, in whole nano-dollars (shared/prices.py)
        self.committed = 0
        self._boards_seen: dict[int, tuple[str, str]] = {}  # round -> (digest, sender) of its board
        self.epoch = int(time.time() * 1000)
        self.restore_point: tuple[Literal["policy", "round"], int] = ("policy", 1)
        self.stop_requested = ""
        self.replays = 0
        self.inline_samples = 0  # robots' samples handled on the network thread (ticks.py)
        self.worker_samples = 0  # and those that went to the lock-step's worker
        self.rollbacks = 0  # times the run went back to an earlier round (a robot's unusable checkpoints)
        self.rolled_back_at = -1  # the epoch of the last rollback: older announcements are stale
        self.replay_until = 0  # rounds 1..this were committed before a rollback: their boards are out
        self._missing: list[str] = []

    def _now(self) -> float:
        """The world's clock, the same on its loop and its lock-step worker thread (monotonic)."""
        return time.monotonic()

    def _restore_msg(self) -> m.Restore:
        stage, round_index = self.restore_point
        return m.Restore(stage=stage, round=round_index, epoch=self.epoch)

    def _reject(self, key: str, reason: str, detail: str) -> None:
        self.rejections.note(key, reason, f"world: {detail}")

    def _older(self, joined: m.RobotJoined, needed: str) -> RunFailed:
        return older_restore(joined, needed)

    def _check_back_at_start(
        self, joined: m.RobotJoined, k: int, failure: Callable[[str], Exception], during: str = ""
    ) -> None:
        """A robot that came back while round k (or its evaluation `during` it) ran has its round
        replayed only when it restored round k's start: an older stage rolls the run back
        (`_older`), anything else is `failure(message)`."""
        if m.stage_index(joined.stage, joined.round) < m.stage_index("policy", k):
            raise self._older(joined, f"the start of round {k}")
        if (joined.stage, joined.round) != ("policy", k):
            raise failure(f"{joined.robot_id} came back restored to {joined.stage} {joined.round}{during}, "
                          f"not to the start of round {k}")  # fmt: skip

    async def _status(self, phase: Phase, round_index: int = 0, message: str = "") -> None:
        status = m.RunStatus(phase=phase, round=round_index, message=message)
        await self.bus.publish(keys.world_status(self.run_id), status)
