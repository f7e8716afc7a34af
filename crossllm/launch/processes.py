"""Child processes of the `crossllm` tool: started one way, supervised one way, stopped by one ladder.

Every service process the tool starts (the launcher's topology, a campaign's router, the local LLM)
is `python -m services.<role>` (`service_command`) started by `spawn`: in a new session, so
that one signal reaches the service and anything it started, and with PR_SET_PDEATHSIG = SIGKILL on
Linux, so that it dies with the tool even when the tool is SIGKILLed (no orphan on any exit path).
`stop_processes` is the stop ladder: SIGTERM to every live group, a bounded grace period, SIGKILL.

`Supervisor` restarts a child that failed, like compose's `restart: on-failure:5` and a Kubernetes
Job's pod failure policy: exit 0 (done), 2 (bad arguments or configuration) and 3 (stopped on
request at a round commit) are final, anything else (1, a signal, 130) is restarted with the same
command and environment, with exponential backoff, at most `max_restarts` times per child.
`Router` is the one way to get a router.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

from services.bus.zenoh_bus import any_port, router_reachable
from services.ready import READY_FILE_ENV, NotReady, wait_ready_file

STOP_GRACE_S = 5.0
ROUTER_START_S = 60.0
"""A router process binding its port, on a loaded machine (measured: about a second)."""

SERVICE_MODULES = {  # role -> the module `python -m` runs (what `crossllm serve ROLE` executes)
    "world": "services.world",
    "robot": "services.robot",
    "board": "services.board",
    "metrics": "services.metrics",
    "router": "services.router",
    "llm-stub": "services.llm_stub",
    "local-llm": "services.local_llm",
    "keygen": "services.keygen",
}

EXIT_DONE, EXIT_USAGE, EXIT_STOPPED, EXIT_CONFLICT = 0, 2, 3, 4  # runtime.py's codes never restarted
FINAL_EXITS = frozenset({EXIT_DONE, EXIT_USAGE, EXIT_STOPPED, EXIT_CONFLICT})


class LaunchFailed(RuntimeError):
    """A service exited with an error, did not come up, or the run did not finish in time."""


def service_command(role: str, *args: str) -> list[str]:
    """The command line of one service process."""
    return [sys.executable, "-m", SERVICE_MODULES[role], *args]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for a server that cannot bind port 0
    itself and report it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- starting and stopping -------------------------------------------------------------------
_PR_SET_PDEATHSIG = 1


def _prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn: Callable[..., int] = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return fn


_PRCTL = _prctl()  # looked up once, here: the child between fork and exec should do as little as it can


def _die_with(parent: int) -> Callable[[], None]:
    """A preexec_fn: SIGKILL this child when the thread that started it dies. If the parent is
    already gone (it died between fork and prctl), die now rather than live on as an orphan."""

    def preexec() -> None:
        if _PRCTL is not None:
            _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)

    return preexec


def spawn(
    argv: Sequence[str], env: Mapping[str, str], log: IO[bytes] | int | None
) -> subprocess.Popen[bytes]:
    """Start one child in its own process group, stdout and stderr into `log` (a file, DEVNULL, or
    None: this process's own),
    killed by the kernel when this process dies (Linux; the death signal fires when the *thread*
    that spawned it ends, so spawn from the main thread or another thread that lives as long)."""
    return subprocess.Popen(
        list(argv),
        env=dict(env),
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=_die_with(os.getpid()),
    )


def describe_exit(code: int) -> str:
    """`code 1`, or `code -9 (SIGKILL)` for a child killed by a signal (as in "exited with ...")."""
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"code {code} ({signal.Signals(-code).name})"
    return f"code {code}"


def _signal_group(proc: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):  # already gone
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


def tail(path: Path, lines: int = 5) -> str:
    """The last lines of a log, on one line (for failure messages)."""
    try:
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return "(no log)"


# -- supervision -----------------------------------------------------------------------------
@dataclass(frozen=True)
class RestartPolicy:
    """On-failure restarts: the `restart: on-failure:5` of docker-compose.yml, the pod failure
    policy of deploy/k8s/, and the launcher's."""

    max_restarts: int = 5
    """Restarts per child over the whole run; the next failure fails the run."""
    first_backoff_s: float = 0.5
    """Wait before the first restart; doubles with each restart of the same child."""
    max_backoff_s: float = 8.0

    def backoff_s(self, restart: int) -> float:
        """The wait before restart number `restart` (1-based): 0.5, 1, 2, 4, 8, 8, ... s."""
        return min(self.max_backoff_s, self.first_backoff_s * 2.0 ** (restart - 1))


ON_FAILURE_5 = RestartPolicy()
"""The default: up to 5 restarts per child, after 0.5, 1, 2, 4, 8 s."""

State = Literal["running", "backoff", "exited"]


@dataclass
class Child:
    """One supervised child: its command and environment (the same on every restart), the
    process of its current incarnation and what became of the earlier ones."""

    name: str
    argv: list[str]
    env: dict[str, str]
    log_path: Path
    popen: subprocess.Popen[bytes]
    state: State = "running"
    restarts: int = 0
    exit_codes: list[int] = field(default_factory=list)
    restart_at: float = 0.0
    """When the pending restart is due (state `backoff`), on the supervisor's clock."""

    @property
    def exit_code(self) -> int | None:
        """The last exit code once the child exited for good (no restart pending), else None."""
        return self.exit_codes[-1] if self.state == "exited" else None


class Supervisor:
    """Starts named children, restarts those that fail (see RestartPolicy), and records them in
    `status_file` (JSON `{name: {"pid", "restarts", "exit_codes", "state"}}`, replaced atomically
    on every start, exit and restart) so that a fault injector finds the current pids.

    `poll()` is one non-blocking supervision pass; call it in a loop. A child's log is
    `log_dir/<name>.log`; a restart appends to it (the earlier incarnations' output is kept) after
    a line saying which restart it is and why."""

    def __init__(
        self,
        log_dir: Path,
        policy: RestartPolicy = ON_FAILURE_5,
        notify: Callable[[str], None] = lambda _: None,
        status_file: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.log_dir = log_dir
        self.policy = policy
        self.notify = notify
        self.status_file = status_file
        self.clock = clock
        self.children: dict[str, Child] = {}
        self.restarting = True

    def start(self, name: str, argv: Sequence[str], env: Mapping[str, str], append: bool = False) -> Child:
        """Start `name` (its log replaced, or appended to with `append`, as a resumed run does)."""
        if name in self.children:
            raise ValueError(f"a child named {name!r} was already started")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        with log_path.open("ab" if append else "wb") as log:
            popen = spawn(argv, env, log)
        child = Child(name, list(argv), dict(env), log_path, popen)
        self.children[name] = child
        self.write_status()
        return child

    def poll(self) -> list[Child]:
        """Note the children that exited since the last pass, schedule the restart of each that
        failed (or fail: exit 2, restarts used up), start the restarts that are due. Returns the
        children that exited for good in this pass. Once `freeze()` was called nothing restarts
        and nothing raises: the caller judges the exit codes."""
        now = self.clock()
        ended: list[Child] = []
        changed = False
        for child in self.children.values():
            if child.state == "backoff":
                if now >= child.restart_at:
                    self._restart(child)
                continue
            if child.state == "exited":
                continue
            code = child.popen.poll()
            if code is None:
                continue
            child.exit_codes.append(code)
            changed = True
            if code in FINAL_EXITS or not self.restarting:
                child.state = "exited"
                ended.append(child)
                if code == EXIT_USAGE and self.restarting:
                    raise LaunchFailed(
                        f"{child.name} exited with code 2 (bad arguments or configuration; not "
                        f"restarted): {tail(child.log_path)}"
                    )
                if code == EXIT_CONFLICT and self.restarting:
                    raise LaunchFailed(
                        f"{child.name} exited with code 4 (two conflicting authentic messages; not "
                        f"restarted): {tail(child.log_path)}"
                    )
                continue
            if child.restarts >= self.policy.max_restarts:
                child.state = "exited"
                self.write_status()
                raise LaunchFailed(
                    f"{child.name} exited with {describe_exit(code)} after {child.restarts} restarts, "
                    f"its limit: {tail(child.log_path)}"
                )
            delay = self.policy.backoff_s(child.restarts + 1)
            child.state, child.restart_at = "backoff", now + delay
            self.notify(
                f"{child.name} exited with {describe_exit(code)}: restart "
                f"{child.restarts + 1}/{self.policy.max_restarts} in {delay:.1f} s"
            )
        if changed:
            self.write_status()
        return ended

    def _restart(self, child: Child) -> None:
        child.restarts += 1
        with child.log_path.open("ab") as log:
            why = describe_exit(child.exit_codes[-1])
            log.write(
                f"--- crossllm: restart {child.restarts}/{self.policy.max_restarts} of {child.name}, "
                f"which exited with {why} ---\n".encode()
            )
            log.flush()
            child.popen = spawn(child.argv, child.env, log)
        child.state = "running"
        self.write_status()

    def freeze(self) -> None:
        """No more restarts (the run is over): a pending restart is dropped, its child has exited."""
        self.restarting = False
        for child in self.children.values():
            if child.state == "backoff":
                child.state = "exited"
        self.write_status()

    def running(self) -> list[Child]:
        return [c for c in self.children.values() if c.state == "running" and c.popen.poll() is None]

    def stop_all(self, grace_s: float = STOP_GRACE_S) -> None:
        """The stop ladder on every child still running (a child in backoff is not restarted)."""
        self.freeze()
        live = [c for c in self.children.values() if c.state == "running"]
        stop_processes([c.popen for c in live], grace_s)
        for child in live:
            child.state = "exited"
            if child.popen.returncode is not None:
                child.exit_codes.append(child.popen.returncode)
        self.write_status()

    def status(self) -> dict[str, dict[str, Any]]:
        return {
            c.name: {"pid": c.popen.pid, "restarts": c.restarts, "exit_codes": c.exit_codes, "state": c.state}
            for c in self.children.values()
        }

    def write_status(self) -> None:
        if self.status_file is None:
            return
        self.status_file.parent.mkdir(parents=True, exist_ok=True)
        temp = self.status_file.with_name(f".{self.status_file.name}.{os.getpid()}.tmp")
        temp.write_text(json.dumps(self.status(), indent=1), encoding="utf-8")
        os.replace(temp, self.status_file)  # a reader never sees half a file


# -- the router ------------------------------------------------------------------------------
class Router:
    """A Zenoh router on `endpoint` for as long as the context lasts. With a fixed port it is
    started only if none listens there yet (then it is shared, and left alone on exit). With port
    0 (`tcp/127.0.0.1:0`, the default) the router binds a free port itself and reports it in a
    ready file: `endpoint` is then the resolved one, and nobody else's. Entering waits, bounded,
    until a client can connect; a router that exits or does not come up raises LaunchFailed."""

    def __init__(
        self, endpoint: str = "tcp/127.0.0.1:0", log_path: Path | None = None,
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
