"""The world's roster: slot claims and its other queries, who is alive, who (re)joined.

A robot claims a roster slot (`_on_claim`), announces itself (RobotJoined, `_new_join`) and holds a
liveliness token; a required participant that vanishes is waited for up to `recover_s`
(`_check_lost`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from contracts import keys
from contracts import messages as m
from contracts.messages import Message
from services.world.state import RunFailed, WorldState

log = logging.getLogger("crossllm.world")


class WorldRoster(WorldState):
    """Claims, presence and joins of the world's participants."""

    # -- queries ----------------------------------------------------------------------------
    async def _on_config(self, key: str, request: m.ConfigQuery) -> Message:
        return m.ConfigReply(run_id=self.run_id, config=dict(self.config_doc), restore=self._restore_msg())

    async def _on_claim(self, key: str, request: m.SlotClaim) -> Message:
        iid = request.instance_id
        if iid in self.claims:
            slot = self.claims[iid]
            return m.SlotAssignment(instance_id=iid, granted=True, slot=slot, robot_id=self.order[slot],
                                    restore=self._restore_msg())  # fmt: skip
        now = self._now()
        live = {i for i, rid in enumerate(self.order) if keys.alive(self.run_id, "robot", rid) in self.alive}
        # a claim whose robot never came up (no liveliness token within claim_s) holds nothing:
        # a client that claims and never runs cannot keep a restarting robot out of its slot
        self.claims = {
            i: slot for i, slot in self.claims.items()
            if slot in live or now - self._claimed_at.get(i, now) < self.timeouts.claim_s
        }  # fmt: skip
        taken = set(self.claims.values()) | live  # a live robot holds its slot even when this
        # world did not grant it (a world restart)
        if request.slot is not None:
            if not 0 <= request.slot < len(self.order):
                return m.SlotAssignment(
                    instance_id=iid,
                    granted=False,
                    reason=f"slot {request.slot} is outside the roster 0..{len(self.order) - 1}",
                )
            if request.slot in taken:
                return m.SlotAssignment(
                    instance_id=iid, granted=False, reason=f"slot {request.slot} is taken"
                )
            slot = request.slot
        else:
            # an unpinned robot takes the highest free slot: pinned robots hold the low slots
            # (compose's robot-1..3 pin 0..2), so scaled robots racing them never take theirs
            free = [i for i in range(len(self.order)) if i not in taken]
            if not free:
                return m.SlotAssignment(instance_id=iid, granted=False, reason="every roster slot is taken")
            slot = free[-1]
        self.claims[iid] = slot
        self._claimed_at[iid] = self._now()
        self.instance_of[self.order[slot]] = iid
        log.info("slot %d (%s) claimed by %s", slot, self.order[slot], iid)
        return m.SlotAssignment(instance_id=iid, granted=True, slot=slot, robot_id=self.order[slot],
                                restore=self._restore_msg())  # fmt: skip

    async def _on_stop(self, key: str, request: m.StopRequest) -> Message:
        if not self.running:
            return m.StopReply(accepted=False, message=f"run {self.run_id} is not running")
        self.stop_requested = request.reason or f"requested by {request.requester}"
        log.warning("stop requested (%s): the run stops after the next round commit", self.stop_requested)
        return m.StopReply(accepted=True, message=f"run {self.run_id} stops after the next round commit")

    # -- presence ---------------------------------------------------------------------------
    def _required(self) -> set[str]:
        robots = {keys.alive(self.run_id, "robot", rid) for rid in self.order}
        return robots | {keys.alive(self.run_id, "board"), keys.alive(self.run_id, "metrics")}

    async def _watch_presence(self) -> None:
        watch = self.bus.watch_presence(keys.alive_all(self.run_id))
        required = self._required()
        try:
            while True:
                change = await watch.get()
                if change.alive:
                    self.alive.add(change.key)
                    if self.lost_since.pop(change.key, None) is not None:
                        log.info("%s is back", keys.alive_of(change.key).who)
                    if required <= self.alive:
                        self._joined.set()
                    continue
                self.alive.discard(change.key)
                if change.key in required:
                    who = keys.alive_of(change.key)
                    self.lost_since.setdefault(change.key, self._now())
                    if who.role == "robot":  # its slot may be claimed again (a restarted robot)
                        slot = self.order.index(who.name) if who.name in self.order else -1
                        self.claims = {i: s for i, s in self.claims.items() if s != slot}
                    if self.running:
                        log.warning("%s disappeared; waiting up to %.0f s for it to come back",
                                    who.who, self.timeouts.recover_s)  # fmt: skip
        finally:
            watch.close()

    def _check_lost(self, who: list[str] | None = None) -> float:
        """RunFailed when a required participant (of `who`, default all) has been gone longer
        than `recover_s`; returns the extra time to allow the current wait (recover_s if anyone
        is gone now)."""
        now, extra = self._now(), 0.0
        for key in self._required() if who is None else set(who):
            since = self.lost_since.get(key)
            if since is None:
                continue
            extra = self.timeouts.recover_s
            if now - since > self.timeouts.recover_s:
                name = keys.alive_of(key).who
                raise RunFailed(f"{name} disappeared {now - since:.0f} s ago and did not come back")
        return extra

    def _new_join(self, key: str, msg: Message) -> m.RobotJoined | None:
        """A RobotJoined this world acts on: the first announcement of the instance that holds
        the robot's slot (it claimed it from this world, or, after a world restart, the first
        instance to announce for a robot nobody claimed). Any other is counted and ignored: a
        repeat, an instance that holds no slot, a robot speaking on another's key."""
        if not isinstance(msg, m.RobotJoined):
            return None
        rid, iid = msg.robot_id, msg.instance_id
        if keys.robot_of(key) != rid:
            self._reject(key, "wrong_sender", f"RobotJoined of {rid} on {keys.robot_of(key)}'s key")
            return None
        if rid not in self.order:
            self._reject(key, "unknown_robot", f"RobotJoined of {rid}")
            return None
        if iid in self._announced:
            return None  # a repeat (a robot says it again when a Step comes out of sequence)
        if msg.epoch < self.rolled_back_at:
            return None  # said before the run rolled back (a copy still queued): the robot says again
        holder = self.instance_of.get(rid)
        if holder is None:  # this world restarted: the robots of the run are already up
            self.instance_of[rid] = holder = iid
        if iid != holder:
            self._reject(key, "unknown_instance", f"RobotJoined of {rid} from {iid}, not {holder}")
            return None
        self._announced.add(iid)
        if self.running:
            log.warning("%s rejoined (%s) restored to %s %d", rid, iid, msg.stage, msg.round)
        return msg

    async def _wait_for_participants(self) -> None:
        deadline = self._now() + self.timeouts.join_s
        while not self._joined.is_set():
            missing = sorted(keys.alive_of(k).who for k in self._required() - self.alive)
            await self._status("waiting", 0, f"waiting for {', '.join(missing)}")
            if self._now() > deadline:
                raise RunFailed(
                    f"participants missing after {self.timeouts.join_s:.0f} s: {', '.join(missing)}"
                )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._joined.wait(), 1.0)
