"""The robot's checkpoints and restore point: write them ahead of what they make public, restore the
newest one the world's restore point allows, and tell the world which (RobotJoined).
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from contracts import keys
from contracts import messages as m
from contracts.messages import stage_index
from contracts.registry import encode
from services.bus import query_typed
from services.checkpoint import CorruptCheckpoint, load_checkpoint, save_checkpoint
from services.robot.outbox import Outbox
from services.robot.state import RobotState
from shared.robot.agent import RobotAgent

log = logging.getLogger("crossllm.robot")
VERIFY_EVERY_S = 1.0  # at most one check of a new restore point with the world per this long
KEEP_CHECKPOINTS = 6  # the world's restore point is at most a few stages behind the newest
_CKPT = re.compile(r"(policy|round)-(\d{4,})\.ckpt")
BAD_SUFFIX = ".bad"  # a checkpoint that failed to load, set aside for a post-mortem (never listed)


def _base_name(name: str) -> str | None:
    """The round checkpoint a policy checkpoint of this robot refers to (policy-0005 -> round-0004)."""
    match = _CKPT.fullmatch(name)
    if match is None or match[1] != "policy" or int(match[2]) < 2:
        return None
    return f"round-{int(match[2]) - 1:04d}.ckpt"


def choose_checkpoint(
    found: list[tuple[int, Path]], limit: int, load: Callable[[Path], dict[str, Any]]
) -> tuple[int, Path, dict[str, Any]] | None:
    """The newest checkpoint of `found` (stage index, path) not past `limit` that loads, with
    its state; None when none does. One that fails to load (CorruptCheckpoint) is logged with
    why, renamed `<name>.bad` and the next older one is tried."""
    for index, path in sorted((c for c in found if c[0] <= limit), key=lambda c: c[0], reverse=True):
        try:
            return index, path, load(path)
        except CorruptCheckpoint as exc:
            aside = path.with_name(path.name + BAD_SUFFIX)
            try:
                path.replace(aside)
            except OSError as move:
                log.error("could not set %s aside: %s", path, move)
            log.error("checkpoint %s is unusable (%s); set aside as %s, trying the next older one",
                      path, exc.reason, aside.name)  # fmt: skip
    return None


class RobotRecovery(RobotState):
    """Checkpoints, the restore, and the announcements and checks that go with them."""

    @property
    def _ckpt_dir(self) -> Path | None:
        if self.checkpoint_dir is None:
            return None
        return self.checkpoint_dir / self.run_id / self.robot_id

    async def _checkpoint(self, stage: m.Stage, round_index: int) -> None:
        """Write the checkpoint of `stage` `round_index`; once this returns it is durable, so the
        caller may publish what it covers. The write runs in a thread (its hashing, writes and
        fsyncs release the GIL: robots sharing a process, and this one's acks and heartbeat, go on
        meanwhile); the state is taken here, on the loop, and this robot handles no other message
        until it is written (its dispatch awaits each handler)."""
        self.stage = (stage, round_index)
        where = self._ckpt_dir
        if where is None:
            return
        service = {
            "installed": self.installed,
            "ended": self.ended,
            "tokens_spent": self.tokens_spent,
            "cost_spent_usd": self.cost_spent_usd,
            "ready": encode(self.ready).decode() if self.ready else None,
            "outbox": self.outbox.dump(),
        }
        state = {"agent": self.agent.state_dict(), "service": service}
        # a policy checkpoint refers to the round checkpoint of its boundary for the learner they
        # share (services/checkpoint.py: ~50 KB instead of ~0.95 MB); every other one is whole
        path = where / f"{stage}-{round_index:04d}.ckpt"
        base = self._base if self._base and self._base.path.name == _base_name(path.name) else None
        saved = await asyncio.to_thread(save_checkpoint, path, state, base)
        if stage == "round":
            self._base = saved

    def _prune_checkpoints(self) -> None:
        """Keep the newest KEEP_CHECKPOINTS: called after what a checkpoint covers is published
        (a deletion promises nothing durable, so it waits until the boundary's messages are out)."""
        found = sorted(self._checkpoints(), key=lambda c: c[0])  # `.bad` ones are not counted
        # a kept policy-(k+1) refers to round-k (`_checkpoint`): that one stays too (by name: reading
        # every kept file's layout cost ~1 ms each on the loop, twice a boundary)
        bases = {_base_name(path.name) for _, path in found[-KEEP_CHECKPOINTS:]}
        for _, path in found[:-KEEP_CHECKPOINTS]:
            if path.name not in bases:
                path.unlink(missing_ok=True)

    def _set_aside(self) -> list[str]:
        """The checkpoints of this robot set aside as unusable (`*.ckpt.bad`), by name."""
        where = self._ckpt_dir
        if where is None or not where.is_dir():
            return []
        return sorted(p.name for p in where.iterdir() if p.name.endswith(".ckpt" + BAD_SUFFIX))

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
        chosen = choose_checkpoint(self._checkpoints(), limit, load_checkpoint)
        self._base = None  # the next policy checkpoint is whole
        self._rows, self._last, self._answered, self._board = [], None, None, None
        self._begun = self._rolled = self._expected_tick = self._tick_calls = 0
        self.agent.drain_tick_calls()  # tick calls of a round being rolled back are replayed
        if chosen is None:
            self.agent = RobotAgent(self.cfg, self.slot, tick_writer=self.tick_writer)
            self.installed = self.ended = self.tokens_spent = 0
            self.cost_spent_usd = 0.0
            self.ready, self.outbox = None, Outbox()
            self.stage = ("fresh", 0)
            return self.stage
        index, path, state = chosen
        self.agent.load_state_dict(state["agent"])
        service = state["service"]
        self.installed, self.ended = int(service["installed"]), int(service["ended"])
        self.tokens_spent = int(service["tokens_spent"])
        self.cost_spent_usd = float(service.get("cost_spent_usd", 0.0))  # older checkpoints: none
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
            robot_id=self.robot_id,
            instance_id=self.instance_id,
            stage=stage,
            round=round_index,
            epoch=max(self._epoch, -1),
            unusable=self._set_aside()[-16:],
        )
        await self.bus.publish(keys.robot_joined(self.run_id, self.robot_id), joined)
        for key, msg in self.outbox.due(0.0):
            await self.bus.publish(key, msg)
        if self.ready is not None and self.installed > self.ended:
            await self.bus.publish(keys.robot_policy(self.run_id, self.robot_id), self.ready)

    async def _reannounce(self) -> None:
        """A Step out of sequence: say again which stage this process restored (at most every
        `resend_s`; the world handles each announcement once)."""
        now = time.monotonic()
        if now - self._announced_at >= self.resend_s:
            self._announced_at = now
            await self._announce()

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
