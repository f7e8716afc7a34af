"""Start one experiment as separate OS processes over Zenoh on loopback, the compose topology.

A router (unless one already listens), the HTTP stub LLM (for the stub backend), board, metrics,
world and one robot per roster slot; each process logs to RUN_DIR/logs/<name>.log and
RUN_DIR/logs/services.json lists their pids, restarts and exit codes. The launcher supervises
them (a failed service is restarted, processes.RestartPolicy) until the world finished (exit 0) or
stopped at a round commit (exit 3), waits bounded for the others, then stops everything it
started: no orphan on any exit path (SIGKILL included: processes.spawn).

A run directory belongs to one run, named by RUN_DIR/run.json (run id, resolved configuration,
start time): a fresh run replaces what an earlier one left there; `resume=True` continues the
run of run.json in place (the metrics store and the checkpoints are kept).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from contracts import keys
from contracts import messages as m
from crossllm.processes import (
    EXIT_DONE,
    EXIT_STOPPED,
    ON_FAILURE_5,
    ROUTER_START_S,
    STOP_GRACE_S,
    Child,
    LaunchFailed,
    RestartPolicy,
    Supervisor,
    describe_exit,
    service_command,
    spawn,
    stop_processes,
    tail,
)
from crossllm.progress import ProgressDisplay, RunFollower
from services.bus import BusError, query_typed
from services.bus.zenoh_bus import (
    DEFAULT_ENDPOINT,
    IDENTITY_ENV,
    SECURE_DIR_ENV,
    Credentials,
    ZenohBus,
    any_port,
    router_reachable,
)
from services.llm_client import MAX_DELAY_S
from services.local_model import LocalLlmUnavailable, moved_local_endpoint, wait_healthy
from services.ready import READY_FILE_ENV, NotReady, wait_ready_file
from services.run_dir import (
    BOARD_VIEWS_FILE,
    EVALS_FILE,
    EXPORT_FILES,
    STORE_FILES,
    resolved_config_dict,
)
from shared.config import ExperimentConfig, LlmEndpoint, resolve_config
from shared.evaluation import check_eval_config, eval_rounds

RUN_FILE = "run.json"
"""The run identity file: {"run_id", "config" (resolved), "started", "resumed": [...]} and, for a
run against a local LLM server that `crossllm run --llm local` started, "local_llm": {"base_url",
"n_parallel"} (a resumption starts such a server again and moves the endpoint to it)."""
STATUS_FILE = "services.json"
"""In RUN_DIR/logs/: {name: {"pid", "restarts", "exit_codes", "state"}}, for fault injectors."""
SERVERS = frozenset({"router", "llm-stub"})
_ASSIGNED = frozenset({"ROBOT_SLOT", "ROBOT_SLOTS"})
"""What the launcher assigns per service (`topology`): never taken from its own environment, where a
user's ROBOT_SLOTS=0,1,2 (for `crossllm serve robot`) would pin every robot it starts."""
"""Children that serve until stopped; every other one is a participant that ends with the run."""
FINISH_GRACE_S = 120.0
"""How long the participants may take to exit once the world finished."""
POLL_S = 0.05
STOP_QUERY_S = 10.0
"""How long Ctrl-C's stop request waits for the world's answer."""

# run_deadline_s: the launcher's overall bound, sized from the run (SPEC section 8, issue 8)
JOIN_ALLOWANCE_S = 120.0
"""Every service up, connected and joined (the world's default join wait)."""
TICK_BOUND_S = 0.5
"""One lock-step tick of every robot, on a loaded machine (measured: a few ms)."""
BOUNDARY_BOUND_S = 120.0
"""One boundary without a remote LLM (board, stub or no LLM, checkpoints, commit)."""
DEADLINE_MARGIN_S = 120.0
"""Exports and shutdown."""

HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


