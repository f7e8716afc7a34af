"""What a flood sent (`FloodReport`): counts by kind, key pattern and mutation, as a table or JSON."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from crossllm.testing.nemesis.flood.vocabulary import MB


# -- the report ---------------------------------------------------------------------------------------
@dataclass
class FloodReport:
    """What a flood sent: by kind, by key pattern, by mutation; query replies; bytes; time."""

    sent: int = 0
    bytes_sent: int = 0
    by_kind: Counter[str] = field(default_factory=Counter)
    by_pattern: Counter[str] = field(default_factory=Counter)
    by_mutation: Counter[str] = field(default_factory=Counter)
    query_ok: int = 0  # replies with a message (valid-shaped queries)
    query_err: int = 0  # error replies, or none at all (the queryable rejected the request)
    captured: int = 0  # real messages seen on the run's keys
    skipped: int = 0  # schedule slots without a captured message to replay or mutate
    elapsed_s: float = 0.0
    started_at: float = 0.0  # wall clock (time.time()) of the first and the last message
    finished_at: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "sent": self.sent, "bytes_sent": self.bytes_sent, "elapsed_s": round(self.elapsed_s, 3),
            "started_at": self.started_at, "finished_at": self.finished_at,
            "rate_per_s": round(self.sent / self.elapsed_s, 1) if self.elapsed_s else 0.0,
            "captured": self.captured, "skipped": self.skipped, "query_ok": self.query_ok,
            "query_err": self.query_err, "by_kind": dict(sorted(self.by_kind.items())),
            "by_pattern": dict(sorted(self.by_pattern.items())),
            "by_mutation": dict(sorted(self.by_mutation.items())),
        }  # fmt: skip

    def table(self) -> str:
        lines = [
            f"sent {self.sent} hostile messages ({self.bytes_sent / MB:.1f} MB) in {self.elapsed_s:.1f} s; "
            f"captured {self.captured} real ones; query replies: {self.query_ok} ok, {self.query_err} errors"
        ]
        for title, counts in (("kind", self.by_kind), ("key pattern", self.by_pattern),
                              ("mutation", self.by_mutation)):  # fmt: skip
            lines.append(f"by {title}:")
            lines += [f"  {name:<28} {n:>7}" for name, n in sorted(counts.items())]
        return "\n".join(lines)
