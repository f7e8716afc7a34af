"""Rounds as transactions: the boundary barrier before a round, the commit after it.

Before round k every robot's PolicyReady (`_collect_policies`); after it metrics' commit and the
board B^k (`_await_commit`), read from metrics' state, never from a hint alone; at the end the
exports (`_await_exports`). A restarted world starts after the last committed round
(`_recovery_point`).
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import time
from typing import Literal

from contracts import keys
from contracts import messages as m
from contracts.registry import encode
from services.bus import Sample, Subscription, query_typed
from services.world.state import MAX_ROLLBACKS, RollBack, RunConflict, RunFailed
from services.world.ticks import WorldTicks
from shared.prices import NANO, nano_usd
from shared.world.rollout import Rollout

log = logging.getLogger("crossllm.world")


class WorldRounds(WorldTicks):
    """The barriers around each round: policies before it, its commit and board after it."""

    async def _collect_policies(self, sub: Subscription, p: int, announce: bool) -> None:
        """Every robot's PolicyReady for round `p` (the barrier: each robot keeps its policy and
        commands the motion of every action itself). BoundaryStart goes out at once with `announce`
        (round 1's boundary, or a resumed run; otherwise the board is the trigger) and is repeated
        while any policy is missing: a robot that lost its boundary does it again, one that has it
        answers again."""
        stage: Literal["init", "refine"] = "init" if p == 1 else "refine"
        trigger = m.BoundaryStart(policy_round=p, stage=stage, tokens_spent=self.tokens_spent,
                                  cost_spent_usd=self.cost_nano / NANO)  # fmt: skip
        if announce:
            await self.bus.publish(keys.world_boundary(self.run_id), trigger)
        waiting, started = set(self.order), self._now()
        triggered = started
        robots = [keys.alive(self.run_id, "robot", rid) for rid in self.order]
        while waiting:  # the deadlines are checked whatever arrives (a trickle cannot suspend them)
            try:
                sample = await sub.get(max(0.0, triggered + self.timeouts.retrigger_s - self._now()))
            except TimeoutError:
                sample = None
            if self._now() - triggered >= self.timeouts.retrigger_s:
                extra = self._check_lost(robots)
                if self._now() - started > self.timeouts.boundary_s + extra:
                    raise RunFailed(
                        f"no policies for round {p} from {sorted(waiting)} within "
                        f"{self.timeouts.boundary_s + extra:.0f} s"
                    ) from None
                await self.bus.publish(keys.world_restore(self.run_id), self._restore_msg())  # if lost
                await self.bus.publish(keys.world_boundary(self.run_id), trigger)
                triggered = self._now()
            if sample is None:
                continue
            msg = sample.message
            if isinstance(msg, m.PolicyReady):
                if keys.robot_of(sample.key) != msg.robot_id:
                    self._reject(sample.key, "wrong_sender", f"PolicyReady of {msg.robot_id}")
                elif msg.round > p:
                    self._reject(sample.key, "future", f"PolicyReady of round {msg.round} (boundary {p})")
                elif msg.round == p and msg.robot_id in waiting:
                    self.tokens_spent += msg.tokens
                    self.cost_nano += nano_usd(msg.cost_usd)  # whole nano-dollars: order-free
                    waiting.discard(msg.robot_id)
            elif (joined := self._new_join(sample.key, msg)) is not None:
                if p > 1 and m.stage_index(joined.stage, joined.round) < m.stage_index("round", p - 1):
                    raise self._older(joined, f"round {p - 1}'s end")  # a RollBack, unless it has nothing
                await self.bus.publish(keys.world_boundary(self.run_id), trigger)

    async def _await_commit(self, sub: Subscription, rollout: Rollout, end: m.RoundEnd) -> None:
        """Until metrics committed round k and the board B^k is out. A robot that comes back
        restored to the round's start (it lost its rows) has its round replayed and the RoundEnd
        repeated; every wait re-asks metrics and the board, and the failure names what is missing."""
        k = end.round
        have_board = False
        started = polled = repeated = self._now()
        while not (have_board and self.committed >= k):
            try:
                sample = await sub.get(1.0)
            except TimeoutError:
                sample = None
            if sample is not None:
                msg = sample.message
                if isinstance(msg, m.BoardMsg):
                    self._check_board(sample, msg, k)
                    if msg.round > k:
                        self._reject(sample.key, "future", f"board of round {msg.round} (round {k} ended)")
                    have_board = have_board or msg.round == k
                elif isinstance(msg, m.RoundCommitted):
                    await self._commit_hint(sample.key, msg, k)
                elif (joined := self._new_join(sample.key, msg)) is not None:
                    if (joined.stage, joined.round) == ("policy", k):
                        self.replays += 1
                        log.warning("%s lost its rows of round %d: replaying its round", joined.robot_id, k)
                        self.restore_point = ("policy", k)  # while the round replays
                        rollout.restart_robot(joined.robot_id)
                        await self._robot_loop(rollout, joined.robot_id)
                        self.restore_point = ("round", k)
                        await self.bus.publish(keys.world_round_end(self.run_id), end)
                        started = self._now()  # the commit deadline counts from the replay's end
                    elif m.stage_index(joined.stage, joined.round) < m.stage_index("policy", k):
                        raise self._older(joined, f"round {k}")
                    elif (joined.stage, joined.round) != ("round", k):
                        raise RunFailed(f"{joined.robot_id} came back restored to {joined.stage} "
                                        f"{joined.round}, not to round {k}")  # fmt: skip
            if self._now() - polled >= 1.0:
                polled = self._now()
                await self._poll_metrics()
                if not have_board:
                    have_board = await self._board_exists(k)
            if self._now() - repeated >= self.timeouts.retrigger_s:  # a robot that missed it ends
                repeated = self._now()  # its round now (a repeat is a no-op for the others)
                await self.bus.publish(keys.world_round_end(self.run_id), end)
                if self._evals is not None and self._evals.round == k:  # metrics may have missed it
                    await self.bus.publish(keys.world_evals(self.run_id), self._evals)
            extra = self._check_lost()
            if self._now() - started > self.timeouts.board_s + extra:
                lacks = []
                if self.committed < k:
                    lacks.append(
                        f"metrics lacks {'; '.join(self._missing) or 'rows (metrics did not answer)'}"
                    )
                if not have_board:
                    lacks.append(f"no board of round {k}")
                raise RunFailed(f"round {k} not committed within {self.timeouts.board_s + extra:.0f} s: "
                                + " and ".join(lacks))  # fmt: skip

    def _check_board(self, sample: Sample, board: m.BoardMsg, k: int) -> None:
        """Two different boards of one round are a protocol violation, never resolved by arrival
        order (a robot refines from the first it sees): the run fails naming both. Checked for
        the round committing (`k`) and the one before it (a late second board may still meet a
        slow robot); older ones no robot reads any more. A board that does not list the roster
        in order is no board of this run (counted `invalid`). With a run key both were signed
        by a member of the run: an unsigned one never gets here."""
        if board.round not in (k - 1, k):
            return
        if [e.robot_id for e in board.entries] != self.order:
            self._reject(sample.key, "invalid", f"board of round {board.round} does not list the roster")
            return
        digest = hashlib.sha256(encode(board)).hexdigest()[:12]
        sender = sample.sender or "unverified"
        first = self._boards_seen.setdefault(board.round, (digest, sender))
        if first[0] != digest:
            raise RunConflict(
                f"two different boards of round {board.round}: {first[0]} (from {first[1]}) and "
                f"{digest} (from {sender}) on {sample.key}; a member of the run published a "
                "conflicting board (the robots may have refined from either)"
            )

    async def _commit_hint(self, key: str, msg: m.RoundCommitted, k: int) -> None:
        """A RoundCommitted is a hint: the commit itself is read from metrics' state queryable
        (at most every 0.2 s), so a forged one cannot start the next round early."""
        if msg.round > k:
            self._reject(key, "future", f"RoundCommitted {msg.round} while round {k} commits")
            return
        if msg.round == k and self.committed < k and self._hint_due(("round", k)):
            await self._poll_metrics()

    def _hint_due(self, about: object) -> bool:
        """Whether a hint (a RoundCommitted or ExportsWritten, which anyone could forge) may make
        the world ask metrics now: the first hint of each round or of the exports at once, repeats
        of it at most every 0.2 s. (One limit for all hints held a round's commit back to the next
        1 s poll whenever the round before had committed less than 0.2 s earlier.)"""
        last, at = self._hinted
        if about == last and self._now() - at < 0.2:
            return False
        self._hinted = (about, self._now())
        return True

    async def _poll_metrics(self, tokens_through: int | None = None) -> m.MetricsState | None:
        replies = await query_typed(
            self.bus,
            keys.metrics_state(self.run_id),
            m.MetricsStateQuery(requester="world", tokens_through=tokens_through),
            m.MetricsState,
            2.0,
        )
        if not replies:
            return None
        state = replies[0]
        self.committed = max(self.committed, state.committed)
        self._missing = state.missing
        return state

    async def _board_exists(self, k: int) -> bool:
        replies = await query_typed(
            self.bus, keys.board_history(self.run_id), m.BoardQuery(round=k), m.BoardHistory, 2.0
        )
        return any(reply.boards for reply in replies)

    async def _await_exports(self, sub: Subscription) -> None:
        started, polled = self._now(), self._now()
        while True:
            try:
                sample = await sub.get(1.0)
                if isinstance(sample.message, m.BoardMsg):
                    self._check_board(sample, sample.message, self.cfg.rounds)
                if isinstance(sample.message, m.ExportsWritten) and self._hint_due("exports"):
                    state = await self._poll_metrics()  # a hint: metrics' state says whether it is so
                    if state is not None and state.exports_written:
                        return
            except TimeoutError:
                pass
            if self._now() - polled >= 1.0:
                polled = self._now()
                state = await self._poll_metrics()
                if state is not None and state.exports_written:
                    return
            extra = self._check_lost([keys.alive(self.run_id, "metrics")])
            if self._now() - started > self.timeouts.exports_s + extra:
                raise RunFailed(f"metrics wrote no exports within {self.timeouts.exports_s + extra:.0f} s")

    async def _recovery_point(self) -> int:
        """The last committed round, from metrics (0 on a fresh run): where this world starts."""
        deadline = self._now() + self.timeouts.join_s
        while True:
            state = await self._poll_metrics()
            if state is not None:
                self.committed = state.committed
                self.tokens_spent = state.tokens_through_committed
                self.cost_nano = nano_usd(state.cost_through_committed_usd)
                return state.committed
            if self._now() > deadline:
                raise RunFailed(f"metrics did not answer {keys.metrics_state(self.run_id)} "
                                f"within {self.timeouts.join_s:.0f} s")  # fmt: skip
            await self._status("waiting", 0, "waiting for metrics")
            await asyncio.sleep(0.2)

    async def _roll_back(self, back: RollBack) -> int:
        """Take the whole run back to the start of round `back.round` (SPEC's recovery: the world
        resumes from the newest round every robot can restore): a new epoch and restore point,
        which every robot applies (each restores its newest checkpoint not past it), the budget
        as it stood then, and every instance's next RobotJoined handled again. The rounds from
        there are replayed; their rows are the ones metrics holds (determinism), which it takes as
        re-sent. Returns the round to start from."""
        self.rollbacks += 1
        if self.rollbacks > MAX_ROLLBACKS:
            raise RunFailed(f"rolled back {MAX_ROLLBACKS} times; last: {back}") from None
        r, joined = back.round, back.joined
        log.warning("%s came back restored to %s %d (its newer checkpoints are unusable): every robot "
                    "rolls back to the start of round %d and rounds %d..%d are replayed", joined.robot_id,
                    joined.stage, joined.round, r, r, self.committed)  # fmt: skip
        deadline = self._now() + self.timeouts.board_s
        while True:
            state = await self._poll_metrics(tokens_through=r - 1)
            if state is not None and state.tokens_through is not None:
                break
            if self._now() > deadline:
                what = f"{keys.metrics_state(self.run_id)} within {self.timeouts.board_s:.0f} s"
                raise RunFailed(f"metrics did not answer {what} (rolling back to round {r})") from None
            await asyncio.sleep(0.2)
        self.tokens_spent = state.tokens_through
        self.cost_nano = nano_usd(state.cost_through_usd or 0.0)
        self.epoch = max(self.epoch + 1, int(time.time() * 1000))
        self.restore_point = ("policy", r)
        self._announced.clear()  # each instance announces what it restored at the new epoch
        self.rolled_back_at = self.epoch
        self._evals = None
        self.replay_until = max(self.replay_until, self.committed)
        return r
