"""Child processes of the `crossllm` tool: started one way, supervised one way, stopped by one ladder.

Every service process the tool starts (the launcher's topology, a campaign's router, the local LLM)
is `python -m services.<role>` (`service_command`) started by `spawn`: in a new session, so
that one signal reaches the service and anything it started, and with PR_SET_PDEATHSIG = SIGKILL on
Linux, so that it dies with the tool even when the tool is SIGKILLed (no orphan on any exit path).
`stop_processes` is the stop ladder: SIGTERM to every live group, a bounded grace period, SIGKILL.

`Supervisor` restarts a child that failed, like compose's `restart: on-failure:5` and a Kubernetes
Job's pod failure policy: exit 0 (done), 2 (bad arguments or configuration), 3 (stopped on
request at a round commit) and 4 (out of disk: the run stops, `DiskFull`) are final, anything else
(1, a signal, 130) is restarted with the same command and environment, with exponential backoff,
at most `max_restarts` times per child. Two more rules: a child with a `Liveness` whose heartbeat
file stopped changing for its deadline is hung (alive, not progressing: SIGSTOPped, a blocked
event loop) and is killed and restarted like a crashed one; a child that fails at start-up twice in
a row the same way (exit code and error line, `failure_line`) is not retried again.
`Router` (crossllm/launch/router.py) is the one way to get a router; crossllm/launch/forkserver.py
is a spawner that forks services from one process that imported their code (services/zygote.py).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal, Protocol

from crossllm.launch.health import LOW_SPACE_BYTES, STALL_S, Liveness, failure_line, free_bytes
from crossllm.prestart import die_with
from services.health import HEARTBEAT_ENV, UP

STOP_GRACE_S = 5.0
ROUTER_START_S = 60.0
"""A router process binding its port, on a loaded machine (measured: about a second)."""
PRIVATE_ENDPOINT = "tcp/127.0.0.1:0"
"""A run's (or a campaign's) own router on a free loopback port: what it uses unless told to join
a shared one (`--endpoint`, CROSSLLM_ENDPOINT), so that it never meets someone else's run."""

SERVICE_MODULES = {  # role -> the module `python -m` runs (what `crossllm serve ROLE` executes)
    "world": "services.world",
    "robot": "services.robot",
    "board": "services.board",
    "metrics": "services.metrics",
    "router": "services.router",
    "llm-stub": "services.llm_stub",
    "local-llm": "services.local_llm",
    "keygen": "services.keygen",
    "ros2-bridge": "services.ros2_bridge",
    "recorder": "services.recorder",
}

# services/runtime.py's final codes: done, usage, stopped, out of disk, a failure no restart mends
EXIT_DONE, EXIT_USAGE, EXIT_STOPPED, EXIT_DISK_FULL, EXIT_FATAL = 0, 2, 3, 4, 5
FINAL_EXITS = frozenset({EXIT_DONE, EXIT_USAGE, EXIT_STOPPED, EXIT_DISK_FULL, EXIT_FATAL})


class LaunchFailed(RuntimeError):
    """A service exited with an error, did not come up, or the run did not finish in time."""


class DiskFull(LaunchFailed):
    """The run's folder is full (a service exited 4, or a write of the launcher's failed with
    ENOSPC): the run stopped at its last commit, and resumes once there is space."""

    def __init__(self, folder: Path, message: str | None = None) -> None:
        self.folder = folder
        super().__init__(
            message
            or f"{folder}'s filesystem is full ({describe_free(folder)}): free space and resume with "
            f"crossllm run --resume {folder}"
        )


def describe_free(folder: Path) -> str:
    """`3 MB free` (or `free space unknown`)."""
    try:
        return f"{free_bytes(folder) / 1e6:.0f} MB free"
    except OSError:
        return "free space unknown"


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
class Process(Protocol):
    """What the supervisor and the stop ladder use of a child: a subprocess.Popen, or a service
    the forkserver forked (crossllm/launch/forkserver.py's ForkedProcess)."""

    pid: int
    returncode: Any

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...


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
        preexec_fn=die_with(os.getpid()),
    )


