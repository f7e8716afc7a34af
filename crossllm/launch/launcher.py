"""Start one experiment as separate OS processes over Zenoh on loopback, the compose topology.

A router (unless one already listens), the HTTP stub LLM (for the stub backend), board, metrics,
world and one robot per roster slot (`topology`); each process logs to RUN_DIR/logs/<name>.log and
RUN_DIR/logs/services.json lists their pids, restarts and exit codes. The launcher supervises
them (a failed service is restarted, processes.RestartPolicy) until the world finished (exit 0) or
stopped at a round commit (exit 3), waits bounded for the others, then stops everything it
started: no orphan on any exit path (SIGKILL included: processes.spawn).

Each service beats a heartbeat file, and one that stops beating is killed and restarted as hung
(processes.Supervisor). A run whose folder's filesystem has less
free than the run needs is refused before anything starts (`check_free_space`); a full disk during
the run stops it at its last commit (DiskFull: a service exited 4, or a write of the launcher's own
failed), resumable once there is space.

A run directory belongs to one run, named by RUN_DIR/run.json (`run_identity`): a fresh run
replaces what an earlier one left there; `resume=True` continues the run of run.json in place (the
metrics store and the checkpoints are kept).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from crossllm import prestart
from crossllm.launch.deadline import run_deadline_s
from crossllm.launch.forkserver import Forkserver, start_method
from crossllm.launch.health import SERVICE_LIVENESS, Liveness, free_bytes, space_needed, used_bytes
from crossllm.launch.processes import (
    EXIT_DONE,
    EXIT_STOPPED,
    ON_FAILURE_5,
    PRIVATE_ENDPOINT,
    ROUTER_START_S,
    SERVICE_MODULES,
    STOP_GRACE_S,
    Child,
    DiskFull,
    LaunchFailed,
    Process,
    RestartPolicy,
    Supervisor,
    describe_exit,
    describe_free,
    service_command,
    spawn,
    stop_processes,
    tail,
)
from crossllm.launch.run_identity import (
    RUN_FILE,
    LocalLlmRecord,
    ResumeError,
    RunIdentity,
    _now,
    clear_previous_run,
    read_run_identity,
    write_run_identity,
)
from crossllm.launch.run_lock import owning
from crossllm.launch.stop import STOP_QUERY_S
from crossllm.launch.topology import (
    LAUNCHER_IDENTITY,
    SUBSCRIBED_FIRST,
    Ros2Export,
    check_grouping,
    check_secure,
    secure_env,
    topology,
)
from crossllm.progress import ProgressDisplay, RunFollower
from services.bus.credentials import SECURE_DIR_ENV, Credentials
from services.bus.signing import KEY_FILE_ENV, KEY_FILE_NAME, create_key_file
from services.bus.zenoh_bus import DEFAULT_ENDPOINT, any_port, router_reachable
from services.local_model import moved_local_endpoint
from services.ready import READY_FILE_ENV, NotReady, wait_ready_file
from services.run_dir import resolved_config_dict
from shared.config import ExperimentConfig
from shared.eval_schedule import check_eval_config

STATUS_FILE = "services.json"
"""In RUN_DIR/logs/: {name: {"pid", "restarts", "exit_codes", "state"}}, for fault injectors."""
TIMELINE_FILE = "launch.json"
"""In RUN_DIR/logs/: when (wall clock, epoch seconds) the tool's code began (`cli`), the launch
began, its router was up, the zygote had imported the service code (`zygote_ready`), each service
was started (`started`: {name: t}), all were, its world exited, the other participants exited and
everything was stopped (bench/fair.py reads it; docs/benchmarks.md has a measured timeline)."""
SERVERS = frozenset({"router", "llm-stub"})
"""Children that serve until stopped; every other one is a participant that ends with the run."""
_ASSIGNED = frozenset({"ROBOT_SLOT", "ROBOT_SLOTS"})
"""What the launcher assigns per service (`topology`): never taken from its own environment, where a
user's ROBOT_SLOTS=0,1,2 (for `crossllm serve robot`) would pin every robot it starts."""
FINISH_GRACE_S = 120.0
"""How long the participants may take to exit once the world finished."""
POLL_S = 0.05
"""The longest a supervision pass waits for news (`Launcher._idle`: a forked child's exit ends it)."""

HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

STUB_START_S = 60.0
"""The stub LLM binding its port, on a loaded machine (measured: about a second)."""
PENDING_STUB_URL = "http://llm-stub.pending/v1"
"""Stands in for the stub's URL in `topology` until the stub reported the port it bound."""


class RunStopped(Exception):
    """The world stopped the run on request at a round commit (exit 3): resumable."""

    def __init__(self, run_id: str, out_dir: Path) -> None:
        super().__init__(
            f"run {run_id} stopped at a round commit; resume with: crossllm run --resume {out_dir}"
        )
        self.run_id = run_id
        self.out_dir = out_dir


class RunInterrupted(Exception):
    """`crossllm run` got SIGTERM, SIGHUP or a second SIGINT: every service was stopped at once."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.exit_code = 128 + signum  # the shell's convention: 143, 129, 130
        super().__init__(f"interrupted by {signal.Signals(signum).name}: every service was stopped")


# -- the launcher ----------------------------------------------------------------------------
class Launcher:
    """The processes of one run under a Supervisor, and the run's end: `run()` supervises until
    the world finished, then waits for the other participants.

    `start(name, role_args, env)` starts `python -m services.<role>`; `start_command`
    takes any command line (tests inject tiny fake services). Every child gets the run id in
    CROSSLLM_RUN_ID (so that a test or fault injector finds all of a run's processes in /proc).
    `on_signal` is a signal handler (see `handling_signals`): SIGINT asks the world to stop at
    the next round commit, a second SIGINT, SIGTERM or SIGHUP stop everything at once."""

    def __init__(
        self,
        out_dir: Path,
        endpoint: str = DEFAULT_ENDPOINT,
        notify: Callable[[str], None] = lambda _: None,
        policy: RestartPolicy = ON_FAILURE_5,
        run_id: str | None = None,
        append_logs: bool = False,
        secure_dir: Path | None = None,
    ) -> None:
        self.out_dir = out_dir
        self.endpoint = endpoint
        self.secure_dir = secure_dir
        self.credentials = Credentials.load(secure_dir, LAUNCHER_IDENTITY) if secure_dir else None
        self.notify = notify
        self.run_id = run_id
        self.append_logs = append_logs
        self.logs = out_dir / "logs"
        self.supervisor = Supervisor(self.logs, policy, notify, self.logs / STATUS_FILE, spawner=self._spawn)
        self.forkserver: Forkserver | None = None
        """The zygote the services are forked from (`use_forkserver`); None: each is spawned afresh."""
        self.finish_grace_s = FINISH_GRACE_S
        self.liveness: Liveness | None = SERVICE_LIVENESS
        """The heartbeat deadline of every service it starts (None: hung ones are not detected)."""
        self._signals: list[int] = []
        self._stop_requested = False
        self._helpers: list[subprocess.Popen[bytes]] = []
        self.run_key_file: Path | None = None  # handed to every child (CROSSLLM_RUN_KEY_FILE)
        self.primary_exited: float | None = None  # when (epoch s) `run`'s primary exited
        self.started: dict[str, float] = {}  # when (epoch s) each child was first started
        self.stopped: dict[str, float] = {}  # when (epoch s) `stop_all` had stopped what

    # starting
    def use_forkserver(self) -> None:
        """Start the zygote now (it imports the service code while the router comes up): from here
        on the services are forked from it (crossllm/launch/forkserver.py)."""
        env = {k: v for k, v in os.environ.items() if k not in _ASSIGNED}
        if self.run_id is not None:  # its children's /proc environ starts as its own
            env["CROSSLLM_RUN_ID"] = self.run_id
        never = frozenset({SERVICE_MODULES["router"]})  # it starts while the zygote still imports
        self.forkserver = Forkserver(self.logs / "zygote.log", env, self.notify, spawned=never)
        self.forkserver.start()

    def _spawn(self, argv: Sequence[str], env: Mapping[str, str], log: IO[bytes]) -> Process:
        if self.forkserver is not None:
            return self.forkserver.spawn(argv, env, log)
        return spawn(argv, env, log)

    def start(self, name: str, args: Sequence[str], env: dict[str, str]) -> Child:
        return self.start_command(name, service_command(*args), env)

    def start_command(self, name: str, argv: Sequence[str], env: dict[str, str]) -> Child:
        inherited = {k: v for k, v in os.environ.items() if k not in _ASSIGNED}
        full_env = {**inherited, **env, "PYTHONUNBUFFERED": "1", **self._key_env()}
        if self.run_id is not None:
            full_env.setdefault("CROSSLLM_RUN_ID", self.run_id)
        child = self.supervisor.start(name, argv, full_env, append=self.append_logs, liveness=self.liveness)
        self.started[name] = time.time()
        return child

    def _key_env(self) -> dict[str, str]:
        """The run key's path for a child (the key itself never goes into env, argv or logs)."""
        return {KEY_FILE_ENV: str(self.run_key_file.resolve())} if self.run_key_file else {}

    def ensure_router(self) -> None:
        """Start a router unless one listens (a router found is shared and left alone; one
        started here is supervised and dies with the launcher); the services retry until it is up.
        An endpoint with port 0 (`tcp/127.0.0.1:0`) is a router of this run's own on a port it
        binds itself: `endpoint` becomes the one it reports, pinned for its restarts."""
        port_zero = any_port(self.endpoint)
        if port_zero or not router_reachable(self.endpoint, self.credentials):
            env = {SECURE_DIR_ENV: str(self.secure_dir.resolve())} if self.secure_dir else {}
            ready = self.logs / "router.ready.json"
            if port_zero:
                ready.unlink(missing_ok=True)
                env[READY_FILE_ENV] = str(ready)
            child = self.start("router", ["router", "--listen", self.endpoint], env)
            if port_zero:
                try:
                    info = wait_ready_file(
                        ready, "the Zenoh router", ROUTER_START_S, lambda: child.popen.poll() is None,
                        pid=child.popen.pid,
                    )  # fmt: skip
                    self.endpoint = str(info["endpoints"][0])
                except (NotReady, KeyError, IndexError) as exc:
                    raise LaunchFailed(f"{exc} (log: {child.log_path})") from exc
                child.argv[child.argv.index("--listen") + 1] = self.endpoint

    def start_subscribed(self, name: str, args: Sequence[str], env: dict[str, str]) -> None:
        """Start the recorder or the ROS 2 bridge and wait (bounded) until it is subscribed (its
        ready file): started before the world, it misses nothing of the run."""
        ready = self.logs / f"{name}.ready.json"
        ready.unlink(missing_ok=True)
        child = self.start(name, args, {**env, READY_FILE_ENV: str(ready)})
        try:
            wait_ready_file(ready, f"the {name}", ROUTER_START_S, lambda: child.popen.poll() is None,
                            pid=child.popen.pid)  # fmt: skip
        except NotReady as exc:
            raise LaunchFailed(f"{exc} (log: {child.log_path})") from exc

    def start_stub(self, seed: int, faults: str, latency_ms: float) -> Callable[[], str]:
        """Start the HTTP stub LLM on a port it binds itself (port 0); the returned function waits
        (bounded) for the port it reports and pins it, so a restarted stub serves the same URL.
        Call it just before the robots start: the other services start meanwhile."""
        ready = self.logs / "llm-stub.ready.json"
        ready.unlink(missing_ok=True)  # a resumed run's, from the stub before
        env = {
            "STUB_HOST": "127.0.0.1",
            "STUB_PORT": "0",
            "STUB_SEED": str(seed),
            "STUB_FAULTS": faults,
            "STUB_LATENCY_MS": str(latency_ms),
            READY_FILE_ENV: str(ready),
        }
        child = self.start("llm-stub", ["llm-stub"], env)

        def url() -> str:
            try:
                info = wait_ready_file(
                    ready, "the stub LLM", STUB_START_S, lambda: child.popen.poll() is None,
                    pid=child.popen.pid,
                )  # fmt: skip
                address = str(info["url"])
            except (NotReady, KeyError) as exc:
                raise LaunchFailed(f"{exc} (log: {child.log_path})") from exc
            child.env["STUB_PORT"] = address.rsplit(":", 1)[1].removesuffix("/v1")
            return address

        return url

    # running
    def participants(self) -> list[Child]:
        return [c for c in self.supervisor.children.values() if c.name not in SERVERS]

    def run(self, timeout_s: float, primary: str = "world") -> int:
        """Supervise until `primary` exited 0 (done) or 3 (stopped), then freeze (no restart after
        that) and wait up to `finish_grace_s` for every other participant to exit cleanly (0; 0 or
        3 after a stop). Returns the primary's exit code; LaunchFailed names what went wrong."""
        sup = self.supervisor
        main = sup.children[primary]
        deadline = time.monotonic() + timeout_s
        while main.exit_code is None:
            self._handle_signals()
            sup.poll()
            if main.exit_code is not None:
                break
            if time.monotonic() > deadline:
                raise LaunchFailed(
                    f"run not finished after {timeout_s:.0f} s (its deadline; --run-timeout sets it): "
                    f"still running: {self._describe_running()}; {primary} log: {tail(main.log_path)}"
                )
            self._idle(POLL_S)
        code = main.exit_code
        self.primary_exited = time.time()
        sup.freeze()
        if code == EXIT_DONE:
            self._stop_done_with()
        self._await_participants(primary, code)
        return code

    def _stop_done_with(self) -> None:
        """Once the world is done no robot calls the LLM again: the stub gets its SIGTERM now, so
        that its exit (~0.1 s: uvicorn looks for it every 0.1 s) overlaps the other participants'
        instead of following them (`stop_all` reaps it). Not after a stop: a robot may be writing
        its next policy when the world stops at a commit."""
        stub = self.supervisor.children.get("llm-stub")
        if stub is not None and stub.state == "running" and stub.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(stub.popen.pid, signal.SIGTERM)

    def _await_participants(self, primary: str, code: int) -> None:
        """Wait up to `finish_grace_s` for the others to exit. The world said done (or stopped)
        only after the exports were written (or the round committed), so a participant that
        exits otherwise, was restarting when the world finished, or does not exit in time loses
        nothing: it is named (and stopped by the caller), not a failure of the run."""
        allowed = {EXIT_DONE} if code == EXIT_DONE else {EXIT_DONE, EXIT_STOPPED}
        deadline = time.monotonic() + self.finish_grace_s
        named: set[str] = set()
        while True:
            self._handle_signals()
            self.supervisor.poll()
            waiting = []
            for child in self.participants():
                if child.exit_code is None:
                    waiting.append(child.name)
                elif child.exit_code not in allowed and child.name not in named:
                    named.add(child.name)
                    self.notify(
                        f"{child.name} exited with {describe_exit(child.exit_code)} after {primary} "
                        f"exited {code}; the run's outputs were complete: {tail(child.log_path)}"
                    )
            if not waiting:
                return
            if time.monotonic() > deadline:
                self.notify(
                    f"{', '.join(waiting)} still running {self.finish_grace_s:.0f} s after {primary} "
                    f"exited {code}: stopped"
                )
                return
            self._idle(POLL_S)

    def _idle(self, timeout_s: float) -> None:
        """Wait for news up to `timeout_s`: a forked child's exit (the zygote's message) ends the
        wait at once; a spawned one's is seen at the next pass."""
        if self.forkserver is not None and self.forkserver.sock is not None:
            self.forkserver.pump(timeout_s)
        else:
            time.sleep(timeout_s)

    def _describe_running(self) -> str:
        parts = []
        for child in self.supervisor.children.values():
            if child.state == "running":
                parts.append(f"{child.name} (pid {child.popen.pid})")
            elif child.state == "backoff":
                parts.append(f"{child.name} (restarting)")
        return ", ".join(parts) or "nothing"

    # signals: the handler only records; the supervision loop acts (never inside the handler)
    def on_signal(self, signum: int, frame: object = None) -> None:
        self._signals.append(signum)

    def _handle_signals(self) -> None:
        while self._signals:
            signum = self._signals.pop(0)
            if signum == signal.SIGINT and not self._stop_requested and self.run_id is not None:
                self._stop_requested = True
                self.notify("stopping at the next round commit; Ctrl-C again to stop now")
                self._ask_world_to_stop()
                continue
            raise RunInterrupted(signum)

    def _ask_world_to_stop(self) -> None:
        """`crossllm stop` as a helper process: no Zenoh session in the supervising process, and
        the loop goes on supervising while it waits for the world's answer (printed by it)."""
        assert self.run_id is not None
        argv = [sys.executable, "-m", "crossllm", "stop", "--run-id", self.run_id,
                "--connect", self.endpoint, "--timeout", str(STOP_QUERY_S)]  # fmt: skip
        try:
            out: int | None = sys.stderr.fileno()  # its answer beside the launcher's own lines
        except (AttributeError, OSError, ValueError):  # stderr replaced by something without a file
            out = None
        who = secure_env(self.secure_dir, LAUNCHER_IDENTITY) if self.secure_dir else {}
        env = {**os.environ, **who, "PYTHONUNBUFFERED": "1", **self._key_env()}
        self._helpers.append(spawn(argv, env, out))

    def stop_all(self, grace_s: float = STOP_GRACE_S) -> None:
        self.supervisor.stop_all(grace_s)
        self.stopped["children_stopped"] = time.time()
        stop_processes(self._helpers, grace_s=1.0)
        if self.forkserver is not None:
            self.forkserver.close()
            self.stopped["zygote_closed"] = time.time()


@contextlib.contextmanager
def handling_signals(launcher: Launcher) -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP go to `launcher.on_signal` for as long as the context lasts
    (main thread only: elsewhere Python cannot set handlers, and the defaults stay)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, launcher.on_signal) for sig in HANDLED_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


