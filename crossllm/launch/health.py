"""What the supervisor reads of its children and their folder, beside their exit codes: heartbeats
(a `Liveness` per kind of service), what a failed start-up said (`failure_line`), and the free space
of the run's folder (`free_bytes`, and `space_needed` before a run starts).

The services' side is services/health.py: the heartbeat file, `mark_up`, exit 4 when out of disk.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from shared.config import ExperimentConfig

LOW_SPACE_BYTES = 1 << 20
"""A child that failed while its folder's filesystem had less free than this failed for want of space."""


def free_bytes(folder: Path) -> int:
    """The bytes free for us on `folder`'s filesystem (its nearest existing ancestor's)."""
    path = folder.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


_LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (?P<rest>\S+ (?P<level>[A-Z]+) .*)$")
_MARKER = "--- crossllm: "


def failure_line(text: str) -> str:
    """What a failed incarnation's output says went wrong, without its time stamp: the exception
    line of its last traceback or its last ERROR/CRITICAL log line, whichever came last; else its
    last line. Two failures with the same line (and exit code) failed the same way."""
    found = last = ""
    in_traceback = False
    for raw in text.splitlines():
        line = raw.rstrip()
        if not line.strip() or line.startswith(_MARKER):
            continue
        if line.startswith("Traceback (most recent call last):"):
            in_traceback = True
            continue
        logged = _LOG_LINE.match(line)
        last = logged["rest"] if logged else line
        if in_traceback:
            if not line[0].isspace():
                found, in_traceback = line, False
            continue
        if logged and logged["level"] in ("ERROR", "CRITICAL"):
            found = logged["rest"]
    return found or last


@dataclass(frozen=True)
class Liveness:
    """When a child that is alive counts as hung: its heartbeat file (services/health.py, touched
    every second by its event loop) has not changed for `deadline_s`, or for `first_beat_s` after
    it was started (imports, connecting) before the first beat."""

    deadline_s: float = 20.0
    """Well below the world's 60 s vanish timeout (a hung robot is back before the world gives up
    on it) and above a 12 s SIGSTOP (the nemesis'), which the run survives without a restart."""
    first_beat_s: float = 90.0


SERVICE_LIVENESS = Liveness()
"""Every service the launcher starts: the same deadline (the router's and the stub's beats come
from a thread and from uvicorn's loop; docs/transactions.md)."""
STALL_S = 5.0
"""A supervision pass this much later than the one before (the supervisor itself was stopped or
starved): nobody watched meanwhile, so every heartbeat's silence counts from now."""


# -- free space ------------------------------------------------------------------------------
TICK_ROW_BYTES = 1500
"""A tick's row in the metrics store, ticks.csv and their journals (measured: about 1,130 bytes a
row in a C4 run, SQLite's pages included)."""
LLM_CALL_BYTES = 32 * 1024
"""A policy call in llm_calls.jsonl, llm_transcripts.jsonl and the robot's LLM journal (measured:
about 10 KB)."""
CHECKPOINT_BYTES = 1_500_000
"""One robot checkpoint, its replay buffer preallocated (measured: 0.93 MB with the paper's learner)."""
KEPT_CHECKPOINTS = 6
"""services/robot/recovery.py's KEEP_CHECKPOINTS (not imported: that module brings the learner in)."""
FIXED_BYTES = 8_000_000
"""Logs, records, summaries, the run's small files: a margin of their own."""


def space_needed(cfg: ExperimentConfig) -> int:
    """A conservative estimate of the bytes a run writes: every episode running to T_max, a policy
    call per robot and round, the checkpoints each robot keeps (plus the one being written)."""
    robots, rounds = len(cfg.robots), cfg.rounds
    rows = robots * rounds * cfg.max_ticks * TICK_ROW_BYTES
    calls = robots * rounds * LLM_CALL_BYTES
    checkpoints = robots * (KEPT_CHECKPOINTS + 1) * CHECKPOINT_BYTES
    return rows + calls + checkpoints + FIXED_BYTES


def used_bytes(folder: Path) -> int:
    """The bytes of the files under `folder` (what a resumed run already wrote); 0 if there is none."""
    total = 0
    if folder.is_dir():
        for path in folder.rglob("*"):
            try:
                if path.is_file():
                    total += path.stat().st_size
            except OSError:  # gone meanwhile
                continue
    return total
