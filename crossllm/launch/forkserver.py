"""The launcher's side of the forkserver (services/zygote.py): services forked, not started afresh.

`Forkserver.spawn` is a `processes.Spawner`: a service command (`python -m services.<role>` of a
role the zygote preloads) is forked by the zygote, which imported the service code once; anything
else (the router, which imports only zenoh; a test's fake service; the zygote gone) is
`processes.spawn`. The process it returns (`ForkedProcess`) behaves as a subprocess.Popen for the
supervisor and the stop ladder (`pid`, `poll`, `wait`, `returncode`): its pid is the service's own
(services.json lists it; the nemesis signals it), its process group its own, its exit code the one
the zygote reaped and reported.

No process outlives the launcher: the zygote is spawned with PR_SET_PDEATHSIG (`processes.spawn`'s
rule) and each child it forks with its own PR_SET_PDEATHSIG, so a SIGKILLed launcher takes the zygote
and the zygote its children. `CROSSLLM_START=spawn` turns the forkserver off (every service a fresh
interpreter, as before); compose and Kubernetes never use it (`crossllm serve ROLE`).
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from crossllm import prestart
from crossllm.launch.processes import Process, spawn
from crossllm.prestart import start_method

__all__ = ["ForkedProcess", "Forkserver", "start_method"]

ZYGOTE_START_S = 120.0
"""The zygote importing every service module on a loaded machine (measured idle: about 1 s)."""
REPLY_S = 30.0
"""A fork request's answer (a fork of the zygote takes milliseconds)."""
KILLED = -9
"""The exit code of a forked child whose zygote died: the kernel SIGKILLed it (PR_SET_PDEATHSIG)."""