# -- one run ---------------------------------------------------------------------------------
def check_free_space(cfg: ExperimentConfig, out_dir: Path) -> None:
    """Refuse (DiskFull) a run whose folder's filesystem has less free than the run still needs:
    `space_needed` less what the folder already holds (a resumed run's rounds)."""
    need = space_needed(cfg) - used_bytes(out_dir)
    try:
        free = free_bytes(out_dir)
    except OSError:
        return  # cannot tell: the run's own writes will say
    if free < need:
        raise DiskFull(
            out_dir,
            f"{out_dir}'s filesystem has {describe_free(out_dir)} and this run needs about "
            f"{need / 1e6:.0f} MB: free space or choose another --out (nothing was started)",
        )


def launch_distributed(cfg: ExperimentConfig, run_id: str, out_dir: Path, endpoint: str = PRIVATE_ENDPOINT,
                       timeout_s: float | None = None, notify: Callable[[str], None] = lambda _: None,
                       *, resume: bool = False, handle_signals: bool = False,
                       policy: RestartPolicy = ON_FAILURE_5, secure_dir: Path | None = None,
                       progress: ProgressDisplay | None = None, local_llm: LocalLlmRecord | None = None,
                       robots_per_process: int = 1, ros2: Ros2Export | None = None,
                       record: bool = False,
                       ) -> dict[str, Any]:  # fmt: skip
    """Run one configuration as supervised processes; returns the summary the metrics service wrote.

    A run directory belongs to one run: a fresh run replaces an earlier run's outputs in `out_dir`
    (and `notify` says so) and writes run.json; with `resume` nothing is removed and the run of
    run.json goes on (same run id, same configuration). `timeout_s` defaults to
    `run_deadline_s(cfg)`. With `handle_signals` (the CLI, main thread) SIGINT asks the world to
    stop at the next commit and SIGTERM, SIGHUP or a second SIGINT raise RunInterrupted. A world
    that stopped on request (exit 3) raises RunStopped; any failure raises LaunchFailed.

    With `secure_dir` (`crossllm secure init`) the router is the profile's (mTLS, usrpwd, ACL), the
    endpoint must be tls/, and every service runs as its own identity (SecureProfileError when the
    profile does not fit the run: another run id, a robot without an identity).

    With `progress` the run's Zenoh traffic feeds that display live (a bar, or a line per round).

    `robots_per_process` > 1 runs that many robots in each robot process (`topology`); `ros2`
    adds the ROS 2 bridge (docs/ros2.md).

    With `record` a recorder writes RUN_DIR/recording.mcap (services/recorder.py); it is up and
    subscribed (its ready file) before any other service starts.

    `local_llm` names the local LLM server that `cfg`'s endpoint points at (run.json keeps it).
    Resuming such a run needs the server started for the resumption: `cfg` is then the recorded
    configuration with its endpoint moved from the old server's URL to the new one."""
    launched = time.time()
    check_eval_config(cfg)  # the world would refuse it only once its process is up
    check_grouping(robots_per_process, secure_dir)
    if secure_dir is not None:
        check_secure(secure_dir, cfg, run_id, endpoint)
    with owning(out_dir):  # before anything there is removed or written (run_lock)
        identity = _identity(cfg, run_id, out_dir, notify, resume, local_llm)
        check_free_space(cfg, out_dir)
        write_run_identity(out_dir, identity)
        launcher = Launcher(out_dir, endpoint, notify, policy, run_id=run_id, append_logs=resume,
                            secure_dir=secure_dir)  # fmt: skip
        # a fresh key for every launch (a resumption restarts every process): 0600 from the start
        launcher.run_key_file = create_key_file(out_dir / KEY_FILE_NAME)
        config_file = out_dir / "logs" / "world-config.json"
        config_file.parent.mkdir(parents=True, exist_ok=True)
        config_file.write_text(json.dumps(resolved_config_dict(cfg)), encoding="utf-8")
        deadline = run_deadline_s(cfg) if timeout_s is None else timeout_s
        marks = {"cli": prestart.ENTERED, "launch": launched}
        with handling_signals(launcher) if handle_signals else contextlib.nullcontext():
            try:
                if start_method() == "fork":
                    launcher.use_forkserver()
                launcher.ensure_router()
                marks["router_up"] = time.time()
                endpoint = launcher.endpoint  # resolved, when it had port 0
                write_run_identity(out_dir, dataclasses.replace(identity, endpoint=endpoint))
                notify(f"Zenoh router {endpoint} (follow the run: crossllm watch --run-dir {out_dir})")
                stub_url = None
                if cfg.llm.backend == "stub":
                    stub_url = launcher.start_stub(cfg.seed, cfg.llm.stub_faults, cfg.llm.stub_latency_ms)
                address = None  # the stub's URL, waited for when the first robot starts
                placeholder = PENDING_STUB_URL if stub_url else None
                for spec in topology(cfg, run_id, config_file, out_dir, endpoint, placeholder, secure_dir,
                                     robots_per_process, ros2, record):  # fmt: skip
                    env = spec.env
                    if stub_url is not None and env.get("LLM_STUB_URL") == PENDING_STUB_URL:
                        address = address or stub_url()
                        env = {**env, "LLM_STUB_URL": address}
                    if spec.name in SUBSCRIBED_FIRST:
                        launcher.start_subscribed(spec.name, spec.args, env)
                        continue
                    launcher.start(spec.name, spec.args, env)
                marks["services_started"] = time.time()
                following = (
                    RunFollower(endpoint, run_id, progress.progress, progress, launcher.credentials)
                    if progress is not None and progress.mode != "quiet"
                    else contextlib.nullcontext()
                )
                with following:
                    code = launcher.run(deadline)
                marks["participants_exited"] = time.time()
            finally:
                launcher.stop_all()
                marks["stopped"] = time.time()
                _write_timeline(out_dir / "logs" / TIMELINE_FILE, marks, launcher)
        if code == EXIT_STOPPED:
            stopped = RunStopped(run_id, out_dir)
            notify(str(stopped))
            raise stopped
        try:
            doc = json.loads((out_dir / "summary.json").read_text())
            summary: dict[str, Any] = doc["configurations"][cfg.config]
        except (OSError, ValueError, KeyError) as exc:
            where = out_dir / "summary.json"
            raise LaunchFailed(f"the run finished but {where} is missing or incomplete: {exc}") from exc
        return summary


