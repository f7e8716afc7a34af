"""Child processes of the `crossllm` tool: started in their own process group, stopped by one ladder.

Every service process the tool starts (the launcher's topology, a campaign's router, the local LLM)
runs in a new session so that one signal reaches the service and anything it started; stopping is
always the same ladder: SIGTERM to every live group, a bounded grace period, then SIGKILL.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from typing import IO

STOP_GRACE_S = 5.0


def spawn(argv: Sequence[str], env: Mapping[str, str], log: IO[bytes]) -> subprocess.Popen[bytes]:
    """Start one child in its own process group, stdout and stderr into `log`."""
    return subprocess.Popen(
        list(argv), env=dict(env), stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )


def _signal_group(proc: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError):  # already gone
        os.killpg(proc.pid, sig)


def stop_processes(procs: Sequence[subprocess.Popen[bytes]], grace_s: float = STOP_GRACE_S) -> None:
    """The stop ladder: SIGTERM every live group (last started first), wait up to `grace_s` in
    total, SIGKILL what is left, and reap every child (no zombie, no orphan)."""
    for proc in reversed(procs):
        if proc.poll() is None:
            _signal_group(proc, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for proc in procs:
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal_group(proc, signal.SIGKILL)
            proc.wait()