def describe_exit(code: int) -> str:
    """`code 1`, or `code -9 (SIGKILL)` for a child killed by a signal (as in "exited with ...")."""
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"code {code} ({signal.Signals(-code).name})"
    return f"code {code}"


def _signal_group(proc: Process, sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):  # already gone
        os.killpg(proc.pid, sig)


def stop_processes(procs: Sequence[Process], grace_s: float = STOP_GRACE_S) -> None:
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
    popen: Process
    state: State = "running"
    restarts: int = 0
    exit_codes: list[int] = field(default_factory=list)
    restart_at: float = 0.0
    """When the pending restart is due (state `backoff`), on the supervisor's clock."""
    liveness: Liveness | None = None
    beat_file: Path | None = None
    beat_mtime: float | None = None
    """The heartbeat file's mtime when last seen changing (None: no beat of this incarnation yet)."""
    beat_at: float = 0.0
    """When this incarnation last beat (or was started), on the supervisor's clock."""
    hung: str | None = None
    """Why this incarnation was killed as hung (None: it was not)."""
    hangs: int = 0
    log_offset: int = 0
    """Where this incarnation's output begins in the log."""
    startup_failure: tuple[int, str] | None = None
    """The exit code and error line of the last incarnation, when it failed at start-up."""

    @property
    def exit_code(self) -> int | None:
        """The last exit code once the child exited for good (no restart pending), else None."""
        return self.exit_codes[-1] if self.state == "exited" else None

    def observe_beat(self, now: float) -> None:
        """Note a beat when the heartbeat file changed since it was last seen."""
        if self.beat_file is None:
            return
        try:
            mtime = self.beat_file.stat().st_mtime
        except OSError:  # not written yet
            return
        if mtime != self.beat_mtime:
            self.beat_mtime, self.beat_at = mtime, now

    def silent_for(self, now: float) -> float | None:
        """How long this incarnation has not beaten, once that is past its deadline; else None."""
        if self.liveness is None:
            return None
        limit = self.liveness.deadline_s if self.beat_mtime is not None else self.liveness.first_beat_s
        silent = now - self.beat_at
        return silent if silent > limit else None

    def was_up(self) -> bool:
        """Whether this incarnation said it joined its run (services/health.py's `mark_up`)."""
        if self.beat_file is None:
            return False
        try:
            return self.beat_file.read_text(encoding="utf-8") == UP
        except (OSError, UnicodeDecodeError):
            return False

    def output(self, limit: int = 64 * 1024) -> str:
        """This incarnation's output (its last `limit` bytes)."""
        try:
            with self.log_path.open("rb") as log:
                size = log.seek(0, os.SEEK_END)
                log.seek(max(self.log_offset, size - limit))
                return log.read().decode(errors="replace")
        except OSError:
            return ""


Spawner = Callable[[Sequence[str], Mapping[str, str], IO[bytes]], Process]


def kill_group(proc: Process) -> None:
    """SIGKILL a child's process group (a SIGSTOPped one too)."""
    _signal_group(proc, signal.SIGKILL)


