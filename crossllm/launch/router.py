"""`Router`: the one way to get a Zenoh router process (a run's own on a free port, or a shared one)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile
import time
from pathlib import Path

from crossllm.launch.processes import (
    PRIVATE_ENDPOINT,
    ROUTER_START_S,
    LaunchFailed,
    service_command,
    spawn,
    stop_processes,
)
from services.bus.zenoh_bus import any_port, router_reachable
from services.ready import READY_FILE_ENV, NotReady, wait_ready_file


class Router:
    """A Zenoh router on `endpoint` for as long as the context lasts. With a fixed port it is
    started only if none listens there yet (then it is shared, and left alone on exit). With port
    0 (`tcp/127.0.0.1:0`, the default) the router binds a free port itself and reports it in a
    ready file: `endpoint` is then the resolved one, and nobody else's. Entering waits, bounded,
    until a client can connect; a router that exits or does not come up raises LaunchFailed."""

    def __init__(
        self, endpoint: str = PRIVATE_ENDPOINT, log_path: Path | None = None,
        start_timeout_s: float = ROUTER_START_S,
    ) -> None:  # fmt: skip
        self.endpoint = endpoint
        self.log_path = log_path
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Router:
        port_zero = any_port(self.endpoint)
        if not port_zero and router_reachable(self.endpoint):
            return self
        with contextlib.ExitStack() as scratch:
            argv = service_command("router", "--listen", self.endpoint)
            env = dict(os.environ)
            env.pop(READY_FILE_ENV, None)
            ready = None
            if port_zero:
                ready = Path(scratch.enter_context(tempfile.TemporaryDirectory(prefix="crossllm-router-")))
                ready = ready / "ready.json"
                env[READY_FILE_ENV] = str(ready)
            if self.log_path is None:
                self.proc = spawn(argv, env, subprocess.DEVNULL)
            else:
                self.log_path.parent.mkdir(parents=True, exist_ok=True)
                with self.log_path.open("wb") as log:
                    self.proc = spawn(argv, env, log)
            proc = self.proc
            where = f" (log: {self.log_path})" if self.log_path else ""
            deadline = time.monotonic() + self.start_timeout_s
            if ready is not None:
                try:
                    info = wait_ready_file(
                        ready, f"the Zenoh router on {self.endpoint}", self.start_timeout_s,
                        running=lambda: proc.poll() is None, pid=proc.pid,
                    )  # fmt: skip
                    self.endpoint = str(info["endpoints"][0])
                except (NotReady, KeyError, IndexError, TypeError) as exc:
                    self.stop()
                    raise LaunchFailed(f"the Zenoh router did not come up: {exc}{where}") from exc
        while not router_reachable(self.endpoint):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise LaunchFailed(f"the Zenoh router on {self.endpoint} did not come up{where}")
            time.sleep(0.1)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None:
            stop_processes([proc], grace_s=10.0)
