"""What the nemesis sees of a run: its processes (found in /proc by the run id in their
environment), signals to them, and the world's log as it grows (`LogTail`)."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import re
import signal
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from crossllm.launch import SERVICE_MODULES

ROUND_STARTS = re.compile(r"\bround (\d+) starts\b")
ROLLOUT_DONE = re.compile(r"\bround (\d+) rollout done\b")
RUN_DONE = re.compile(r"\brun \S+ done\b")


# -- finding a run's processes ----------------------------------------------------------------------
def _proc_strings(pid: int, what: str) -> list[str] | None:
    try:
        data = Path(f"/proc/{pid}/{what}").read_bytes()
    except OSError:
        return None
    return [part.decode(errors="replace") for part in data.split(b"\0") if part]


def pids_of_run(run_id: str) -> list[int]:
    """Every live process whose environment carries CROSSLLM_RUN_ID=run_id (zombies have none)."""
    marker = f"CROSSLLM_RUN_ID={run_id}"
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and marker in (_proc_strings(int(entry.name), "environ") or []):
            pids.append(int(entry.name))
    return sorted(pids)


def _is_service(pid: int, run_id: str, role: str, slot: int | None) -> bool:
    env = _proc_strings(pid, "environ") or []
    if f"CROSSLLM_RUN_ID={run_id}" not in env:
        return False
    if slot is not None and f"ROBOT_SLOT={slot}" not in env:
        return False
    return SERVICE_MODULES[role] in (_proc_strings(pid, "cmdline") or [])


def service_pids(run_dir: Path, run_id: str, name: str, role: str, slot: int | None = None) -> list[int]:
    """The pid of one service: from the launcher's RUN_DIR/logs/services.json ({name: {"pid": ...}})
    when it names a live process of that run and role, else by scanning /proc for the run id, the
    module in the command line and, for a robot, its ROBOT_SLOT."""
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        pid = int(json.loads((run_dir / "logs" / "services.json").read_text())[name]["pid"])
        if _is_service(pid, run_id, role, slot):
            return [pid]
    return [pid for pid in pids_of_run(run_id) if _is_service(pid, run_id, role, slot)]


def signal_all(pids: Iterable[int], sig: signal.Signals) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


# -- watching the world's log -----------------------------------------------------------------------
def line_time(line: str, default: float) -> float:
    """The wall time a log line was written (logging's asctime), else `default`."""
    try:
        return dt.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    except ValueError:
        return default


@dataclass
class LogTail:
    """The lines of a log file as they come, across truncation or replacement (a restarted service
    may reopen its log): (wall time written, line)."""

    path: Path
    lines: list[tuple[float, str]] = field(default_factory=list)
    _offset: int = 0
    _inode: int = -1
    _partial: bytes = b""

    def poll(self) -> None:
        try:
            stat = self.path.stat()
        except FileNotFoundError:
            return
        if stat.st_ino != self._inode or stat.st_size < self._offset:
            self._inode, self._offset, self._partial = stat.st_ino, 0, b""
        if stat.st_size == self._offset:
            return
        with self.path.open("rb") as handle:
            handle.seek(self._offset)
            data = self._partial + handle.read()
        self._offset += len(data) - len(self._partial)
        *complete, self._partial = data.split(b"\n")
        now = time.time()
        texts = [c.decode(errors="replace") for c in complete]
        self.lines += [(line_time(text, now), text) for text in texts]

    def first(self, pattern: re.Pattern[str], after: float = 0.0, group: str | None = None) -> float | None:
        for written, text in self.lines:
            found = pattern.search(text)
            if found and written >= after and (group is None or found.group(1) == group):
                return written
        return None

    def where(self) -> str:
        """Where the world is, from its last progress line."""
        for _, text in reversed(self.lines):
            if found := ROUND_STARTS.search(text):
                return f"round {found.group(1)} rollout"
            if found := ROLLOUT_DONE.search(text):
                return f"boundary after round {found.group(1)}"
            if RUN_DONE.search(text):
                return "after the world finished"
        return "before round 1"


def progress_after(tail: LogTail, after: float) -> float | None:
    """The world's next progress after `after`: a round start or the run's end (see the module doc)."""
    found = [t for t in (tail.first(ROUND_STARTS, after), tail.first(RUN_DONE, after)) if t is not None]
    return min(found) if found else None


def reap(run_id: str) -> list[int]:
    """SIGKILL whatever of the run is still alive (SIGCONT too: nothing stays stopped); its pids."""
    left = pids_of_run(run_id)
    signal_all(left, signal.SIGCONT)
    signal_all(left, signal.SIGKILL)
    return left