class Supervisor:
    """Starts named children, restarts those that fail (see RestartPolicy), and records them in
    `status_file` (JSON `{name: {"pid", "restarts", "hangs", "exit_codes", "state"}}`, replaced
    atomically on every start, exit and restart) so that a fault injector finds the current pids.

    `poll()` is one non-blocking supervision pass; call it in a loop. A child's log is
    `log_dir/<name>.log`; a restart appends to it (the earlier incarnations' output is kept) after
    a line saying which restart it is and why. A child started with a `Liveness` gets its heartbeat
    file `log_dir/<name>.beat` (in CROSSLLM_HEARTBEAT_FILE) and is killed when it is hung.

    A child that exits 4 (out of disk), or fails while `log_dir`'s filesystem has less than
    LOW_SPACE_BYTES free, raises DiskFull naming `log_dir`'s parent (the run's folder). A status
    file that cannot be written is said once (`notify`), and supervision goes on without it.
    `spawner` and `kill` are the process side (tests give fakes)."""

    def __init__(
        self,
        log_dir: Path,
        policy: RestartPolicy = ON_FAILURE_5,
        notify: Callable[[str], None] = lambda _: None,
        status_file: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        spawner: Spawner = spawn,
        kill: Callable[[Process], None] = kill_group,
    ) -> None:
        self.log_dir = log_dir
        self.policy = policy
        self.notify = notify
        self.status_file = status_file
        self.clock = clock
        self.spawner = spawner
        self.kill = kill
        self.children: dict[str, Child] = {}
        self.restarting = True
        self.status_error: str | None = None
        self.out_of_disk = False
        """Set once DiskFull was raised: the run is stopping, a status file it cannot write is no news."""
        self._last_pass: float | None = None

    def start(
        self, name: str, argv: Sequence[str], env: Mapping[str, str], append: bool = False,
        liveness: Liveness | None = None,
    ) -> Child:  # fmt: skip
        """Start `name` (its log replaced, or appended to with `append`, as a resumed run does)."""
        if name in self.children:
            raise ValueError(f"a child named {name!r} was already started")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        env = dict(env)
        beat_file = None
        if liveness is not None:
            beat_file = self.log_dir / f"{name}.beat"
            env[HEARTBEAT_ENV] = str(beat_file)
        with log_path.open("ab" if append else "wb") as log:
            offset = log.tell()
            popen = self._spawn(argv, env, log, beat_file)
        child = Child(name, list(argv), env, log_path, popen, liveness=liveness, beat_file=beat_file,
                      beat_at=self.clock(), log_offset=offset)  # fmt: skip
        self.children[name] = child
        self.write_status()
        return child

    def _spawn(
        self, argv: Sequence[str], env: Mapping[str, str], log: IO[bytes], beat_file: Path | None
    ) -> Process:
        if beat_file is not None:  # an earlier incarnation's beats are not this one's
            with contextlib.suppress(OSError):
                beat_file.unlink(missing_ok=True)
        return self.spawner(argv, env, log)

    def poll(self) -> list[Child]:
        """Note the children that exited since the last pass, schedule the restart of each that
        failed (or fail: exit 2, restarts used up, the same start-up failure twice), kill the hung
        ones, start the restarts that are due. Returns the children that exited for good in this
        pass. Once `freeze()` was called nothing restarts, nothing is killed and nothing raises:
        the caller judges the exit codes."""
        now = self.clock()
        stalled = self._last_pass is not None and now - self._last_pass > STALL_S
        self._last_pass = now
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
                self._check_liveness(child, now, stalled)
                continue
            child.exit_codes.append(code)
            changed = True
            if code in FINAL_EXITS or not self.restarting:
                child.state = "exited"
                ended.append(child)
                if self.restarting:
                    self._final(child, code)
                continue
            self._judge_failure(child, code)
            if child.restarts >= self.policy.max_restarts:
                child.state = "exited"
                self.write_status()
                raise LaunchFailed(
                    f"{child.name} exited with {self._why(child, code)} after {child.restarts} "
                    f"restarts, its limit: {tail(child.log_path)}"
                )
            delay = self.policy.backoff_s(child.restarts + 1)
            child.state, child.restart_at = "backoff", now + delay
            self.notify(
                f"{child.name} {self._why(child, code, verb=True)}: restart "
                f"{child.restarts + 1}/{self.policy.max_restarts} in {delay:.1f} s"
            )
        if changed:
            self.write_status()
        return ended

    def _final(self, child: Child, code: int) -> None:
        if code == EXIT_USAGE:
            self.write_status()
            raise LaunchFailed(
                f"{child.name} exited with code 2 (bad arguments or configuration; not "
                f"restarted): {tail(child.log_path)}"
            )
        if code == EXIT_FATAL:
            self.write_status()
            raise LaunchFailed(
                f"{child.name} stopped the run (exit 5: a failure no restart mends; not restarted): "
                f"{tail(child.log_path)}"
            )
        if code == EXIT_DISK_FULL:
            self._out_of_disk()

    def _judge_failure(self, child: Child, code: int) -> None:
        """Raise when a failure is not worth a restart: for want of space, or the same start-up
        failure as the incarnation before."""
        with contextlib.suppress(OSError):
            if free_bytes(self.log_dir) < LOW_SPACE_BYTES:
                child.state = "exited"
                self._out_of_disk()
        if code <= 0 or child.hung is not None or child.was_up():
            child.startup_failure = None  # killed, hung, or in its run: not a start-up failure
            return
        failure = (code, failure_line(child.output()))
        if failure == child.startup_failure:
            child.state = "exited"
            self.write_status()
            raise LaunchFailed(
                f"{child.name} failed the same way at two starts in a row ({describe_exit(code)}: "
                f"{failure[1]}); not restarted again (log: {child.log_path})"
            )
        child.startup_failure = failure

    def _out_of_disk(self) -> None:
        self.out_of_disk = True
        self.write_status()
        raise DiskFull(self.log_dir.parent)

    def _why(self, child: Child, code: int, verb: bool = False) -> str:
        """How an incarnation ended: `code 1`, or `code -9 (SIGKILL), hung: ...` (with `verb`:
        `exited with code 1`, or `was hung (...) and killed`)."""
        if child.hung is None:
            return f"exited with {describe_exit(code)}" if verb else describe_exit(code)
        return f"was hung ({child.hung}) and killed" if verb else f"{describe_exit(code)}, hung: {child.hung}"

    def _check_liveness(self, child: Child, now: float, stalled: bool) -> None:
        """Kill `child` when it is hung (its exit is then noted and restarted like a crash)."""
        if child.liveness is None or child.hung is not None or not self.restarting:
            return
        if stalled:
            child.beat_at = now
        child.observe_beat(now)
        silent = child.silent_for(now)
        if silent is None:
            return
        first = child.beat_mtime is None
        child.hung = f"no heartbeat for {silent:.0f} s" + (" since it started" if first else "")
        child.hangs += 1
        self.kill(child.popen)

    def _restart(self, child: Child) -> None:
        child.restarts += 1
        why = self._why(child, child.exit_codes[-1], verb=True)
        with child.log_path.open("ab") as log:
            with contextlib.suppress(OSError):  # a full disk: the marker is lost, the restart is not
                log.write(
                    f"--- crossllm: restart {child.restarts}/{self.policy.max_restarts} of "
                    f"{child.name}, which {why} ---\n".encode()
                )
                log.flush()
            child.log_offset = log.tell()
            child.popen = self._spawn(child.argv, child.env, log, child.beat_file)
        child.state, child.hung = "running", None
        child.beat_mtime, child.beat_at = None, self.clock()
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
        return {c.name: self._status_of(c) for c in self.children.values()}

    @staticmethod
    def _status_of(c: Child) -> dict[str, Any]:
        return {"pid": c.popen.pid, "restarts": c.restarts, "hangs": c.hangs, "exit_codes": c.exit_codes,
                "state": c.state}  # fmt: skip

    def write_status(self) -> None:
        """Replace the status file; when that fails (a full disk) say so once and go on without it."""
        if self.status_file is None:
            return
        temp = self.status_file.with_name(f".{self.status_file.name}.{os.getpid()}.tmp")
        try:
            self.status_file.parent.mkdir(parents=True, exist_ok=True)
            temp.write_text(json.dumps(self.status(), indent=1), encoding="utf-8")
            os.replace(temp, self.status_file)  # a reader never sees half a file
        except OSError as exc:
            with contextlib.suppress(OSError):
                temp.unlink(missing_ok=True)
            if self.status_error is None and not self.out_of_disk:
                self.status_error = exc.strerror or str(exc)
                self.notify(f"cannot write {self.status_file} ({self.status_error}); supervising without it")
            return
        if self.status_error is not None:
            self.status_error = None
            self.notify(f"{self.status_file} is written again")
