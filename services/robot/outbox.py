"""The robot's outbox: rows sent to metrics and re-sent until acknowledged (at-least-once delivery)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from contracts import messages as m
from contracts.registry import decode, encode
from contracts.rows import RowMessage, row_id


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
