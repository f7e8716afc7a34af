"""The robot service: one composite robot (UCB1, controller, its own LLM client) per process, or
with `--slots` (`crossllm run --robots-per-process K`) several pinned ones in one process, each
the same robot as alone, sharing the process's Zenoh session and event loop.

It claims a roster slot from the world (a pinned one with ROBOT_SLOT, else any free one, so
`docker compose up --scale robot=N` works), announces itself with a liveliness token, and then
follows the world's lock-step: learn from the previous transition, act on the observation, reply.
At round boundaries it saves a checkpoint, then publishes its summary (to the board) and its rows
(to metrics), re-sending every row until metrics acknowledges it, and calls its LLM (through its
journal: a reply received once is never requested again) when the board of a non-final round
arrives. Restarted, it restores the newest checkpoint the world's restore point allows and tells
the world which, so the world replays exactly what it lost.
"""

from __future__ import annotations

import asyncio
import logging
import re
import sys
import time
from collections.abc import Coroutine, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click

from contracts import keys
from contracts import messages as m
from contracts.messages import stage_index
from contracts.registry import decode, encode
from contracts.rows import RowMessage, row_id
from services import llm_writers, runtime
from services.bus import Bus, BusError, Dispatch, Subscription, query_typed, query_until
from services.checkpoint import load_checkpoint, save_checkpoint
from services.llm_journal import JOURNAL_FILE, JournaledAsync, JournaledSync, LlmJournal
from services.llm_writers import AsyncWriter
from shared.config import ExperimentConfig
from shared.control.types import Choice
from shared.evaluation import evaluates_after, greedy_action
from shared.exports import record_row, tick_row
from shared.llm.writers import LlmRequest, PolicyWriter
from shared.robot.agent import RobotAgent, start_pose
from shared.robot.board import Board, deliver, source_round
from shared.robot.boundary import install_reply, plan_boundary
from shared.wire import (
    action_msg,
    board_of,
    observation_of,
    outcome_of,
    transition_of,
)
from shared.world.geometry import Motion, action_motion, on_patch
from shared.world.rollout import Observation

log = logging.getLogger("crossllm.robot")
RESEND_S = 2.0  # a row metrics has not acknowledged after this long is sent again
VERIFY_EVERY_S = 1.0  # at most one check of a new restore point with the world per this long
KEEP_CHECKPOINTS = 6  # the world's restore point is at most a few stages behind the newest
_CKPT = re.compile(r"(policy|round)-(\d{4,})\.ckpt")


async def claim_slot(
    bus: Bus, run_id: str, instance_id: str, pinned: int | None, timeout_s: float = 60.0
) -> m.SlotAssignment:
    """Claim a roster slot from the world (the pinned one, or any free one); BusError if refused.

    A pinned slot still held by a vanished instance (its liveliness lease not yet expired) is
    claimed again until `timeout_s` passes."""
    claim = m.SlotClaim(instance_id=instance_id, slot=pinned)
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        reply = await query_until(
            bus, keys.world_claim(run_id), claim, m.SlotAssignment, timeout_s, "no slot assignment",
            accept=lambda r: r.instance_id == instance_id,
        )  # fmt: skip
        if reply.granted and reply.slot is not None:
            return reply
        if pinned is None or "taken" not in reply.reason or asyncio.get_running_loop().time() > deadline:
            raise BusError(f"slot claim refused: {reply.reason}")
        await asyncio.sleep(1.0)