STUB_START_S = 60.0
"""The stub LLM binding its port, on a loaded machine (measured: about a second)."""
PENDING_STUB_URL = "http://llm-stub.pending/v1"
"""Stands in for the stub's URL in `topology` until the stub reported the port it bound."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


class ResumeError(ValueError):
    """`--resume RUN_DIR` names no resumable run (a usage error: exit 2)."""


# -- the topology ----------------------------------------------------------------------------
@dataclass
class ServiceSpec:
    """One service of the topology: what compose and the launcher both start."""

    name: str
    args: list[str]
    env: dict[str, str] = field(default_factory=dict)


def topology(
    cfg: ExperimentConfig, run_id: str, config_file: Path, out_dir: Path, endpoint: str, stub_url: str | None,
    secure_dir: Path | None = None, robots_per_process: int = 1,
) -> list[ServiceSpec]:  # fmt: skip
    """The services of one run, in start order (robots pin their slots here). With `secure_dir`
    (a profile of `crossllm secure init`) each service is its own identity: world, board,
    metrics, and every robot its robot id. `robots_per_process` > 1 groups consecutive roster
    slots into one robot process each (`robots-<first>-<last>`, sharing one Zenoh session);
    a secure profile needs one process per robot, as each robot is its own identity."""
    check_grouping(robots_per_process, secure_dir)
    common = {"CROSSLLM_RUN_ID": run_id, "ZENOH_CONNECT": endpoint}

    def who(identity: str) -> dict[str, str]:
        return secure_env(secure_dir, identity) if secure_dir else {}

    specs = [
        ServiceSpec("board", ["board"], {**common, **who("board")}),
        ServiceSpec("metrics", ["metrics"], {**common, "CROSSLLM_OUT_DIR": str(out_dir), **who("metrics")}),
        ServiceSpec("world", ["world"], {**common, "CROSSLLM_CONFIG_FILE": str(config_file), **who("world")}),
    ]
    robot_env = {**common, "CHECKPOINT_DIR": str(out_dir / "checkpoints")}
    if stub_url:
        robot_env["LLM_STUB_URL"] = stub_url
    for first in range(0, len(cfg.robots), robots_per_process):
        group = list(range(first, min(first + robots_per_process, len(cfg.robots))))
        ids = [cfg.robots[i].robot_id for i in group]
        if robots_per_process == 1:
            env = {**robot_env, "ROBOT_SLOT": str(first), **who(ids[0])}
            specs.append(ServiceSpec(f"robot-{ids[0]}", ["robot"], env))
        else:
            env = {**robot_env, "ROBOT_SLOTS": ",".join(map(str, group))}
            name = f"robots-{ids[0]}-{ids[-1]}" if len(ids) > 1 else f"robots-{ids[0]}"
            specs.append(ServiceSpec(name, ["robot"], env))
    return specs


def check_grouping(robots_per_process: int, secure_dir: Path | None) -> None:
    """ValueError unless `robots_per_process` is >= 1, and 1 under a secure profile."""
    if robots_per_process < 1:
        raise ValueError(f"robots per process must be >= 1, got {robots_per_process}")
    if secure_dir is not None and robots_per_process > 1:
        raise SecureProfileError(
            "--secure runs one robot per process (each robot its own identity); drop --robots-per-process"
        )


def secure_env(secure_dir: Path, identity: str) -> dict[str, str]:
    """The environment that makes a service `identity` of the secure profile in `secure_dir`."""
    return {SECURE_DIR_ENV: str(secure_dir.resolve()), IDENTITY_ENV: identity}


LAUNCHER_IDENTITY = "launcher"
"""The launcher's (and `crossllm watch` / `crossllm stop`'s) identity in a secure profile."""


# -- the deadline ----------------------------------------------------------------------------
def llm_call_bound_s(endpoint: LlmEndpoint) -> float:
    """The longest one LLM call can take: every attempt timing out, every backoff waited."""
    waits = sum(min(MAX_DELAY_S, endpoint.backoff_s * 2.0**i) for i in range(endpoint.max_retries))
    return endpoint.timeout_s * (endpoint.max_retries + 1) + waits


def run_deadline_s(cfg: ExperimentConfig) -> float:
    """How long a healthy run may take before the launcher gives up on it:
    join + K x (T_max x per-tick bound + per-boundary bound) + margin, where a boundary with a
    remote LLM (`http`) adds its slowest robot's worst call (robots call in parallel), and the
    per-tick-LLM controller adds its capped tick calls; evaluation rollouts add their episodes' ticks."""
    boundary = BOUNDARY_BOUND_S
    tick_calls = 0.0
    if cfg.llm.backend == "http":
        call = max(llm_call_bound_s(ep) for ep in (cfg.endpoint_for(s) for s in cfg.robots) if ep)
        boundary += call
        if cfg.controller == "llm_tick":
            tick_calls = min(cfg.rounds * cfg.max_ticks, cfg.llm.tick_call_cap) * call
    rounds = cfg.rounds * (cfg.max_ticks * TICK_BOUND_S + boundary)
    evals = len(eval_rounds(cfg)) * cfg.eval_episodes * cfg.max_ticks * TICK_BOUND_S
    return JOIN_ALLOWANCE_S + rounds + tick_calls + evals + DEADLINE_MARGIN_S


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
        self.supervisor = Supervisor(self.logs, policy, notify, self.logs / STATUS_FILE)
        self.finish_grace_s = FINISH_GRACE_S
        self._signals: list[int] = []
        self._stop_requested = False
        self._helpers: list[subprocess.Popen[bytes]] = []

    # starting
    def start(self, name: str, args: Sequence[str], env: dict[str, str]) -> Child:
        return self.start_command(name, service_command(*args), env)

    def start_command(self, name: str, argv: Sequence[str], env: dict[str, str]) -> Child:
        inherited = {k: v for k, v in os.environ.items() if k not in _ASSIGNED}
        full_env = {**inherited, **env, "PYTHONUNBUFFERED": "1"}
        if self.run_id is not None:
            full_env.setdefault("CROSSLLM_RUN_ID", self.run_id)
        return self.supervisor.start(name, argv, full_env, append=self.append_logs)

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
            time.sleep(POLL_S)
        code = main.exit_code
        sup.freeze()
        self._await_participants(primary, code)
        return code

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
            time.sleep(POLL_S)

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
        self._helpers.append(spawn(argv, {**os.environ, **who, "PYTHONUNBUFFERED": "1"}, out))

    def stop_all(self, grace_s: float = STOP_GRACE_S) -> None:
        self.supervisor.stop_all(grace_s)
        stop_processes(self._helpers, grace_s=1.0)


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


