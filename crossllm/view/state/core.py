"""The state's fields and the bookkeeping every message handler shares: versions and sections, a
new run, re-sent rows, which robot and round a message may be about, phases and pending calls."""

from __future__ import annotations

from collections import OrderedDict, deque
from typing import Any

from contracts import keys
from crossllm.view.state.bounds import (
    LATENCIES,
    MAX_ROBOTS,
    MAX_ROUND_INDEX,
    MAX_ROUNDS,
    RECENT_CALLS,
    SECTIONS,
    SEEN_ROWS,
    TERMINAL,
    Phase,
    Reject,
    text,
)
from crossllm.view.state.tables import Cell, RobotView
from shared.config import ExperimentConfig


def _local_reject() -> tuple[Reject, dict[str, int]]:
    counts: dict[str, int] = {}

    def reject(key: str, reason: str, detail: str) -> None:
        counts[reason] = counts.get(reason, 0) + 1

    return reject, counts


class StateCore:
    """What `ViewState` holds, and the helpers its handlers (world, robots, board) share."""

    def __init__(self, run_id: str, reject: Reject | None = None) -> None:
        self.run_id = keys.check_chunk(run_id, "run id")
        self.reject: Reject
        if reject is None:
            self.reject, self.local_rejections = _local_reject()
        else:
            self.reject, self.local_rejections = reject, {}
        self.version = 0
        self.versions = dict.fromkeys(SECTIONS, 0)
        self.generation = 0
        self.runs = 0  # runs seen under this run id
        self.messages = 0
        self.link = "connecting"
        self.link_detail = ""
        self.rejected: dict[str, Any] = {"total": 0, "by_reason": {}, "overflow": 0}
        self.services: dict[str, int] = {}  # rejections each service reported
        self.presence: set[str] = set()
        self._fresh()

    # -- bookkeeping --------------------------------------------------------------------------------
    def _fresh(self) -> None:
        """Forget the run (a new run under the same id starts)."""
        self.cfg: ExperimentConfig | None = None
        self.config_doc: dict[str, Any] | None = None
        self.config_kept = False  # cfg is the last run's, kept by new_run until the world's reply
        self.epoch: int | None = None
        self.phase: Phase = "idle"
        self.world_phase = ""
        self.message = ""
        self.round = 0
        self.tick = 0
        self.ended: set[int] = set()  # rounds whose RoundEnd was seen
        self.committed = 0
        self.exports: dict[str, Any] | None = None
        self.robots: dict[str, RobotView] = {}
        self.rounds: dict[int, dict[str, Cell]] = {}
        self.recent: deque[dict[str, Any]] = deque(maxlen=RECENT_CALLS)
        self.latencies: deque[float] = deque(maxlen=LATENCIES)
        self.calls = 0
        self.fallbacks = 0
        self.tick_calls = 0
        self.cost_usd = 0.0
        self.seen_rows: OrderedDict[tuple[str, ...], None] = OrderedDict()
        self.history_loaded = False
        self.want_config = True
        self.started_ms: float | None = None
        self.updated_ms: float | None = None

    def _touch(self, *sections: str) -> None:
        self.version += 1
        for section in sections:
            self.versions[section] = self.version

    def new_run(self, now: float, keep_config: bool = False) -> None:
        """A new run under this run id: everything of the last one is forgotten (with
        `keep_config` the roster stays, every robot back at its start, until the world says more)."""
        cfg, doc, robots = self.cfg, self.config_doc, self.robots
        self._fresh()
        if keep_config and cfg is not None:
            self.cfg, self.config_doc, self.config_kept = cfg, doc, True
            for robot in robots.values():
                fresh = RobotView(robot.robot_id, robot.slot, robot.model, robot.start, robot.start_heading)
                fresh.to_start()
                fresh.new_trail(0, [fresh.start])
                fresh.trail_gen = robot.trail_gen + 1
                self.robots[robot.robot_id] = fresh
        self.generation += 1
        self.runs += 1
        self.started_ms = now * 1000
        self._touch(*SECTIONS)

    def _seen(self, *ident: str) -> bool:
        """True when this row id was seen already (rows are re-sent until metrics acknowledges)."""
        if ident in self.seen_rows:
            return True
        self.seen_rows[ident] = None
        if len(self.seen_rows) > SEEN_ROWS:
            self.seen_rows.popitem(last=False)
        return False

    @property
    def terminal(self) -> bool:
        return self.phase in TERMINAL

    def _arrived(self, now: float) -> None:
        self.messages += 1
        if self.started_ms is None:
            self.started_ms = now * 1000
            self.runs = max(self.runs, 1)
        self.updated_ms = now * 1000

    def _robot(self, key: str, robot_id: str, what: str) -> RobotView | None:
        """The robot a message is about: in the roster (or, before it is known, one of at most
        MAX_ROBOTS); otherwise counted as `unknown_robot` and None."""
        robot = self.robots.get(robot_id)
        if robot is not None:
            return robot
        if self.cfg is not None or len(self.robots) >= MAX_ROBOTS or not keys.ID_CHUNK.fullmatch(robot_id):
            self.reject(key, "unknown_robot", f"view: {what} of {text(robot_id, 64)}")
            return None
        robot = self.robots[robot_id] = RobotView(robot_id, len(self.robots))
        self._touch("robots")
        return robot

    def _own(self, key: str, robot_id: str, what: str) -> RobotView | None:
        """The robot of a per-robot key whose payload names the same robot (else `wrong_sender`)."""
        try:
            keyed = keys.robot_of(key)
        except ValueError:
            keyed = robot_id
        if keyed != robot_id:
            self.reject(
                key, "wrong_sender", f"view: {what} of {text(robot_id, 64)} on {text(keyed, 64)}'s key"
            )
            return None
        return self._robot(key, robot_id, what)

    def _round_ok(self, key: str, round_index: int, what: str) -> bool:
        limit = self.cfg.rounds if self.cfg is not None else MAX_ROUND_INDEX
        if 1 <= round_index <= limit:
            return True
        self.reject(
            key, "future" if round_index > limit else "invalid", f"view: {what} of round {round_index}"
        )
        return False

    def _cells(self, round_index: int) -> dict[str, Cell]:
        cells = self.rounds.get(round_index)
        if cells is None:
            cells = self.rounds[round_index] = {}
            while len(self.rounds) > MAX_ROUNDS:
                del self.rounds[min(self.rounds)]
        return cells

    def _set_phase(self, phase: Phase) -> None:
        if self.phase != phase:
            self.phase = phase
            self._touch("run")

    def _start_calls(self, policy_round: int, stage: str, now: float) -> None:
        """The LLM calls writing policy `policy_round` start (one per robot that lacks it)."""
        if self.cfg is not None and self.cfg.llm.backend == "none":
            return
        for robot in self.robots.values():
            if robot.policy_round < policy_round and (
                robot.pending is None or robot.pending["round"] != policy_round
            ):
                robot.pending = {"round": policy_round, "stage": stage, "since_ms": now * 1000}
        self._touch("robots", "llm")

    def _arms(
        self, key: str, k: int, robot_id: str, arm: str | None, nxt: str | None, credit: float | None
    ) -> None:
        cell = self._cells(k).setdefault(robot_id, Cell())
        cell.arm, cell.next_arm, cell.credit = arm, nxt, credit
        robot = self.robots.get(robot_id)
        if robot is not None and k >= robot.arm_round:
            robot.arm, robot.next_arm, robot.credit, robot.arm_round = arm, nxt, credit, k