@dataclass
class Outbox:
    """Rows sent but not yet acknowledged by metrics, by row id; re-sent until acknowledged.

    An acknowledged row is kept in `delivered` until its round is known committed (the world ran
    the next round): an acknowledgement on the bus could be forged, and while the world waits
    for a commit it repeats the round's end, which re-sends them (`redeliver`)."""

    entries: dict[str, tuple[str, m.Message]] = field(default_factory=dict)
    sent_at: dict[str, float] = field(default_factory=dict)
    delivered: dict[str, tuple[str, m.Message]] = field(default_factory=dict)

    def add(self, key: str, msg: RowMessage) -> str:
        rid = row_id(msg)
        self.entries[rid] = (key, msg)
        self.sent_at[rid] = time.monotonic()
        return rid

    def ack(self, ids: list[str]) -> None:
        for rid in ids:
            entry = self.entries.pop(rid, None)
            self.sent_at.pop(rid, None)
            if entry is not None:
                self.delivered[rid] = entry

    def committed(self, through_round: int) -> None:
        """Forget the delivered rows of rounds 1..through_round (the world committed them)."""
        self.delivered = {
            rid: entry for rid, entry in self.delivered.items() if _round_of(entry[1]) > through_round
        }

    def redeliver(self, round_index: int) -> list[tuple[str, m.Message]]:
        """The delivered rows of rounds up to `round_index` (sent again while it is not committed)."""
        return [entry for entry in self.delivered.values() if _round_of(entry[1]) <= round_index]

    def due(self, older_than_s: float) -> list[tuple[str, m.Message]]:
        now = time.monotonic()
        out = []
        for rid, entry in self.entries.items():
            if now - self.sent_at.get(rid, 0.0) >= older_than_s:
                self.sent_at[rid] = now
                out.append(entry)
        return out

    def dump(self) -> list[dict[str, str]]:
        return [{"key": key, "payload": encode(msg).decode()} for key, msg in self.entries.values()]

    @classmethod
    def load(cls, docs: list[dict[str, str]]) -> Outbox:
        box = cls()
        for doc in docs:
            msg = decode(doc["key"], doc["payload"].encode())
            assert isinstance(msg, m.TickBatch | m.RecordRow | m.LlmCallRow | m.RoundSummaryMsg)
            box.add(doc["key"], msg)
            box.sent_at[row_id(msg)] = 0.0  # due at once
        return box


def _round_of(msg: m.Message) -> int:
    return int(getattr(msg, "round", 0))