# -- the run directory -----------------------------------------------------------------------
@dataclass(frozen=True)
class RunIdentity:
    """RUN_DIR/run.json: which run a directory belongs to."""

    run_id: str
    config: ExperimentConfig
    started: str
    resumed: tuple[str, ...] = ()
    local_llm: LocalLlmRecord | None = None


@dataclass(frozen=True)
class LocalLlmRecord:
    """The local LLM server a run talks to (`crossllm run --llm local` starts it; it dies with the
    command): where it listened and how many slots it had, so a resumption can start its like."""

    base_url: str
    n_parallel: int


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def write_run_identity(out_dir: Path, identity: RunIdentity) -> None:
    doc = {
        "run_id": identity.run_id,
        "config": resolved_config_dict(identity.config),
        "started": identity.started,
        "resumed": list(identity.resumed),
    }
    if identity.local_llm is not None:
        local = identity.local_llm
        doc["local_llm"] = {"base_url": local.base_url, "n_parallel": local.n_parallel}
    out_dir.mkdir(parents=True, exist_ok=True)
    temp = out_dir / f".{RUN_FILE}.tmp"
    temp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    os.replace(temp, out_dir / RUN_FILE)


def read_run_identity(run_dir: Path) -> RunIdentity:
    """The run of `run_dir` that `--resume` continues; ResumeError says why there is none."""
    path = run_dir / RUN_FILE
    if not run_dir.is_dir():
        raise ResumeError(f"--resume {run_dir}: no such directory")
    if not path.is_file():
        nested = sorted(p.parent.name for p in run_dir.glob(f"*/{RUN_FILE}"))
        hint = f" (its sub-directories {', '.join(nested)} have one: resume each)" if nested else ""
        raise ResumeError(
            f"--resume {run_dir}: no {RUN_FILE} there{hint}; only a distributed run (crossllm run "
            "without --in-process) writes one, so this directory holds no run to resume"
        )
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        cfg = resolve_config(file_values=doc["config"], where=str(path))
        local = doc.get("local_llm")
        identity = RunIdentity(
            keys.check_chunk(str(doc["run_id"]), "run id"), cfg, str(doc["started"]),
            tuple(doc.get("resumed", ())),
            None if local is None else LocalLlmRecord(str(local["base_url"]), _slots(local["n_parallel"])),
        )  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError) as exc:  # ConfigError is a ValueError
        raise ResumeError(f"--resume {run_dir}: {path} is not a run identity file: {exc}") from exc
    records = _finished_records(run_dir, identity)
    if records is not None:
        raise ResumeError(
            f"--resume {run_dir}: run {identity.run_id} already finished ({run_dir / 'summary.json'}: "
            f"{records} records); nothing to resume (run it afresh with crossllm run --out {run_dir})"
        )
    return identity


def _slots(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"local_llm.n_parallel must be a whole number >= 1, got {value!r}")
    return value


def _finished_records(run_dir: Path, identity: RunIdentity) -> int | None:
    """The record count when summary.json shows the run complete (K x N records), else None."""
    try:
        doc = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        summary = doc["configurations"][identity.config.config]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    records = summary.get("records") if isinstance(summary, dict) else None
    expected = identity.config.rounds * len(identity.config.robots)
    if isinstance(records, int) and records < expected:
        return None  # a partial summary (written at a stop): resumable
    return records if isinstance(records, int) else expected


