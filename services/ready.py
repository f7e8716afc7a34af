"""Ready files: a server binds its own port (port 0 = the kernel picks a free one) and reports where
it listens, so that whoever started it never picks a port that someone else takes meanwhile.

A server started with CROSSLLM_READY_FILE=PATH (or its `--ready-file`) writes one JSON object to
PATH once it listens: `{"pid": ..., "endpoints": [...]}` for the Zenoh router, `{"pid": ...,
"url": ...}` for an HTTP server. The file appears whole (written aside, then renamed); a restarted
server writes it again. `wait_ready_file` is the starter's bounded wait for it.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

READY_FILE_ENV = "CROSSLLM_READY_FILE"


class NotReady(RuntimeError):
    """The server did not report its address in time, or exited first; the message says which."""


def write_ready_file(path: str | Path | None, **info: Any) -> None:
    """Report `info` (plus this process's pid) at `path`; nothing when `path` is empty."""
    if not path:
        return
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    temp.write_text(json.dumps({"pid": os.getpid(), **info}), encoding="utf-8")
    os.replace(temp, target)


def wait_ready_file(
    path: Path,
    what: str,
    timeout_s: float,
    running: Callable[[], bool] = lambda: True,
    pid: int | None = None,
) -> dict[str, Any]:
    """The object a server wrote at `path`, waited for at most `timeout_s`; NotReady names `what`
    when the server exited before writing it or the time ran out. With `pid` (the child's), a file
    another process wrote (a server before it, left behind) is not its report: the wait goes on."""
    deadline = time.monotonic() + timeout_s
    stale: object = None
    while True:
        try:
            info = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            info = None
        except (OSError, ValueError) as exc:  # renamed into place whole, so this is not a race
            raise NotReady(f"{what}: its ready file {path} is unreadable ({exc})") from exc
        if isinstance(info, dict):
            if pid is None or info.get("pid") == pid:
                return info
            stale, info = info.get("pid"), None
        if info is not None:
            raise NotReady(f"{what}: its ready file {path} holds {type(info).__name__}, not an object")
        if not running():
            raise NotReady(f"{what} exited before it reported where it listens (ready file {path})")
        if time.monotonic() > deadline:
            other = f"; it holds the report of pid {stale}, not of pid {pid}" if stale is not None else ""
            raise NotReady(
                f"{what} did not report where it listens within {timeout_s:g} s (ready file {path}{other})"
            )
        time.sleep(0.02)