def _write_timeline(path: Path, marks: dict[str, float], launcher: Launcher) -> None:
    """RUN_DIR/logs/launch.json (TIMELINE_FILE); best effort: a full disk loses it, not the run."""
    server = launcher.forkserver
    forked = server is not None and server.failed is None
    doc: dict[str, Any] = {**marks, **launcher.stopped, "start": "fork" if forked else "spawn",
                           "started": launcher.started}  # fmt: skip
    if server is not None and server.ready_at is not None:
        doc["zygote_ready"] = server.ready_at
    if launcher.primary_exited is not None:
        doc["world_exited"] = launcher.primary_exited
    with contextlib.suppress(OSError):
        path.write_text(json.dumps(doc), encoding="utf-8")


def _identity(cfg: ExperimentConfig, run_id: str, out_dir: Path, notify: Callable[[str], None], resume: bool,
              local_llm: LocalLlmRecord | None) -> RunIdentity:  # fmt: skip
    """The run identity `out_dir` gets (its owner holds it): with `resume` the recorded run's,
    checked against this one; else a new run's, once what an earlier run left there is removed."""
    if resume:
        previous = read_run_identity(out_dir)
        if previous.run_id != run_id:
            raise ResumeError(f"{out_dir} belongs to run {previous.run_id}, not {run_id}")
        expected = previous.config
        if previous.local_llm is not None:
            if local_llm is None:
                gone = previous.local_llm.base_url
                raise ResumeError(
                    f"run {run_id} talks to a local LLM server that is gone ({gone}, {out_dir / RUN_FILE}); "
                    f"resume it with crossllm run --resume {out_dir}, which starts one"
                )
            expected = moved_local_endpoint(expected, previous.local_llm.base_url, local_llm.base_url)
        if resolved_config_dict(expected) != resolved_config_dict(cfg):
            raise ResumeError(f"run {run_id} was started with another configuration ({out_dir / RUN_FILE})")
        identity = RunIdentity(run_id, cfg, previous.started, (*previous.resumed, _now()), local_llm)
        notify(f"resuming run {run_id} in {out_dir} ({len(identity.resumed)}. resumption)")
        return identity
    removed = clear_previous_run(out_dir)
    if removed:
        finished = "summary.json" in removed
        what = "a finished run" if finished else "an unfinished run"
        notify(f"{out_dir} held {what}: replaced ({', '.join(removed)} removed)")
    return RunIdentity(run_id, cfg, _now(), local_llm=local_llm)
