"""What the live view knows about one run: the bus's messages folded into a bounded state.

Pure: no asyncio, no Zenoh, no HTTP. The bridge hands every validated message (the models of
`contracts/messages.py`, decoded by the bus) to `ViewState.apply`; every browser holds a `Cursor`
whose `diff` is what that browser has not seen yet. A browser's memory on the server is its cursor
(section versions and, per robot, how much of the trail it has), never a queue of messages: a slow
browser gets the newest state when it reads again, every update in between coalesced.

Everything is bounded: robots (the roster, at most MAX_ROBOTS), rounds (MAX_ROUNDS, oldest dropped),
trail points per robot (TRAIL_POINTS, decimated), recent LLM calls, remembered row ids, services and
presence entries, and every text field (TEXT_CAP). A message that does not fit the run (a robot not
in the roster, a payload robot id that is not its key's, a round past K) is counted through
`reject` and changes nothing.

Phases shown: `idle` (nothing seen yet), `joining` (the world waits for its participants),
`boundary` (the LLM calls writing the next policies), `running` (a round's ticks), `committing`
(a round is over, metrics stores it), `finishing` (every round over, exports being written),
`done`, `failed`, `stopped`.
"""

from __future__ import annotations

import math
import statistics
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

from contracts import keys
from contracts import messages as m
from shared.config import ConfigError, ExperimentConfig, resolve_config
from shared.robot.agent import start_pose

MAX_ROBOTS = 64  # as `crossllm run --robots`
MAX_ROUNDS = 2000  # rounds kept for the table and the chart (the oldest go first)
MAX_ROUND_INDEX = 1_000_000  # before the configuration is known: anything past it is not a round
TRAIL_POINTS = 1200  # per robot and round; past it every other point is dropped
RECENT_CALLS = 40
SEEN_ROWS = 20_000  # row ids remembered to count a re-sent row once
MAX_SERVICES = 64
MAX_PRESENCE = 256
TEXT_CAP = 240
LATENCIES = 2000  # latencies kept for the median
SECTIONS = ("run", "robots", "rounds", "llm")

Phase = Literal[
    "idle", "joining", "boundary", "running", "committing", "finishing", "done", "failed", "stopped"
]
TERMINAL = ("done", "failed", "stopped")
Reject = Callable[[str, str, str], None]


def text(value: object, cap: int = TEXT_CAP) -> str:
    """Remote text made safe to show: printable characters only, at most `cap` of them."""
    s = "".join(c if c.isprintable() else "?" for c in str(value)[: cap + 1])
    return s if len(s) <= cap else f"{s[: cap - 1]}…"


def heading_of(world_size: float, torus: bool, x0: float, y0: float, x1: float, y1: float) -> float | None:
    """The heading (0 = north, clockwise, degrees) of a move from (x0, y0) to (x1, y1); None when
    it did not move. On a torus a move across the edge is the short way round."""
    dx, dy = x1 - x0, y1 - y0
    if torus:
        dx = (dx + world_size / 2) % world_size - world_size / 2
        dy = (dy + world_size / 2) % world_size - world_size / 2
    if abs(dx) < 1e-9 and abs(dy) < 1e-9:
        return None
    return math.degrees(math.atan2(dx, dy)) % 360.0


def decimate(points: list[tuple[float, float]], limit: int) -> list[tuple[float, float]]:
    """At most `limit` points of a path, evenly spread, first and last kept."""
    if len(points) <= limit:
        return points
    step = (len(points) - 1) / (limit - 1)
    return [points[round(i * step)] for i in range(limit)]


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


def _local_reject() -> tuple[Reject, dict[str, int]]:
    counts: dict[str, int] = {}

    def reject(key: str, reason: str, detail: str) -> None:
        counts[reason] = counts.get(reason, 0) + 1

    return reject, counts