class ForkedProcess:
    """One child of the zygote, as the supervisor sees a Popen."""

    def __init__(self, server: Forkserver, pid: int, argv: Sequence[str]) -> None:
        self.server = server
        self.pid = pid
        self.args = list(argv)
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.server.pump(0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            left = 1.0 if deadline is None else deadline - time.monotonic()
            if left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            self.server.pump(min(left, 1.0))
        return self.returncode


class Forkserver:
    """The zygote of one run: `start()` adopts the prestarted one or spawns it (it imports while the
    launcher goes on), the first `spawn` of a service waits for it (bounded), `close()` ends it
    after the services."""

    def __init__(self, log_path: Path, env: Mapping[str, str], notify: Callable[[str], None] = lambda _: None,
                 adopt: bool = True, spawned: frozenset[str] = frozenset()) -> None:  # fmt: skip
        self.log_path: Path | None = log_path
        """The zygote's output (None: a prestarted one's goes to the tool's stderr)."""
        self.adopt = adopt
        self.spawned = spawned
        """`python -m` modules always spawned, without waiting for the zygote's imports (the router:
        it imports only zenoh, and every other service waits for it)."""
        self.env = dict(env)
        self.notify = notify
        self.proc: subprocess.Popen[bytes] | None = None
        self.sock: socket.socket | None = None
        self.forks: frozenset[str] | None = None
        self.ready_at: float | None = None
        """When (epoch s) the zygote had imported the service code and served its first request."""
        self.failed: str | None = None
        """Why the zygote is not used (it did not come up, or died); services are then spawned."""
        self._children: dict[int, ForkedProcess] = {}
        self._replies: dict[int, dict[str, Any]] = {}
        self._next_id = 0
        self._lock = threading.RLock()

    def start(self) -> None:
        """Adopt the zygote `crossllm run` prestarted (crossllm/prestart.py), or spawn one."""
        adopted = prestart.take() if self.adopt else None
        if adopted is not None and adopted[0].poll() is None:
            self.proc, self.sock = adopted
            self.log_path = None
            return
        if adopted is not None:
            adopted[1].close()
        assert self.log_path is not None
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("wb") as log:
            self.proc, self.sock = prestart.spawn_zygote(self.env, log)

    # the socket
    def _handle(self, doc: dict[str, Any]) -> None:
        if "ready" in doc:
            self.forks = frozenset(str(m) for m in doc.get("forks", []))
            self.ready_at = float(doc.get("at", time.time()))
        elif "exited" in doc:
            child = self._children.pop(int(doc["exited"]), None)
            if child is not None:
                child.returncode = int(doc["code"])
        elif doc.get("id") is not None:
            self._replies[int(doc["id"])] = doc

    def _gone(self, why: str) -> None:
        """The zygote is gone: its children were SIGKILLed with it (their PR_SET_PDEATHSIG)."""
        if self.failed is None:
            self.failed = why
            self.notify(f"the forkserver {why}; services start as fresh interpreters from now on")
        for child in self._children.values():
            child.returncode = KILLED
        self._children.clear()
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def pump(self, timeout: float) -> None:
        """Read what the zygote sent (waiting up to `timeout` for the first message)."""
        with self._lock:
            wait = timeout
            while self.sock is not None:
                readable, _, _ = select.select([self.sock], [], [], wait)
                if not readable:
                    return
                try:
                    data = self.sock.recv(1 << 20)
                except OSError as exc:
                    data = b""
                    why = f"socket failed ({exc})"
                else:
                    why = self._exit_text()
                if not data:
                    self._gone(why)
                    return
                self._handle(json.loads(data))
                wait = 0.0

    def _exit_text(self) -> str:
        code = self.proc.poll() if self.proc is not None else None
        where = f"; log: {self.log_path}" if self.log_path else ""
        return f"exited (code {code}{where})" if code is not None else f"closed its socket{where}"

    def _await(self, what: str, done: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if self.sock is None:
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                self._gone(f"did not answer ({what}) within {timeout_s:.0f} s")
                self.kill()
                return False
            self.pump(min(left, 0.5))
        return True

    # the spawner
    def handles(self, argv: Sequence[str]) -> bool:
        """Whether `argv` is `python -m <a module the zygote forks> ...`."""
        if len(argv) < 3 or argv[0] != sys.executable or argv[1] != "-m" or argv[2] in self.spawned:
            return False
        return self.sock is not None

    def spawn(self, argv: Sequence[str], env: Mapping[str, str], log: IO[bytes] | int | None) -> Process:
        """The service forked by the zygote, or (not a forked role, no zygote) spawned afresh."""
        if not self.handles(argv) or not self._await(
            "its imports", lambda: self.forks is not None, ZYGOTE_START_S
        ):
            return spawn(argv, env, log)
        assert self.forks is not None
        if argv[2] not in self.forks:
            return spawn(argv, env, log)
        with self._lock:
            self._next_id += 1
            ident = self._next_id
            request = {"op": "spawn", "id": ident, "argv": list(argv), "env": dict(env), "cwd": os.getcwd()}
            fd = log if isinstance(log, int) else (log.fileno() if log is not None else None)
            fds = [fd] if fd is not None and fd >= 0 else []
            try:
                assert self.sock is not None
                socket.send_fds(self.sock, [json.dumps(request).encode()], fds)
            except OSError as exc:
                self._gone(f"refused a request ({exc})")
                return spawn(argv, env, log)
        if not self._await(f"fork of {argv[2]}", lambda: ident in self._replies, REPLY_S):
            return spawn(argv, env, log)
        reply = self._replies.pop(ident)
        if "pid" not in reply:
            self.notify(f"the forkserver could not fork {argv[2]} ({reply.get('error')}); spawning it")
            return spawn(argv, env, log)
        child = ForkedProcess(self, int(reply["pid"]), argv)
        with self._lock:
            self._children[child.pid] = child
        return child

    def close(self, grace_s: float = 5.0) -> None:
        """Close the socket (the zygote SIGKILLs any child left and exits), reap it (bounded)."""
        with self._lock:
            if self.sock is not None:
                self.sock.close()
                self.sock = None
        if self.proc is not None:
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.kill()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
