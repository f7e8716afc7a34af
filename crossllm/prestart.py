"""What `crossllm run` starts before it imports anything else: the forkserver's zygote.

The zygote (services/zygote.py) imports every service module (~1 CPU-s); the tool itself imports
about as much before it can launch anything. Started first, from the top of `crossllm.cli`, the
zygote imports on the second core while the tool imports on the first, instead of after it; the
launcher adopts it (crossllm/launch/forkserver.py, `take`). Only a distributed `crossllm run`
prestarts one (not --in-process, --help, CROSSLLM_START=spawn, or an import of the package by a
test); one that is never adopted exits with the tool (its socket closes; PR_SET_PDEATHSIG).

This module imports only the standard library: it runs before the rest of the tool is imported.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO

START_ENV = "CROSSLLM_START"
"""`fork` (the default on Linux: the forkserver) or `spawn` (a fresh interpreter per service)."""
ENV_ROOM = 32 * 1024
"""Bytes reserved in the zygote's environment for a child's (what /proc/<pid>/environ shows)."""
TITLE_ROOM = 2048
"""Bytes reserved in the zygote's command line for a child's (what /proc/<pid>/cmdline shows)."""
_PR_SET_PDEATHSIG = 1
ENTERED = time.time()
"""When the tool's code began (this module is its first): RUN_DIR/logs/launch.json's `cli` mark."""

Zygote = tuple["subprocess.Popen[bytes]", socket.socket]
_prestarted: Zygote | None = None


def _prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn: Callable[..., int] = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return fn


_PRCTL = _prctl()  # looked up once, here: the child between fork and exec should do as little as it can


def die_with(parent: int) -> Callable[[], None]:
    """A preexec_fn: SIGKILL this child when the thread that started it dies. If the parent is
    already gone (it died between fork and prctl), die now rather than live on as an orphan."""

    def preexec() -> None:
        if _PRCTL is not None:
            _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)

    return preexec


def start_method(env: Mapping[str, str] | None = None) -> str:
    """`fork` or `spawn` (CROSSLLM_START; `fork` on Linux unless told otherwise)."""
    value = (os.environ if env is None else env).get(START_ENV, "").strip().lower()
    if value in ("", "fork"):
        return "fork" if sys.platform.startswith("linux") else "spawn"
    if value == "spawn":
        return "spawn"
    raise ValueError(f"{START_ENV}={value!r}: choose fork or spawn")


def spawn_zygote(env: Mapping[str, str], log: IO[bytes] | int | None) -> Zygote:
    """`python -m services.zygote` with one end of a SEQPACKET socket pair (returned: the other),
    in its own session, SIGKILLed when this process's calling thread dies."""
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    full = {**env, "PYTHONUNBUFFERED": "1", "CROSSLLM_ZYGOTE_PAD": "x" * ENV_ROOM}
    argv = [
        sys.executable,
        "-m",
        "services.zygote",
        "--fd",
        str(theirs.fileno()),
        "--title-room",
        "x" * TITLE_ROOM,
    ]
    try:
        proc = subprocess.Popen(
            argv, env=full, stdout=log, stderr=subprocess.STDOUT if log is not None else None,
            stdin=subprocess.DEVNULL, start_new_session=True, pass_fds=[theirs.fileno()],
            preexec_fn=die_with(os.getpid()),
        )  # fmt: skip
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    return proc, ours


def wanted(argv: Sequence[str]) -> bool:
    """Whether this command line is a distributed `crossllm run` that will fork its services."""
    if len(argv) < 2 or argv[1] != "run" or Path(argv[0]).name not in ("crossllm", "__main__.py"):
        return False
    if any(a in ("--in-process", "--help", "-h") for a in argv[2:]):
        return False
    try:
        return start_method() == "fork"
    except ValueError:
        return False  # the launcher reports it


def prestart(argv: Sequence[str] | None = None) -> None:
    """Start the zygote now when this process is a distributed `crossllm run` (see the module)."""
    global _prestarted
    if _prestarted is not None or not wanted(sys.argv if argv is None else argv):
        return
    try:  # the zygote's output (a failed import) goes to the tool's stderr
        _prestarted = spawn_zygote(os.environ, None)
    except OSError:
        _prestarted = None  # the launcher starts one itself


def take() -> Zygote | None:
    """The prestarted zygote, once (the first launch of this process adopts it)."""
    global _prestarted
    zygote, _prestarted = _prestarted, None
    return zygote
