"""A service's health as its supervisor sees it: a heartbeat file, and "out of disk" as an exit.

The supervising launcher has no Zenoh session (crossllm/launch/launcher.py), so it cannot ask a
service whether it is alive. Instead, with CROSSLLM_HEARTBEAT_FILE=PATH (the launcher sets it per
child), the service's event loop touches PATH every `BEAT_S` (`heartbeat`): a blocked loop or a
SIGSTOPped process stops touching it, and the supervisor kills and restarts a service whose file
has not changed for its deadline. The file says `starting` until the service called `mark_up()`
(it joined its run), then `up`: a failure before that is a start-up failure, which the supervisor
does not retry when it repeats (crossllm/launch/processes.py).

A full filesystem is not a crash to retry: `is_disk_full` recognises it in an exception chain
(ENOSPC or EDQUOT, SQLite's "database or disk is full"), and `watch_log_writes` notices a log line
that could not be written (logging would otherwise swallow it). Either way the service ends with
its own exit code (services/runtime.py: 4), and the launcher stops the run at its last commit.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import sys
import threading
from pathlib import Path

HEARTBEAT_ENV = "CROSSLLM_HEARTBEAT_FILE"
BEAT_S = 1.0
"""How often a service's event loop touches its heartbeat file."""
STARTING, UP = "starting", "up"
_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
_FULL_TEXTS = ("database or disk is full", "no space left on device", "disk quota exceeded")


def is_disk_full(exc: BaseException) -> bool:
    """Whether `exc`, what caused it or what it was raised while handling, says the disk is full
    (an exception group's members too)."""
    seen: set[int] = set()
    todo: list[BaseException] = [exc]
    while todo and len(seen) < 64:  # a chain is short; the bound only guards against a cycle
        current = todo.pop()
        if id(current) in seen:
            continue
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in _FULL_ERRNOS:
            return True
        if any(text in str(current).lower() for text in _FULL_TEXTS):
            return True
        if isinstance(current, BaseExceptionGroup):
            todo.extend(current.exceptions)
        todo.extend(e for e in (current.__cause__, current.__context__) if e is not None)
    return False


class _State:
    up = False
    disk_full: str | None = None  # what failed first, once the disk was found full
    changed: asyncio.Event | None = None
    loop: asyncio.AbstractEventLoop | None = None  # the heartbeat's: `changed` is set in it


_state = _State()


def mark_up() -> None:
    """This service is in its run now (a robot joined, the world has its robots): a later failure
    is not a start-up failure. Written to the heartbeat file at the next beat."""
    _state.up = True


def note_disk_full(what: str) -> None:
    """Something of this service could not be written for want of space (the first one is kept)."""
    if _state.disk_full is None:
        _state.disk_full = what
    if _state.changed is not None and _state.loop is not None:  # a log line of any thread
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: nobody waits
            _state.loop.call_soon_threadsafe(_state.changed.set)


def disk_full() -> str | None:
    """What could not be written, once the disk was found full; else None."""
    return _state.disk_full


def watch_log_writes() -> None:
    """A log line the root logger's handlers could not write for want of space notes the disk full
    (logging would print a traceback to stderr, the same full file, and go on); any other write
    error keeps logging's own handling."""
    for handler in logging.getLogger().handlers:
        if getattr(handler, "_crossllm_watched", False):
            continue
        original = handler.handleError

        def handle_error(record: logging.LogRecord, original: object = original) -> None:
            exc = sys.exc_info()[1]
            if exc is not None and is_disk_full(exc):
                note_disk_full(f"a log write failed: {exc}")
                return
            original(record)  # type: ignore[operator]

        handler.handleError = handle_error  # type: ignore[method-assign]
        handler._crossllm_watched = True  # type: ignore[attr-defined]


def _beat(path: Path) -> None:
    """Touch `path`, its content the service's state (rewritten only when it changes). Best effort:
    a beat that cannot be written is a missed beat, and the supervisor's deadline is many beats."""
    state = UP if _state.up else STARTING
    try:
        if path.read_text(encoding="utf-8") == state:
            os.utime(path)
            return
    except (OSError, UnicodeDecodeError):
        pass
    with contextlib.suppress(OSError):
        path.write_text(state, encoding="utf-8")


def beat_in_thread(path: str | Path | None, stop: threading.Event, every_s: float = BEAT_S) -> None:
    """Touch `path` every `every_s` from a daemon thread until `stop` is set (nothing when `path` is
    empty): for a process whose work runs in threads not its own (the router's are Zenoh's), so a
    beat tells that the process runs (not SIGSTOPped), not that Zenoh inside it does."""
    if not path:
        return
    target = Path(path)

    def beat() -> None:
        while not stop.is_set():
            _beat(target)
            stop.wait(every_s)

    threading.Thread(target=beat, name="heartbeat", daemon=True).start()


async def heartbeat(path: str | Path | None, every_s: float = BEAT_S) -> str:
    """Touch `path` every `every_s` (nothing to touch when it is empty) until the disk was found
    full; returns what could not be written then. Runs beside a service's work (runtime.run_main)."""
    _state.changed, _state.loop = asyncio.Event(), asyncio.get_running_loop()
    target = Path(path) if path else None
    while _state.disk_full is None:
        if target is not None:
            _beat(target)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(_state.changed.wait(), every_s)
    return _state.disk_full
