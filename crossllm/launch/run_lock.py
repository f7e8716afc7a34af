"""One owner per run directory: RUN_DIR/.lock, held (`flock`, exclusive) by the process that runs
the experiment for the run's whole life.

A second run into the same directory, a `--resume` of a run still going, or a campaign cell
pointed at it would otherwise remove or overwrite the live run's metrics store, checkpoints and
logs while it still reports success. The lock is taken before anything in the directory is removed
or written; whoever finds it held is refused at once (`RunDirBusy`, a usage error: exit 2) with the
owner's pid, start time and command line, which the owner writes into the file once it holds it.

The kernel drops a dead owner's flock (SIGKILL included), so a stale lock is taken over with no
clean-up step; the file itself stays (removing it would let two processes lock two inodes of one
path). The descriptor is not inherited by the services the owner starts (Python opens it
non-inheritable): only the owner's own exit releases it. Nested holds in one process (the CLI's
hold, then the launcher's on the same directory) are counted, not re-locked: a second flock of the
same file from another descriptor would refuse its own process.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

LOCK_FILE = ".lock"
_READ_TRIES = 5
"""An owner that has just locked may not have written its details yet: so many reads, 20 ms apart."""

_held: dict[Path, tuple[int, int]] = {}
"""This process's holds: resolved run directory -> (descriptor, depth)."""


class RunDirBusy(ValueError):
    """The run directory is owned by a live run (a usage error: exit 2)."""


def _key(run_dir: Path) -> Path:
    return Path(os.path.abspath(run_dir))


def _owner(path: Path) -> str:
    """The owner's details as written in the lock file, as one phrase."""
    for attempt in range(_READ_TRIES):
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            return f"pid {doc['pid']}, started {doc['started']} ({' '.join(map(str, doc['argv']))})"
        except (OSError, ValueError, KeyError, TypeError):
            if attempt + 1 < _READ_TRIES:
                time.sleep(0.02)
    return "an owner that has not written its pid yet"


def _acquire(run_dir: Path) -> int:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise RunDirBusy(
            f"{run_dir} belongs to a run still going: {_owner(path)}; wait for it to end (or stop it: "
            f"crossllm stop --run-dir {run_dir}), or give another --out"
        ) from None
    except BaseException:
        os.close(fd)
        raise
    doc = {
        "pid": os.getpid(),
        "started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "argv": sys.argv,
    }
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(doc) + "\n").encode(), 0)
    return fd


@contextlib.contextmanager
def owning(run_dir: Path) -> Iterator[None]:
    """Hold `run_dir` (created if missing) for as long as the context lasts; RunDirBusy at once
    when a live process holds it. Re-entrant within one process."""
    key = _key(run_dir)
    if key in _held:
        fd, depth = _held[key]
        _held[key] = (fd, depth + 1)
    else:
        _held[key] = (_acquire(run_dir), 1)
    try:
        yield
    finally:
        fd, depth = _held[key]
        if depth > 1:
            _held[key] = (fd, depth - 1)
        else:
            del _held[key]
            os.close(fd)  # closing drops the flock; the file (now stale) stays


def check_free(run_dir: Path) -> None:
    """RunDirBusy when a live process owns `run_dir` (before removing a directory this process
    does not mean to hold: a campaign cell's finished directory)."""
    if _key(run_dir) in _held or not (run_dir / LOCK_FILE).is_file():
        return
    try:
        fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CLOEXEC)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RunDirBusy(f"{run_dir} belongs to a run still going: {_owner(run_dir / LOCK_FILE)}") from None
    finally:
        os.close(fd)