def clear_previous_run(out_dir: Path) -> list[str]:
    """Remove what an earlier run left in `out_dir` that the new one would otherwise read or leave
    behind as if it were its own: the metrics store (whose rows would count as this run's), the
    exports and the checkpoints. Logs are overwritten service by service. Returns what was removed."""
    removed = []
    for name in (*EXPORT_FILES, EVALS_FILE, BOARD_VIEWS_FILE, *STORE_FILES, "checkpoints"):
        path = out_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        else:
            continue
        removed.append(name)
    return removed


# -- stopping a run from outside -------------------------------------------------------------
async def ask_world_to_stop(
    endpoints: Sequence[str], run_id: str, requester: str, reason: str, timeout_s: float,
    secure: Credentials | None = None,
) -> m.StopReply | None:  # fmt: skip
    """Send StopRequest on `keys.world_stop(run_id)` until the world answers (an accepting reply
    preferred) or `timeout_s` passes (None: no world answered)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    key = keys.world_stop(run_id)
    request = m.StopRequest(requester=requester, reason=reason)
    try:
        bus = await ZenohBus.connect(endpoints, wait_s=timeout_s, secure=secure)
    except BusError:
        return None
    try:
        while (remaining := deadline - loop.time()) > 0:
            replies = await query_typed(bus, key, request, m.StopReply, timeout=min(2.0, remaining))
            if replies:
                return next((r for r in replies if r.accepted), replies[0])
            await asyncio.sleep(min(0.2, max(0.0, deadline - loop.time())))
        return None
    finally:
        await bus.close()


def request_stop(
    endpoints: Sequence[str], run_id: str, requester: str, reason: str = "", timeout_s: float = 10.0
) -> m.StopReply | None:
    """`crossllm stop`: `ask_world_to_stop` from synchronous code."""
    return asyncio.run(ask_world_to_stop(endpoints, run_id, requester, reason, timeout_s))


# -- one run ---------------------------------------------------------------------------------
def launch_distributed(cfg: ExperimentConfig, run_id: str, out_dir: Path, endpoint: str = DEFAULT_ENDPOINT,
                       timeout_s: float | None = None, notify: Callable[[str], None] = lambda _: None,
                       *, resume: bool = False, handle_signals: bool = False,
                       policy: RestartPolicy = ON_FAILURE_5, secure_dir: Path | None = None,
                       progress: ProgressDisplay | None = None, local_llm: LocalLlmRecord | None = None,
                       robots_per_process: int = 1,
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

    `robots_per_process` > 1 runs that many robots in each robot process (`topology`).

    `local_llm` names the local LLM server that `cfg`'s endpoint points at (run.json keeps it).
    Resuming such a run needs the server started for the resumption: `cfg` is then the recorded
    configuration with its endpoint moved from the old server's URL to the new one."""
    check_eval_config(cfg)  # the world would refuse it only once its process is up
    check_grouping(robots_per_process, secure_dir)
    if secure_dir is not None:
        check_secure(secure_dir, cfg, run_id, endpoint)
    if resume:
        previous = read_run_identity(out_dir)
        if previous.run_id != run_id:
            raise ResumeError(f"{out_dir} belongs to run {previous.run_id}, not {run_id}")
        expected = previous.config
        if previous.local_llm is not None:
            if local_llm is None:
                raise ResumeError(
                    f"run {run_id} talks to a local LLM server that is gone ({previous.local_llm.base_url}, "
                    f"{out_dir / RUN_FILE}); resume it with crossllm run --resume {out_dir}, which starts one"
                )
            expected = moved_local_endpoint(expected, previous.local_llm.base_url, local_llm.base_url)
        if resolved_config_dict(expected) != resolved_config_dict(cfg):
            raise ResumeError(f"run {run_id} was started with another configuration ({out_dir / RUN_FILE})")
        identity = RunIdentity(run_id, cfg, previous.started, (*previous.resumed, _now()), local_llm)
        notify(f"resuming run {run_id} in {out_dir} ({len(identity.resumed)}. resumption)")
    else:
        removed = clear_previous_run(out_dir)
        if removed:
            finished = "summary.json" in removed
            what = "a finished run" if finished else "an unfinished run"
            notify(f"{out_dir} held {what}: replaced ({', '.join(removed)} removed)")
        identity = RunIdentity(run_id, cfg, _now(), local_llm=local_llm)
    write_run_identity(out_dir, identity)
    launcher = Launcher(out_dir, endpoint, notify, policy, run_id=run_id, append_logs=resume,
                        secure_dir=secure_dir)  # fmt: skip
    config_file = out_dir / "logs" / "world-config.json"
    config_file.parent.mkdir(parents=True, exist_ok=True)
    config_file.write_text(json.dumps(resolved_config_dict(cfg)), encoding="utf-8")
    deadline = run_deadline_s(cfg) if timeout_s is None else timeout_s
    with handling_signals(launcher) if handle_signals else contextlib.nullcontext():
        try:
            launcher.ensure_router()
            endpoint = launcher.endpoint  # resolved, when it had port 0
            stub_url = None
            if cfg.llm.backend == "stub":
                stub_url = launcher.start_stub(cfg.seed, cfg.llm.stub_faults, cfg.llm.stub_latency_ms)
            address = None  # the stub's URL, waited for when the first robot starts
            placeholder = PENDING_STUB_URL if stub_url else None
            for spec in topology(cfg, run_id, config_file, out_dir, endpoint, placeholder, secure_dir,
                                 robots_per_process):  # fmt: skip
                env = spec.env
                if stub_url is not None and env.get("LLM_STUB_URL") == PENDING_STUB_URL:
                    address = address or stub_url()
                    env = {**env, "LLM_STUB_URL": address}
                launcher.start(spec.name, spec.args, env)
            following = (
                RunFollower(endpoint, run_id, progress.progress, progress, launcher.credentials)
                if progress is not None and progress.mode != "quiet"
                else contextlib.nullcontext()
            )
            with following:
                code = launcher.run(deadline)
        finally:
            launcher.stop_all()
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


