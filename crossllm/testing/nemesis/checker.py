"""The nemesis' checker: a run's exports against the reference's, row by row by key.

records.csv, ticks.csv and llm_calls.jsonl are matched by `KEY_FIELDS` (then the occurrence among
equal keys), `latency_ms` ignored and the run id column mapped to the reference's. A row of
llm_calls that differs only in `retries` / `http_status` is a "retried call" (the stub was down and
the robot retried; the reply is the same), counted apart, not as a differing row.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

LATENCY_FIELDS = frozenset({"latency_ms"})
RETRY_FIELDS = frozenset({"retries", "http_status"})
KEY_FIELDS = {  # how the checker matches rows: these fields, then the occurrence among equal keys
    "records.csv": ("robot_id", "round"),
    "ticks.csv": ("robot_id", "round", "tick"),
    "llm_calls.jsonl": ("robot_id", "round", "stage"),
}
Row = dict[str, Any]


# -- the checker ------------------------------------------------------------------------------------
@dataclass
class FileDiff:
    """One export file against the reference: rows matched by key (`KEY_FIELDS`)."""

    name: str
    present: bool
    reference_rows: int
    rows: int
    differing: int = 0
    missing: int = 0
    extra: int = 0
    retried: int = 0
    examples: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.present and self.differing == self.missing == self.extra == 0


def read_rows(path: Path) -> list[Row]:
    if path.suffix == ".jsonl":
        return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    with path.open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def _keyed(rows: Iterable[Row], key_fields: Sequence[str]) -> dict[tuple[Any, ...], Row]:
    seen: dict[tuple[Any, ...], int] = {}
    out = {}
    for row in rows:
        base = tuple(str(row.get(f)) for f in key_fields)
        seen[base] = seen.get(base, -1) + 1
        out[(*base, seen[base])] = row
    return out


def compare_rows(
    name: str, reference: list[Row], rows: list[Row], *, run_ids: tuple[str, str] | None = None,
    tolerate_retries: bool = False,
) -> FileDiff:  # fmt: skip
    """Rows differing (latency aside), missing and extra; `run_ids` = (run's, reference's) id."""
    diff = FileDiff(name, True, len(reference), len(rows))
    if run_ids is not None:
        rows = [{**r, "run_id": run_ids[1]} if r.get("run_id") == run_ids[0] else r for r in rows]
    key_fields = KEY_FIELDS.get(name, ())
    want, got = _keyed(reference, key_fields), _keyed(rows, key_fields)
    diff.missing = len(want.keys() - got.keys())
    diff.extra = len(got.keys() - want.keys())
    for key in sorted(want.keys() & got.keys(), key=str):
        a, b = want[key], got[key]
        fields = sorted({f for f in a.keys() | b.keys() if a.get(f) != b.get(f)} - LATENCY_FIELDS)
        if not fields:
            continue
        if tolerate_retries and set(fields) <= RETRY_FIELDS:
            diff.retried += 1
            continue
        diff.differing += 1
        if len(diff.examples) < 5:
            changes = ", ".join(f"{f} {a.get(f)!r} -> {b.get(f)!r}" for f in fields[:3])
            diff.examples.append(f"{name} {'/'.join(map(str, key[:-1]))}: {changes}")
    for label, keys in (("missing", want.keys() - got.keys()), ("extra", got.keys() - want.keys())):
        for key in sorted(keys, key=str)[: max(0, 5 - len(diff.examples))]:
            diff.examples.append(f"{name} {'/'.join(map(str, key[:-1]))}: {label}")
    return diff


def compare_file(
    name: str, reference_dir: Path, run_dir: Path, *, run_ids: tuple[str, str] | None = None,
    tolerate_retries: bool = False,
) -> FileDiff:  # fmt: skip
    reference = read_rows(reference_dir / name)
    if not (run_dir / name).exists():
        return FileDiff(name, False, len(reference), 0, missing=len(reference), examples=[f"{name}: absent"])
    rows = read_rows(run_dir / name)
    return compare_rows(name, reference, rows, run_ids=run_ids, tolerate_retries=tolerate_retries)


def check_run(
    reference_dir: Path, run_dir: Path, *, run_ids: tuple[str, str] | None = None,
    tolerate_retries: bool = False,
) -> list[FileDiff]:  # fmt: skip
    """Every compared export (`KEY_FIELDS`) of `run_dir` against `reference_dir`."""
    return [
        compare_file(name, reference_dir, run_dir, run_ids=run_ids, tolerate_retries=tolerate_retries)
        for name in KEY_FIELDS
    ]
