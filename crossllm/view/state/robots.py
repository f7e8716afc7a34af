"""Each robot's messages: its policy announced, its LLM calls, its round's record and the executed
ticks (the exact trail)."""

from __future__ import annotations

from typing import Any

from contracts import messages as m
from crossllm.advice import PARSE_RESULTS, policy_diff, policy_values
from crossllm.view.state.bounds import TRAIL_POINTS, decimate, text
from crossllm.view.state.core import StateCore
from crossllm.view.state.tables import Cell, RobotView

ADVICE_MAX_CHARS = m.ADVICE_MAX_CHARS


class RobotMessages(StateCore):
    """What each robot says: PolicyReady, LlmCallRow, RecordRow, TickBatch."""

    # -- robots -------------------------------------------------------------------------------------
    def on_policy(self, key: str, msg: m.PolicyReady, now: float) -> None:
        robot = self._own(key, msg.robot_id, "PolicyReady")
        if robot is None or not self._round_ok(key, msg.round, "PolicyReady"):
            return
        self._arrived(now)
        if msg.round < robot.policy_round:
            return
        if msg.round > robot.announced_round:
            self._advice(robot, msg)
        robot.policy_round, robot.source = msg.round, msg.source
        if robot.pending is not None and robot.pending["round"] <= msg.round:
            if robot.last_call is None or robot.last_call.get("round") != msg.round:
                elapsed = max(0.0, now * 1000 - robot.pending["since_ms"])  # no LlmCallRow (yet)
                robot.last_call = {"round": msg.round, "stage": robot.pending["stage"],
                                   "latency_ms": elapsed, "measured": "view", "parsed": None,
                                   "fallback": None, "error": None}  # fmt: skip
            robot.pending = None
        self._touch("robots", "llm")

    def _advice(self, robot: RobotView, msg: m.PolicyReady) -> None:
        """The advice behind a robot's new policy: its texts (bounded; the browser escapes and
        folds them), mode, parse result and the fields it changed against the policy before."""
        new = policy_values(msg.policy)
        old: dict[str, Any] | None = None
        if robot.announced_round == msg.round - 1:
            old = robot.announced
        elif robot.policy_values_round == msg.round - 1:  # the view came in late: the board's values
            old = robot.policy
        robot.advice = {
            "round": msg.round, "mode": text(msg.mode, 32), "source": msg.source,
            "result": PARSE_RESULTS.get(msg.source, text(msg.source, 32)),
            "summary": text(msg.summary, ADVICE_MAX_CHARS),
            "rationale": text(msg.rationale, ADVICE_MAX_CHARS),
            "diff": None if old is None or new is None else [[f, a, b] for f, a, b in policy_diff(old, new)],
            "cost_usd": msg.cost_usd,
        }  # fmt: skip
        if new is not None:
            robot.announced, robot.announced_round = new, msg.round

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
            "mode": text(msg.mode, 32), "cost_usd": msg.cost_usd,
            "clamped": [text(f, 32) for f in msg.clamped[:12]],
            "defaulted": [text(f, 32) for f in msg.defaulted[:12]],
        }  # fmt: skip
        self.calls += 1
        self.cost_usd += msg.cost_usd
        robot.cost_usd += msg.cost_usd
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