class ViewState:
    """The run as the view shows it. `version` grows with every change; `versions[section]` is
    the version that last changed the section; `generation` grows when a new run starts."""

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
            self.cfg, self.config_doc = cfg, doc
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

    # -- the world's configuration ------------------------------------------------------------------
    def on_config(self, key: str, reply: m.ConfigReply, now: float) -> None:
        """The world's answer to a ConfigQuery: the roster, the world, K and T_max, and its
        restore point. A new epoch whose restore point is the run's start means a new run (or a
        world restarted before round 1 committed: that round is run again anyway); a new epoch
        restoring policy c+1 is a restarted or resumed world: rounds past c will be run again."""
        if reply.run_id != self.run_id:
            self.reject(key, "wrong_sender", f"view: configuration of run {text(reply.run_id, 64)}")
            return
        try:
            cfg = resolve_config(file_values=reply.config, where="world configuration")
        except (ConfigError, ValueError) as exc:
            self.reject(key, "invalid", f"view: {text(exc, 300)}")
            return
        if len(cfg.robots) > MAX_ROBOTS:
            self.reject(key, "invalid", f"view: a roster of {len(cfg.robots)} robots")
            return
        self._arrived(now)
        restore = reply.restore
        fresh_start = restore is None or (restore.stage == "policy" and restore.round == 1)
        changed_config = self.config_doc is not None and self.config_doc != reply.config
        new_epoch = restore is not None and self.epoch is not None and restore.epoch != self.epoch
        has_data = bool(self.rounds) or any(r.policy_round for r in self.robots.values())
        if changed_config or (new_epoch and fresh_start and has_data):
            self.new_run(now)
        elif new_epoch and restore is not None:  # the same run, its world restarted (or resumed)
            last_kept = restore.round - 1 if restore.stage == "policy" else restore.round
            for k in [k for k in self.rounds if k > last_kept]:
                del self.rounds[k]
            self.ended = {k for k in self.ended if k <= last_kept}
            if self.terminal:
                self._set_phase("joining")
            self._touch("rounds", "run")
        self.want_config = False
        if restore is not None:
            self.epoch = restore.epoch
        if self.cfg is not None and self.config_doc == reply.config:
            return
        self.cfg, self.config_doc = cfg, reply.config
        old = self.robots
        self.robots = {}
        for slot_index, slot in enumerate(cfg.robots):
            pose = start_pose(cfg, slot)
            robot = old.get(slot.robot_id) or RobotView(slot.robot_id, slot_index)
            robot.slot, robot.model = slot_index, text(slot.model, 80)
            robot.start, robot.start_heading = (pose.x, pose.y), pose.heading
            if slot.robot_id not in old:
                robot.to_start()
                robot.new_trail(0, [robot.start])
            self.robots[slot.robot_id] = robot
        for gone in set(old) - set(self.robots):
            self.reject(key, "unknown_robot", f"view: {text(gone, 64)} is not in the world's roster")
        for cells in self.rounds.values():
            for rid in [rid for rid in cells if rid not in self.robots]:
                del cells[rid]
        self._touch(*SECTIONS)

    # -- the world ----------------------------------------------------------------------------------
    def on_status(self, key: str, msg: m.RunStatus, now: float) -> None:
        self._arrived(now)
        self.world_phase, self.message = msg.phase, text(msg.message)
        if msg.phase == "waiting":
            # after an end: a new run under this id, or this one resumed (the configuration says which)
            if self.terminal or self.phase in ("idle", "joining"):
                self._set_phase("joining")
            self.want_config = True
        elif msg.phase == "running":
            if msg.message.startswith("boundary"):  # the world collects the policies of round+1
                p = msg.round + 1
                if p == 1 and (self.rounds or self.round > 1):
                    self.new_run(now, keep_config=True)  # round 1's boundary again: a new run
                    self.world_phase, self.message = msg.phase, text(msg.message)
                    self.want_config = True
                self._set_phase("boundary")
                self.round = max(self.round, msg.round)
                self._start_calls(p, "init" if p == 1 else "refine", now)
            elif self._round_ok(key, msg.round, "RunStatus"):
                self._begin_round(msg.round)
                self._set_phase("running")
        else:
            if msg.phase == "done" and self.cfg is not None:
                self.round = max(self.round, msg.round)
            self._set_phase(msg.phase)
            for robot in self.robots.values():
                robot.pending = None
            self._touch("robots", "llm")
        self._touch("run")

    def _begin_round(self, k: int) -> None:
        """Round k's ticks start (or its first progress arrived): trails start at the starts."""
        if k <= self.round and (k != self.round or self.phase == "running" or k in self.ended):
            return
        self.round, self.tick = k, 0
        for robot in self.robots.values():
            robot.to_start()
            robot.new_trail(k, [robot.start])
            robot.pending = None
        self._touch("run", "robots", "llm")

    def on_boundary(self, key: str, msg: m.BoundaryStart, now: float) -> None:
        if not self._round_ok(key, msg.policy_round, "BoundaryStart"):
            return
        self._arrived(now)
        p = msg.policy_round
        if p == 1 and (self.rounds or self.round > 1):
            self.new_run(now, keep_config=True)
            self.want_config = True
        if self.round >= p and self.phase == "running":
            return  # a repeat after its round started
        self._set_phase("boundary")
        self._start_calls(p, msg.stage, now)

    def on_progress(self, key: str, msg: m.TickProgress, now: float) -> None:
        if not self._round_ok(key, msg.round, "TickProgress"):
            return
        if self.cfg is not None and not 0 <= msg.tick <= self.cfg.max_ticks:
            self.reject(key, "invalid", f"view: TickProgress at tick {msg.tick}")
            return
        if msg.round < self.round or (msg.round == self.round and msg.tick < self.tick):
            return  # droppable telemetry, overtaken by a newer snapshot
        self._arrived(now)
        if msg.round > self.round or (self.phase != "running" and msg.round not in self.ended):
            self._begin_round(msg.round)
            if not self.terminal:
                self._set_phase("running")
        self.tick = msg.tick
        world = self.cfg.world_spec if self.cfg is not None else None
        for r in msg.robots[:MAX_ROBOTS]:
            robot = self._robot(key, r.robot_id, "TickProgress")
            if robot is None:
                continue
            exact = getattr(r, "heading", None)  # published by worlds that send it (see the report)
            if isinstance(exact, float | int):
                robot.heading, robot.heading_from = float(exact) % 360.0, "world"
            else:
                moved = heading_of(world.size if world else 101.0, bool(world and world.topology == "torus"),
                                   robot.x, robot.y, r.x, r.y)  # fmt: skip
                if moved is not None:
                    robot.heading, robot.heading_from = moved, "motion"
            robot.x, robot.y, robot.distance = r.x, r.y, r.distance
            robot.action, robot.done = r.action, r.done
            if robot.trail_round != msg.round:
                robot.new_trail(msg.round, [robot.start])
            if not robot.trail or robot.trail[-1] != (r.x, r.y):
                robot.trail.append((r.x, r.y))
                if len(robot.trail) > TRAIL_POINTS:
                    robot.new_trail(msg.round, robot.trail[::2], robot.trail_exact)
        self._touch("run", "robots")

    def on_round_end(self, key: str, msg: m.RoundEnd, now: float) -> None:
        if not self._round_ok(key, msg.round, "RoundEnd"):
            return
        self._arrived(now)
        k = msg.round
        cells = self._cells(k)
        for o in msg.outcomes[:MAX_ROBOTS]:
            robot = self._robot(key, o.robot_id, "RoundEnd")
            if robot is None:
                continue
            cell = cells.setdefault(o.robot_id, Cell())
            cell.success, cell.finish_tick = o.success, o.finish_tick
            if k >= self.round:
                robot.x, robot.y, robot.distance, robot.done = o.final_x, o.final_y, o.final_distance, True
                robot.heading, robot.heading_from = o.final_heading % 360.0, "exact"
                if robot.trail_round == k and robot.trail and robot.trail[-1] != (o.final_x, o.final_y):
                    robot.trail.append((o.final_x, o.final_y))
        self.ended.add(k)
        if k >= self.round and not self.terminal:
            self.round = k
            self.tick = max(self.tick, max((o.finish_tick for o in msg.outcomes), default=self.tick))
            last = self.cfg is not None and k >= self.cfg.rounds
            self._set_phase("finishing" if last else "committing")
        self._touch("run", "robots", "rounds")

    # -- robots -------------------------------------------------------------------------------------
    def on_policy(self, key: str, msg: m.PolicyReady, now: float) -> None:
        robot = self._own(key, msg.robot_id, "PolicyReady")
        if robot is None or not self._round_ok(key, msg.round, "PolicyReady"):
            return
        self._arrived(now)
        if msg.round < robot.policy_round:
            return
        robot.policy_round, robot.source = msg.round, msg.source
        if robot.pending is not None and robot.pending["round"] <= msg.round:
            if robot.last_call is None or robot.last_call.get("round") != msg.round:
                elapsed = max(0.0, now * 1000 - robot.pending["since_ms"])  # no LlmCallRow (yet)
                robot.last_call = {"round": msg.round, "stage": robot.pending["stage"],
                                   "latency_ms": elapsed, "measured": "view", "parsed": None,
                                   "fallback": None, "error": None}  # fmt: skip
            robot.pending = None
        self._touch("robots", "llm")

    def on_llm_call(self, key: str, msg: m.LlmCallRow, now: float) -> None:
        robot = self._own(key, msg.robot_id, "LlmCallRow")
        if robot is None or not self._round_ok(key, msg.round, "LlmCallRow"):
            return
        self._arrived(now)
        if self._seen("llm", msg.robot_id, str(msg.round), msg.stage, str(msg.tick)):
            return
        call = {
            "robot": msg.robot_id, "round": msg.round, "stage": msg.stage, "tick": msg.tick,
            "latency_ms": msg.latency_ms, "parsed": msg.parsed, "fallback": msg.fallback,
            "error": text(msg.error, 160) if msg.error else None, "retries": msg.retries,
            "http_status": msg.http_status, "measured": "robot",
            "tokens": (msg.prompt_tokens or 0) + (msg.completion_tokens or 0),
        }  # fmt: skip
        self.calls += 1
        self.latencies.append(msg.latency_ms)
        if msg.fallback != "none":
            self.fallbacks += 1
        if msg.stage == "tick":
            self.tick_calls += 1
            robot.tick_calls += 1
        else:
            self.recent.append(call)
            robot.last_call = call
            if robot.pending is not None and robot.pending["round"] <= msg.round:
                robot.pending = None
        self._touch("robots", "llm")

    def _arms(
        self, key: str, k: int, robot_id: str, arm: str | None, nxt: str | None, credit: float | None
    ) -> None:
        cell = self._cells(k).setdefault(robot_id, Cell())
        cell.arm, cell.next_arm, cell.credit = arm, nxt, credit
        robot = self.robots.get(robot_id)
        if robot is not None and k >= robot.arm_round:
            robot.arm, robot.next_arm, robot.credit, robot.arm_round = arm, nxt, credit, k

    def on_record(self, key: str, msg: m.RecordRow, now: float) -> None:
        robot = self._own(key, msg.robot_id, "RecordRow")
        if robot is None or not self._round_ok(key, msg.round, "RecordRow"):
            return
        self._arrived(now)
        if self._seen("record", msg.robot_id, str(msg.round)):
            return
        cell = self._cells(msg.round).setdefault(msg.robot_id, Cell())
        if cell.finish_tick is None:
            cell.success, cell.finish_tick = msg.success, msg.finish_tick
        self._arms(key, msg.round, msg.robot_id, msg.ucb_arm, msg.next_arm, msg.ucb_credit)
        self._touch("robots", "rounds")

    def on_ticks(self, key: str, msg: m.TickBatch, now: float) -> None:
        """A robot's executed actions of a round: the exact trail and final heading."""
        robot = self._own(key, msg.robot_id, "TickBatch")
        if robot is None or not self._round_ok(key, msg.round, "TickBatch") or not msg.rows:
            return
        self._arrived(now)
        if msg.round != self.round or (robot.trail_exact and robot.trail_round == msg.round):
            return  # an older round's (or a re-sent) batch: the trail shown is the current round's
        rows = msg.rows
        points = [(rows[0].x, rows[0].y), *((r.x_next, r.y_next) for r in rows)]
        robot.new_trail(msg.round, decimate(points, TRAIL_POINTS), exact=True)
        last = rows[-1]
        robot.x, robot.y = last.x_next, last.y_next
        robot.heading, robot.heading_from = last.heading_next % 360.0, "exact"
        self._touch("robots")

    # -- board and metrics --------------------------------------------------------------------------
    def on_board(self, key: str, msg: m.BoardMsg, now: float, live: bool = True) -> None:
        """B^k: every robot's round k (outcome and arms); live, it starts the refinement calls."""
        if not self._round_ok(key, msg.round, "BoardMsg"):
            return
        self._arrived(now)
        for e in msg.entries[:MAX_ROBOTS]:
            robot = self._robot(key, e.robot_id, "BoardMsg")
            if robot is None:
                continue
            cell = self._cells(msg.round).setdefault(e.robot_id, Cell())
            if cell.finish_tick is None:
                cell.success, cell.finish_tick = e.success, e.finish_tick
            self._arms(key, msg.round, e.robot_id, e.current_arm, e.next_arm, e.ucb_credit)
            if msg.round >= robot.policy_values_round:  # the policy that ran in round msg.round
                robot.policy = e.policy.model_dump(exclude={"schema_version"})
                robot.policy_values_round = msg.round
            if not live:
                self.ended.add(msg.round)
        last = self.cfg is not None and msg.round >= self.cfg.rounds
        if live and not last and msg.round >= self.round and not self.terminal:
            self._set_phase("boundary")
            self._start_calls(msg.round + 1, "refine", now)
        if not live and msg.round > self.round and not self.terminal:
            self.round = msg.round
        self._touch("run", "robots", "rounds")

    def on_history(self, key: str, boards: Iterable[m.BoardMsg], now: float) -> None:
        for board in boards:
            self.on_board(key, board, now, live=False)
        self.history_loaded = True

    def on_summaries(self, key: str, msg: m.SummariesReply, now: float) -> None:
        """metrics' stored round summaries (when the board is gone): outcomes and arms."""
        for s in msg.summaries[: MAX_ROBOTS * MAX_ROUNDS]:
            if self._robot(key, s.robot_id, "RoundSummaryMsg") is None or not self._round_ok(
                key, s.round, "summary"
            ):
                continue
            cell = self._cells(s.round).setdefault(s.robot_id, Cell())
            if cell.finish_tick is None:
                cell.success, cell.finish_tick = s.success, s.finish_tick
            self._arms(key, s.round, s.robot_id, s.current_arm, s.next_arm, s.ucb_credit)
        self.history_loaded = True
        self._touch("robots", "rounds")

    def on_committed(self, key: str, msg: m.RoundCommitted, now: float) -> None:
        self._arrived(now)
        if msg.round > self.committed and self._round_ok(key, msg.round, "RoundCommitted"):
            self.committed = msg.round
            self._touch("run")

    def on_metrics_state(self, key: str, msg: m.MetricsState, now: float) -> None:
        if msg.run_id != self.run_id:
            self.reject(key, "wrong_sender", f"view: metrics state of run {text(msg.run_id, 64)}")
            return
        if msg.committed != self.committed:
            self.committed = msg.committed
            self._touch("run")

    def on_exports(self, key: str, msg: m.ExportsWritten, now: float) -> None:
        self._arrived(now)
        s = msg.summary
        picked = {name: s.get(name) for name in ("successes", "records", "median", "mean", "p90", "sr")}
        self.exports = {
            "out_dir": text(msg.out_dir, 200), "records": msg.records, "ticks": msg.ticks,
            "llm_calls": msg.llm_calls,
            "summary": {k: v for k, v in picked.items()
                        if isinstance(v, int | float) and not isinstance(v, bool)},
        }  # fmt: skip
        if not self.terminal:
            self._set_phase("finishing")
        self._touch("run")

    def on_rejections(self, key: str, msg: m.RejectionReport, now: float) -> None:
        name = text(msg.service, 64)
        room = name in self.services or len(self.services) < MAX_SERVICES
        if room and self.services.get(name) != msg.total:
            self.services[name] = msg.total
            self._touch("run")

    def on_presence(self, key: str, alive: bool) -> None:
        try:
            who = keys.alive_of(key).who
        except ValueError:
            return
        if alive and len(self.presence) < MAX_PRESENCE:
            self.presence.add(who)
        elif not alive:
            self.presence.discard(who)
        self._touch("run")

    def set_link(self, link: str, detail: str = "") -> None:
        self.link, self.link_detail = link, text(detail, 300)
        self._touch("run")

    def set_rejected(self, total: int, by_reason: dict[str, int], overflow: int) -> None:
        """The bus's counts (edge and protocol rejections, queue overflows), when they changed."""
        snapshot = {"total": total, "by_reason": dict(sorted(by_reason.items())), "overflow": overflow}
        if snapshot != self.rejected:
            self.rejected = snapshot
            self._touch("run")

    # -- what browsers get --------------------------------------------------------------------------
    def section(self, name: str) -> Any:
        if name == "run":
            return self._run_json()
        if name == "robots":
            return [r.public() for r in sorted(self.robots.values(), key=lambda r: r.slot)]
        if name == "rounds":
            return [
                {"round": k, "cells": {rid: c.public() for rid, c in cells.items()}}
                for k, cells in sorted(self.rounds.items())
            ]
        if name == "llm":
            inflight = [{"robot": r.robot_id, **r.pending} for r in self.robots.values() if r.pending]
            lat = list(self.latencies)
            return {
                "inflight": inflight, "recent": list(self.recent)[::-1], "calls": self.calls,
                "fallbacks": self.fallbacks, "tick_calls": self.tick_calls,
                "latency_p50": statistics.median(lat) if lat else None,
                "latency_max": max(lat) if lat else None,
            }  # fmt: skip
        raise KeyError(name)

    def _run_json(self) -> dict[str, Any]:
        cfg = self.cfg
        config = None
        if cfg is not None:
            spec = cfg.world_spec
            config = {
                "config": text(cfg.config, 80), "seed": cfg.seed, "rounds": cfg.rounds,
                "max_ticks": cfg.max_ticks, "goal": list(cfg.goal),
                "world": {"min": spec.min_pcor, "max": spec.max_pcor, "topology": spec.topology,
                          # issue #11: drawn by the page; absent for the paper's open world
                          **({"obstacles": [[b.x0, b.y0, b.x1, b.y1] for b in spec.obstacles]}
                             if spec.obstacles else {})},
                "controller": cfg.controller, "board": cfg.board, "ucb": cfg.ucb, "llm": cfg.llm.backend,
            }  # fmt: skip
        return {
            "run_id": self.run_id, "phase": self.phase, "world_phase": self.world_phase,
            "message": self.message, "round": self.round, "tick": self.tick,
            "last_ended": max(self.ended, default=0), "committed": self.committed,
            "config": config, "exports": self.exports, "runs": self.runs, "generation": self.generation,
            "messages": self.messages, "link": self.link, "link_detail": self.link_detail,
            "rejected": self.rejected, "services": dict(sorted(self.services.items())),
            "presence": sorted(self.presence), "started_ms": self.started_ms, "updated_ms": self.updated_ms,
        }  # fmt: skip

    def snapshot(self) -> dict[str, Any]:
        """Everything (what `/state` returns and a new browser's first message holds)."""
        return Cursor().diff(self, 0.0) or {}

    def health(self) -> dict[str, Any]:
        return {
            "status": "ok", "run_id": self.run_id, "phase": self.phase, "round": self.round,
            "tick": self.tick, "zenoh": self.link, "messages": self.messages,
            "rejected": self.rejected["total"], "runs": self.runs,
        }  # fmt: skip


