"""Child processes of the `crossllm` tool: started in their own process group, stopped by one ladder.

Every service process the tool starts (the launcher's topology, a campaign's router, the local LLM)
is `python -m crossllm.services.<role>` (`service_command`), runs in a new session so that one
signal reaches the service and anything it started, and is stopped by the same ladder: SIGTERM to
every live group, a bounded grace period, then SIGKILL. `Router` is the one way to get a router.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

from crossllm.services.bus.zenoh_bus import router_reachable

STOP_GRACE_S = 5.0
ROUTER_START_S = 20.0

SERVICE_MODULES = {  # role -> the module `python -m` runs (what `crossllm serve ROLE` executes)
    "world": "crossllm.services.world",
    "robot": "crossllm.services.robot",
    "board": "crossllm.services.board",
    "metrics": "crossllm.services.metrics",
    "router": "crossllm.services.router",
    "llm-stub": "crossllm.services.llm_stub",
    "local-llm": "crossllm.services.local_llm",
}


class LaunchFailed(RuntimeError):
    """A service exited with an error, did not come up, or the run did not finish in time."""


def service_command(role: str, *args: str) -> list[str]:
    """The command line of one service process."""
    return [sys.executable, "-m", SERVICE_MODULES[role], *args]


def spawn(argv: Sequence[str], env: Mapping[str, str], log: IO[bytes] | int) -> subprocess.Popen[bytes]:
    """Start one child in its own process group, stdout and stderr into `log` (a file or DEVNULL)."""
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


class Router:
    """A Zenoh router on `endpoint` for as long as the context lasts, started only if none listens
    there yet (then it is shared, and left alone on exit). Entering waits, bounded, until a client
    can connect; a router that exits or does not come up raises LaunchFailed."""

    def __init__(
        self, endpoint: str, log_path: Path | None = None, start_timeout_s: float = ROUTER_START_S
    ) -> None:
        self.endpoint = endpoint
        self.log_path = log_path
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Router:
        if router_reachable(self.endpoint):
            return self
        argv = service_command("router", "--listen", self.endpoint)
        if self.log_path is None:
            self.proc = spawn(argv, os.environ, subprocess.DEVNULL)
        else:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            with self.log_path.open("wb") as log:
                self.proc = spawn(argv, os.environ, log)
        deadline = time.monotonic() + self.start_timeout_s
        while not router_reachable(self.endpoint):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                where = f" (log: {self.log_path})" if self.log_path else ""
                raise LaunchFailed(f"the Zenoh router on {self.endpoint} did not come up{where}")
            time.sleep(0.1)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None:
            stop_processes([proc], grace_s=10.0)