@dataclass
class RobotService:
    """One robot as an idempotent state machine over the world's messages.

    `installed` is the policy round installed, `ended` the last round ended (ended <= installed
    <= ended + 1). A message that repeats one already handled (a re-sent Step, BoundaryStart or
    RoundEnd) is answered from what was sent before, never handled twice: the learner never
    learns a transition twice. Checkpoints are written ahead of what they make public (after a
    boundary: `policy-p`; at a round's end: `round-k`), with the unacknowledged rows in them."""

    bus: Bus
    run_id: str
    cfg: ExperimentConfig
    slot: int
    writer: AsyncWriter
    checkpoint_dir: Path | None = None
    tick_writer: PolicyWriter | None = None
    instance_id: str = "robot"
    resend_s: float = RESEND_S
    agent: RobotAgent = field(init=False)
    installed: int = 0
    ended: int = 0
    tokens_spent: int = 0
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

    # -- checkpoints -------------------------------------------------------------------------
    @property
    def _ckpt_dir(self) -> Path | None:
        if self.checkpoint_dir is None:
            return None
        return self.checkpoint_dir / self.run_id / self.robot_id

    def _checkpoint(self, stage: m.Stage, round_index: int) -> None:
        self.stage = (stage, round_index)
        where = self._ckpt_dir
        if where is None:
            return
        service = {
            "installed": self.installed,
            "ended": self.ended,
            "tokens_spent": self.tokens_spent,
            "ready": encode(self.ready).decode() if self.ready else None,
            "outbox": self.outbox.dump(),
        }
        save_checkpoint(
            where / f"{stage}-{round_index:04d}.ckpt", {"agent": self.agent.state_dict(), "service": service}
        )
        found = sorted(self._checkpoints(), key=lambda c: c[0])
        for _, path in found[:-KEEP_CHECKPOINTS]:
            path.unlink(missing_ok=True)

    def _checkpoints(self) -> list[tuple[int, Path]]:
        where = self._ckpt_dir
        if where is None or not where.is_dir():
            return []
        out = []
        for path in where.iterdir():
            match = _CKPT.fullmatch(path.name)
            if match:
                out.append((stage_index(match[1], int(match[2])), path))
        return out

    def restore(self, point: m.Restore | None) -> tuple[m.Stage, int]:
        """Load the newest checkpoint not past `point` (fresh state when there is none) and drop
        anything of the rounds after it; returns the stage restored."""
        if point is not None:
            self._epoch = point.epoch
        limit = stage_index(point.stage, point.round) if point else 0
        usable = [c for c in self._checkpoints() if c[0] <= limit]
        self._rows, self._last, self._answered, self._board = [], None, None, None
        self._begun = self._rolled = self._expected_tick = self._tick_calls = 0
        self.agent.drain_tick_calls()  # tick calls of a round being rolled back are replayed
        if not usable:
            self.agent = RobotAgent(self.cfg, self.slot, tick_writer=self.tick_writer)
            self.installed = self.ended = self.tokens_spent = 0
            self.ready, self.outbox = None, Outbox()
            self.stage = ("fresh", 0)
            return self.stage
        index, path = max(usable, key=lambda c: c[0])
        state = load_checkpoint(path)
        self.agent.load_state_dict(state["agent"])
        service = state["service"]
        self.installed, self.ended = int(service["installed"]), int(service["ended"])
        self.tokens_spent = int(service["tokens_spent"])
        ready = service["ready"]
        self.ready = m.PolicyReady.model_validate_json(ready) if ready else None
        self.outbox = Outbox.load(service["outbox"])
        stage: m.Stage = "policy" if index % 2 else "round"
        self.stage = (stage, (index + 1) // 2)
        if stage == "policy":
            self._replay = self.installed  # its rows of that round (if any) are gone: replayed
        log.info("%s restored %s (policy %d installed, round %d ended, %d rows to re-send)",
                 self.robot_id, path.name, self.installed, self.ended, len(self.outbox.entries))  # fmt: skip
        return self.stage

    async def _announce(self) -> None:
        """Tell the world the stage this process restored; re-send what it had not confirmed."""
        stage, round_index = self.stage
        joined = m.RobotJoined(
            robot_id=self.robot_id, instance_id=self.instance_id, stage=stage, round=round_index
        )
        await self.bus.publish(keys.robot_joined(self.run_id, self.robot_id), joined)
        for key, msg in self.outbox.due(0.0):
            await self.bus.publish(key, msg)
        if self.ready is not None and self.installed > self.ended:
            await self.bus.publish(keys.robot_policy(self.run_id, self.robot_id), self.ready)

    # -- boundaries --------------------------------------------------------------------------
    async def _boundary(self, request: LlmRequest, tokens_spent: int) -> None:
        """Write the policy of `request.policy_round`: call the LLM (unless there is none, or the
        token budget is spent), install the sanitized reply, tell the world and metrics."""
        plan = plan_boundary(self.cfg, tokens_spent)
        call_key: str | None = None
        if plan.kind == "default":  # RL-only baseline: no call at all
            self.agent.install_default()
            source, tokens = self.agent.policy_source, 0
        else:
            if plan.refusal is None:
                response = await self.writer.complete(request)
            else:
                response = plan.refusal
            call = install_reply(self.agent, request, response)
            source, tokens = call.install.source, call.tokens
            call_key = keys.telemetry_llm(self.run_id, self.robot_id)
            self.outbox.add(call_key, call.row)
        self.installed = request.policy_round
        self.ready = m.PolicyReady(
            robot_id=self.robot_id, round=request.policy_round, source=source, tokens=tokens
        )
        self._checkpoint("policy", request.policy_round)  # ahead of what it makes public
        if call_key is not None:
            await self._send(f"llm/{request.policy_round}/boundary")
        await self.bus.publish(keys.robot_policy(self.run_id, self.robot_id), self.ready)

    async def _send(self, rid: str) -> None:
        entry = self.outbox.entries.get(rid)
        if entry is not None:
            await self.bus.publish(*entry)

    async def _fetch_board(self, round_index: int, timeout_s: float = 5.0) -> m.BoardMsg | None:
        query = m.BoardQuery(round=round_index)
        try:
            reply = await query_until(
                self.bus, keys.board_history(self.run_id), query, m.BoardHistory, timeout_s,
                f"no board of round {round_index}", accept=lambda h: bool(h.boards),
            )  # fmt: skip
        except BusError as exc:
            log.info("%s: %s yet (the world asks again)", self.robot_id, exc)
            return None
        return reply.boards[0]

    async def _refine(self) -> None:
        assert self._board is not None
        board: Board | None = board_of(self._board)
        delivery = self.cfg.board_delivery
        if not delivery.perfect:  # issue #11: the board as this robot receives it, B^(k-d) with losses
            k = self._board.round  # and noise; recomputed from the board history (restart-safe)
            source = source_round(k, delivery.delay_rounds)
            true: Board | None = board
            if source is None:
                true = None
            elif source != k:
                found = await self._fetch_board(source)
                if found is None:
                    return  # the world sends BoundaryStart again
                true = board_of(found)
            board, _ = deliver(true, self.slot, k, delivery, self.cfg.seed, self.cfg.max_ticks)
        await self._boundary(self.agent.refine_request(board), self.tokens_spent)

    async def _on_boundary_start(self, key: str, start: m.BoundaryStart) -> None:
        p = start.policy_round
        if p > self.cfg.rounds or p > self.ended + 1:
            self._reject(key, "future", f"BoundaryStart of policy {p} (round {self.ended} ended)")
            return
        if self.installed >= p:
            if self.ready is not None and self.ready.round == p:  # a repeat: answer again
                await self.bus.publish(keys.robot_policy(self.run_id, self.robot_id), self.ready)
            return
        if p == 1:
            await self._boundary(self.agent.init_request(), start.tokens_spent)
        elif p == self.ended + 1 and self.installed == self.ended and p <= self.cfg.rounds:
            if self._board is None or self._board.round != self.ended:
                self._board = await self._fetch_board(self.ended)
            if self._board is not None:
                await self._refine()

    async def _on_board(self, key: str, board: m.BoardMsg) -> None:
        if board.round != self.ended:
            if board.round > self.ended:
                self._reject(key, "future", f"board of round {board.round} (round {self.ended} ended)")
            return  # an earlier board (a repeat, or one published again by a restarted board)
        if self._board is not None and self._board.round == board.round:
            if board != self._board:
                self._reject(key, "conflict", f"a second, different board of round {board.round}")
            return  # the first board of a round is the one this robot refines from
        if [e.robot_id for e in board.entries] != [s.robot_id for s in self.cfg.robots]:
            self._reject(key, "invalid", f"board of round {board.round} does not list the roster in order")
            return
        self._board = board
        if board.round < self.cfg.rounds and self.installed == self.ended:  # the final board refines nothing
            await self._refine()

    # -- ticks -------------------------------------------------------------------------------
    async def _step(self, key: str, step: m.Step) -> None:
        """Act on the Step of exactly the next tick of the round being run; answer a repeat of
        the last one from cache (the world re-sends an unanswered Step); reject anything else
        without touching the learner."""
        k, t = step.round, step.tick
        if self._answered is not None and self._answered[:2] == (k, t):
            await self.bus.publish(keys.robot_action(self.run_id, self.robot_id), self._answered[2])
            return  # a re-sent Step: the same answer, nothing learned twice
        if k != self.installed or self.ended >= k:
            reason = "future" if k > self.installed else "stale"
            self._reject(key, reason, f"Step {k}/{t} (policy {self.installed}, round {self.ended} ended)")
            if t == 0 and k <= self.installed:  # the world replays a round: did it restart unseen?
                await self._sync_with_world()
            return
        if self._begun != k:
            if t != 0:
                self._reject(key, "out_of_sequence", f"Step {k}/{t} before this process began round {k}")
                await self._reannounce()  # the world may have missed that this process restarted
                return  # the world replays this round from tick 0
            if step.previous is not None:
                self._reject(key, "invalid", f"Step {k}/0 carries a previous transition")
                return
            self._begun, self._expected_tick, self._replay = k, 0, 0
            self._rows, self._last = [], None
            self.agent.begin_round(k)
            self.outbox.committed(k - 1)  # the world starts round k only after round k-1 committed
        if t != self._expected_tick or self._rolled == k:
            reason = "future" if t > self._expected_tick else "stale"
            self._reject(key, reason, f"Step {k}/{t} (expected tick {self._expected_tick})")
            if t == 0:  # the world replays this round: did it restart unseen?
                await self._sync_with_world()
            return
        if (step.previous is None) != (self._last is None):
            what = "without the transition of" if step.previous is None else "with a transition but no"
            self._reject(key, "out_of_sequence", f"Step {k}/{t} {what} a preceding action")
            return
        if step.previous is not None:
            assert self._last is not None
            before, choice = self._last
            transition = transition_of(step.previous, before)
            learned = self.agent.learn(transition)
            self._rows.append(tick_row(self.run_id, transition, choice, learned))
            self._last = None
            await self._publish_tick_calls()
        decided: tuple[Choice, Motion] | None = None
        if step.observation is not None:
            obs = observation_of(step.observation, self.robot_id, k, t)
            if self.agent.blocking:  # e.g. an LLM call per tick: off the loop
                choice = await asyncio.to_thread(self.agent.act, obs)
            else:
                choice = self.agent.act(obs)
            decided = (choice, action_motion(choice.action, self.agent.policy, obs.angle_error))
            self._last = (obs, choice)
            self._expected_tick = t + 1
        else:
            self._rolled = k
        action = action_msg(k, t, decided)
        self._answered = (k, t, action)
        await self.bus.publish(keys.robot_action(self.run_id, self.robot_id), action)

    async def _eval_step(self, key: str, step: m.EvalStep) -> None:
        """An evaluation tick after round k (issue #11 item 1), between round k's last tick and its
        RoundEnd: the greedy action with theta^k and the learner as round k left it. Nothing is
        learned, stored or drawn, so a re-sent EvalStep gets the same answer."""
        k = step.round
        if not evaluates_after(self.cfg, k) or (self.installed, self.ended, self._rolled) != (k, k - 1, k):
            where = f"policy {self.installed}, round {self.ended} ended, round {self._rolled} rolled out"
            self._reject(key, "out_of_sequence", f"EvalStep {k}/{step.episode}/{step.tick} ({where})")
            await self._reannounce()  # a restarted robot lost round k: the world replays it first
            return
        obs = observation_of(step.observation, self.robot_id, k, step.tick)
        action = greedy_action(self.agent.controller, self.agent.policy, obs)
        motion = action_motion(action, self.agent.policy, obs.angle_error)
        reply = m.EvalAction(round=k, episode=step.episode, tick=step.tick, action=action.value,
                             turn_deg=motion.turn_deg, forward=motion.forward)  # fmt: skip
        await self.bus.publish(keys.robot_eval_action(self.run_id, self.robot_id), reply)

    async def _reannounce(self) -> None:
        """A Step out of sequence: say again which stage this process restored (at most every
        `resend_s`; the world handles each announcement once)."""
        now = time.monotonic()
        if now - self._announced_at >= self.resend_s:
            self._announced_at = now
            await self._announce()

    async def _publish_tick_calls(self) -> None:
        key = keys.telemetry_llm(self.run_id, self.robot_id)
        for row in self.agent.drain_tick_calls():
            self._tick_calls += 1
            self.outbox.add(key, row)
            await self.bus.publish(key, row)

    async def _round_end(self, key: str, end: m.RoundEnd) -> None:
        k = end.round
        if self.ended >= k or self.installed != k:
            if k > self.installed:
                self._reject(key, "future", f"RoundEnd {k} (policy {self.installed} installed)")
            elif k == self.ended and time.monotonic() - self._redelivered_at >= self.resend_s:
                self._redelivered_at = time.monotonic()  # the world repeats it while round k waits
                for entry in self.outbox.redeliver(k):  # for its commit (at most every resend_s)
                    await self.bus.publish(*entry)
            return  # a repeat (the rows are in the outbox until acknowledged), or not ours yet
        mine = [o for o in end.outcomes if o.robot_id == self.robot_id]
        if [o.robot_id for o in end.outcomes] != [s.robot_id for s in self.cfg.robots]:
            self._reject(key, "invalid", f"RoundEnd {k} does not list the roster's outcomes in order")
            return
        if self._rolled != k:
            if self._begun == k or self._replay == k:
                return  # this process lost part of the round: the world replays it for us
            if not on_patch(start_pose(self.cfg, self.cfg.robots[self.slot]), *self.cfg.goal):
                self._reject(key, "out_of_sequence", f"RoundEnd {k} before any Step of the round")
                return
            self._begun = k  # no Step at all: the robot started on the goal patch
            self.agent.begin_round(k)
        summary = self.agent.end_round(outcome_of(mine[0]))
        rid = self.run_id
        rows, self._rows = self._rows, []
        calls, self._tick_calls = self._tick_calls, 0
        batch = m.TickBatch(robot_id=self.robot_id, round=k, rows=rows, llm_calls=calls)
        record = record_row(self.cfg, rid, self.agent, summary)
        ids = [
            self.outbox.add(keys.telemetry_ticks(rid, self.robot_id), batch),
            self.outbox.add(keys.telemetry_record(rid, self.robot_id), record),
            self.outbox.add(keys.board_summary(rid, self.robot_id), summary),
        ]
        self.ended, self.tokens_spent = k, end.tokens_spent
        self._checkpoint("round", k)  # ahead of what it makes public
        for row in ids:
            await self._send(row)

    # -- delivery ----------------------------------------------------------------------------
    async def _acks(self, sub: Subscription) -> None:
        while True:
            ack = await sub.receive(m.RowsAck)
            if ack.robot_id != self.robot_id:
                self._reject(keys.metrics_ack(self.run_id, self.robot_id), "wrong_sender",
                             f"RowsAck for {ack.robot_id} on this robot's key")  # fmt: skip
                continue
            self.outbox.ack(ack.ids)

    async def _resend(self) -> None:
        while True:
            await asyncio.sleep(self.resend_s / 2)
            due = self.outbox.due(self.resend_s)
            if due:  # one line per re-send, not per row (a per-tick LLM run has thousands)
                ids = [row_id(msg) for _, msg in due]  # type: ignore[arg-type]
                log.info("%s: re-sending %d row(s) not acknowledged: %s%s", self.robot_id, len(ids),
                         ", ".join(ids[:5]), ", ..." if len(ids) > 5 else "")  # fmt: skip
            for key, msg in due:
                await self.bus.publish(key, msg)

    async def _on_restore(self, key: str, point: m.Restore) -> None:
        """A restore point of another epoch (a new world) is a hint: the robot asks the world
        (`world/config` carries its restore point) and rolls back to what it answers, never to
        the message alone (a forged Restore would roll this robot back)."""
        if point.epoch == self._epoch:  # each world start's restore point is applied once (repeats
            return  # and the copy in the slot assignment are the same); any other epoch is a new world
        if point.round > self.cfg.rounds:
            self._reject(key, "invalid", f"Restore to {point.stage} {point.round} (K = {self.cfg.rounds})")
            return
        await self._sync_with_world()
        if point.epoch != self._epoch:
            self._reject(key, "unverified", f"Restore epoch {point.epoch}: not the world's ({self._epoch})")

    async def _sync_with_world(self) -> bool:
        """Ask the world for its restore point (at most every VERIFY_EVERY_S once it answered) and
        apply it if it is of a new epoch; True when this robot is at the world's epoch."""
        now = time.monotonic()
        if now - self._verified_at >= VERIFY_EVERY_S:
            ask = m.ConfigQuery(requester=self.instance_id)
            replies = await query_typed(self.bus, keys.world_config(self.run_id), ask, m.ConfigReply, 2.0)
            points = [reply.restore for reply in replies if reply.restore is not None]
            if points:
                self._verified_at = now
                point = max(points, key=lambda p: p.epoch)
                if point.epoch != self._epoch:
                    log.info("%s: the world restores the run to %s %d", self.robot_id, point.stage,
                             point.round)  # fmt: skip
                    self.restore(point)
                    await self._announce()
                return True
        return False

    async def run(self) -> str:
        """Serve the experiment until the world says it is done (or failed, or stopped)."""
        rid = self.run_id
        inbox = self.bus.subscribe(
            keys.robot_step(rid, self.robot_id),
            keys.robot_eval_step(rid, self.robot_id),
            keys.world_boundary(rid),
            keys.world_round_end(rid),
            keys.world_restore(rid),
            keys.board_round(rid),
            keys.world_status(rid),
        )
        acks = self.bus.subscribe(keys.metrics_ack(rid, self.robot_id))
        token = self.bus.token(keys.alive(rid, "robot", self.robot_id))

        end = runtime.WorldEnd(self.bus, rid)
        dispatch = (  # one sample at a time, in arrival order
            Dispatch[str](f"robot {self.robot_id}", self.rejections)
            .on(m.Step, self._step)
            .on(m.EvalStep, self._eval_step)
            .on(m.BoundaryStart, self._on_boundary_start)
            .on(m.RoundEnd, self._round_end)
            .on(m.BoardMsg, self._on_board)
            .on(m.Restore, self._on_restore)
            .on(m.RunStatus, end.status)
        )
        helpers = [asyncio.create_task(self._acks(acks)), asyncio.create_task(self._resend())]
        try:
            await self._announce()
            return await runtime.serve_until_end(dispatch.run(inbox), end)
        finally:
            for task in helpers:
                task.cancel()
            await asyncio.gather(*helpers, return_exceptions=True)
            token.close()
            acks.close()
            inbox.close()


def journaled(
    cfg: ExperimentConfig, index: int, stub_url: str | None, where: Path | None
) -> tuple[AsyncWriter, PolicyWriter | None, LlmJournal | None]:
    """The robot's writers, behind its LLM journal when it has a checkpoint directory."""
    writer = llm_writers.async_writer(cfg, index, stub_url)
    tick = llm_writers.tick_writer(cfg, index, stub_url)
    if where is None:
        return writer, tick, None
    journal = LlmJournal(where / JOURNAL_FILE)
    return JournaledAsync(writer, journal), JournaledSync(tick, journal) if tick else None, journal


# -- the process: `python -m services.robot` (what `crossllm serve robot` executes) ----------
def serve(
    run_id: str, connect: list[str], slot: int | None, checkpoint_dir: Path | None, stub_url: str | None,
    slots: Sequence[int] = (),
) -> int:  # fmt: skip
    """One robot (the pinned `slot`, or any free one), or with `slots` several pinned robots in
    this process, sharing its Zenoh session and event loop (`crossllm run --robots-per-process`)."""

    async def one(bus: Bus, cfg: ExperimentConfig, me: str, slot: int | None) -> int:
        assignment = await claim_slot(bus, run_id, me, slot)
        assert assignment.slot is not None and assignment.robot_id is not None
        index = assignment.slot
        if not slots:
            bus.stats.rejections.where = f"robot.{assignment.robot_id}"
        where = checkpoint_dir / run_id / assignment.robot_id if checkpoint_dir else None
        writer, tick, journal = journaled(cfg, index, stub_url, where)
        service = RobotService(
            bus, run_id, cfg, index, writer, checkpoint_dir, tick_writer=tick, instance_id=me
        )
        stage, round_index = service.restore(assignment.restore)
        log.info("robot %s (slot %d, %s) joined run %s at %s %d", service.robot_id, index,
                 cfg.robots[index].model, run_id, stage, round_index)  # fmt: skip
        try:
            phase = await runtime.until_world_gone(bus, run_id, f"robot {service.robot_id}", service.run())
        finally:
            close = getattr(writer, "aclose", None)
            if close is not None:
                await close()
            if journal is not None:
                journal.close()
        return runtime.finished(f"robot {service.robot_id}", run_id, phase)

    async def body(bus: Bus) -> int:
        me = runtime.instance_name()
        cfg, _ = await runtime.fetch_config(bus, run_id, me)
        if not slots:
            return await one(bus, cfg, me, slot)
        outside = [i for i in slots if i >= len(cfg.robots)]
        if outside:
            raise BusError(f"slots {outside} are not in run {run_id}'s roster of {len(cfg.robots)} robots")
        bus.stats.rejections.where = f"robots.{min(slots)}-{max(slots)}"  # slot numbers: a short key chunk
        return await several(one(bus, cfg, f"{me}-s{i}", i) for i in slots)

    return runtime.run_on_bus(connect, body, run_id, "robot")


async def several(robots: Iterable[Coroutine[Any, Any, int]]) -> int:
    """The robots of one process, concurrently; the process's exit code: failed if any failed,
    else stopped if any stopped, else done. The first robot that raises cancels the others and
    its error is the process's (the launcher then restarts them all from their checkpoints)."""
    tasks: list[asyncio.Task[int]] = [asyncio.create_task(robot) for robot in robots]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        for task in tasks:
            error = task.exception() if task in done else None
            if error is not None:
                raise error
        codes = [task.result() for task in tasks]
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    if any(code not in (runtime.EXIT_DONE, runtime.stopped_exit_code()) for code in codes):
        return runtime.EXIT_FAILED
    return runtime.stopped_exit_code() if runtime.stopped_exit_code() in codes else runtime.EXIT_DONE


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@runtime.log_option
@click.option("--slot", envvar="ROBOT_SLOT", type=click.IntRange(min=0), default=None,
              help="Pin a roster slot [ROBOT_SLOT]; default: claim any free slot.")  # fmt: skip
@click.option("--slots", envvar="ROBOT_SLOTS", default=None, metavar="I,J,...",
              help="Run these roster slots in one process, on one Zenoh session [ROBOT_SLOTS].")  # fmt: skip
@click.option("--checkpoint-dir", envvar="CHECKPOINT_DIR", type=click.Path(path_type=Path, file_okay=False),
              default=None, help="Where round-boundary checkpoints go [CHECKPOINT_DIR].")  # fmt: skip
@click.option("--stub-url", envvar="LLM_STUB_URL", default=None,
              help="HTTP stub LLM base URL for the stub backend [LLM_STUB_URL].")  # fmt: skip
def main(run_id: str, connect: str, log_level: str, slot: int | None, slots: str | None,
         checkpoint_dir: Path | None, stub_url: str | None) -> None:  # fmt: skip
    """One robot: UCB1, its controller, its own LLM client (or several, with --slots)."""
    runtime.setup_logging(log_level)
    pinned = parse_slots(slots) if slots is not None else ()
    if pinned and slot is not None:
        raise click.UsageError("give --slot (ROBOT_SLOT) or --slots (ROBOT_SLOTS), not both")
    sys.exit(serve(run_id, runtime.endpoints(connect), slot, checkpoint_dir, stub_url, pinned))


def parse_slots(text: str) -> tuple[int, ...]:
    """`--slots 0,1,2`: distinct roster slots, each a whole number >= 0 (click.BadParameter else)."""
    parts = [part.strip() for part in text.split(",")]
    if not all(part.isascii() and part.isdigit() for part in parts):
        raise click.BadParameter(
            f"{text!r} is not a comma-separated list of slot numbers", param_hint="--slots"
        )
    numbers = tuple(int(part) for part in parts)
    if len(set(numbers)) != len(numbers):
        raise click.BadParameter(f"{text!r} names a slot twice", param_hint="--slots")
    return numbers


if __name__ == "__main__":
    main()