@dataclass
class Cursor:
    """What one browser has seen: section versions, the run generation and per robot the trail
    generation and length. `diff` returns only what changed since (None when nothing did)."""

    generation: int = -1
    seen: dict[str, int] = field(default_factory=dict)
    trails: dict[str, tuple[int, int]] = field(default_factory=dict)
    version: int = -1

    def diff(self, state: ViewState, now: float) -> dict[str, Any] | None:
        out: dict[str, Any] = {}
        if state.generation != self.generation:
            out["reset"] = True
            self.generation, self.seen, self.trails = state.generation, {}, {}
        for name in SECTIONS:
            if self.seen.get(name) != state.versions[name]:
                out[name] = state.section(name)
                self.seen[name] = state.versions[name]
        trails: dict[str, Any] = {}
        for rid, robot in state.robots.items():
            gen, have = self.trails.get(rid, (-1, 0))
            if gen != robot.trail_gen:
                trails[rid] = {"gen": robot.trail_gen, "from": 0, "points": [list(p) for p in robot.trail]}
            elif len(robot.trail) > have:
                trails[rid] = {"gen": gen, "from": have, "points": [list(p) for p in robot.trail[have:]]}
            else:
                continue
            self.trails[rid] = (robot.trail_gen, len(robot.trail))
        for rid in [rid for rid in self.trails if rid not in state.robots]:
            del self.trails[rid]
        if trails:
            out["trails"] = trails
        self.version = state.version
        if not out:
            return None
        out["version"] = state.version
        out["server_ms"] = now * 1000
        return out