class SecureProfileError(ValueError):
    """`--secure DIR` does not fit the run (a usage error: exit 2)."""


def check_secure(secure_dir: Path, cfg: ExperimentConfig, run_id: str, endpoint: str) -> None:
    """The profile in `secure_dir` serves this run: its scope, an identity per robot at its slot,
    a tls/ endpoint."""
    from crossllm.secure import SecureError, check_profile

    if not endpoint.startswith("tls/"):
        raise SecureProfileError(f"--secure needs a tls/ endpoint (e.g. tls/127.0.0.1:7447), not {endpoint}")
    try:
        check_profile(secure_dir, run_id, [slot.robot_id for slot in cfg.robots])
    except SecureError as exc:
        raise SecureProfileError(str(exc)) from exc


class LocalLlm:
    """`crossllm run --llm local`: the local-llm service as a child process on a free loopback port.

        with LocalLlm(log_dir) as llm:
            overrides = local_llm_config_overrides(llm.base_url)

    Entering starts `python -m services.local_llm` and waits (bounded) for its /health;
    leaving stops it with the stop ladder. A child that exits early fails with its log's tail.

    `n_parallel` is the server's slot count (LOCAL_LLM_N_PARALLEL; one slot per robot it serves, so
    a boundary's N calls are batched together instead of queueing); a LOCAL_LLM_N_PARALLEL already
    in the environment wins. Each slot keeps the service's n_ctx (8,192 tokens by default).
    `append_log` (a resumption) adds to the log instead of replacing it."""

    def __init__(
        self, log_dir: Path, startup_timeout_s: float = 180.0, n_parallel: int | None = None,
        append_log: bool = False,
    ) -> None:  # fmt: skip
        self.log_path = log_dir / "local-llm.log"
        self.startup_timeout_s = startup_timeout_s
        self.n_parallel = n_parallel
        self.append_log = append_log
        self.base_url = ""
        self._proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> LocalLlm:
        port = free_port()
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        env = {
            **os.environ,
            "LOCAL_LLM_HOST": "127.0.0.1",
            "LOCAL_LLM_PORT": str(port),
            "PYTHONUNBUFFERED": "1",
        }
        if self.n_parallel is not None:
            env.setdefault("LOCAL_LLM_N_PARALLEL", str(self.n_parallel))
        with self.log_path.open("ab" if self.append_log else "wb") as log:
            self._proc = spawn(service_command("local-llm"), env, log)
        address = f"http://127.0.0.1:{port}"
        proc = self._proc
        try:
            wait_healthy(address, self.startup_timeout_s, running=lambda: proc.poll() is None)
        except LocalLlmUnavailable as exc:
            code = proc.poll()  # before the stop ladder: did it exit by itself?
            self.stop()
            if code is not None:
                raise LaunchFailed(f"the local LLM exited with code {code}: {tail(self.log_path)}") from None
            raise LaunchFailed(f"{exc} (log: {self.log_path})") from None
        self.base_url = address + "/v1"
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        if self._proc is not None:
            stop_processes([self._proc])
