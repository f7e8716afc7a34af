"""Start one experiment as separate OS processes over Zenoh on loopback, the compose topology.

A router (unless one already listens), the HTTP stub LLM (for the stub backend), board, metrics,
world and one robot per roster slot; each process logs to RUN_DIR/logs/. The launcher waits for
the world and metrics, then stops everything it started: no orphan processes on any exit path.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from crossllm.processes import (
    STOP_GRACE_S,
    LaunchFailed,
    service_command,
    spawn,
    stop_processes,
)
from crossllm.services.bus.zenoh_bus import DEFAULT_ENDPOINT, router_reachable
from crossllm.services.local_model import LocalLlmUnavailable, wait_healthy
from crossllm.services.run_dir import EXPORT_FILES, STORE_FILES, resolved_config_dict
from crossllm.shared.config import ExperimentConfig


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Process:
    name: str
    popen: subprocess.Popen[bytes]
    log: IO[bytes]


@dataclass
class ServiceSpec:
    """One service of the topology: what compose and the launcher both start."""

    name: str
    args: list[str]
    env: dict[str, str] = field(default_factory=dict)


def topology(
    cfg: ExperimentConfig, run_id: str, config_file: Path, out_dir: Path, endpoint: str, stub_url: str | None
) -> list[ServiceSpec]:
    """The services of one run, in start order (robots pin their slots here)."""
    common = {"CROSSLLM_RUN_ID": run_id, "ZENOH_CONNECT": endpoint}
    specs = [
        ServiceSpec("board", ["board"], dict(common)),
        ServiceSpec("metrics", ["metrics"], {**common, "CROSSLLM_OUT_DIR": str(out_dir)}),
        ServiceSpec("world", ["world"], {**common, "CROSSLLM_CONFIG_FILE": str(config_file)}),
    ]
    for i, slot in enumerate(cfg.robots):
        env = {**common, "ROBOT_SLOT": str(i), "CHECKPOINT_DIR": str(out_dir / "checkpoints")}
        if stub_url:
            env["LLM_STUB_URL"] = stub_url
        specs.append(ServiceSpec(f"robot-{slot.robot_id}", ["robot"], env))
    return specs


class Launcher:
    def __init__(self, out_dir: Path, endpoint: str = DEFAULT_ENDPOINT) -> None:
        self.out_dir = out_dir
        self.endpoint = endpoint
        self.logs = out_dir / "logs"
        self.procs: list[Process] = []

    def start(self, name: str, args: Sequence[str], env: dict[str, str]) -> Process:
        self.logs.mkdir(parents=True, exist_ok=True)
        log = (self.logs / f"{name}.log").open("wb")
        full_env = {**os.environ, **env, "PYTHONUNBUFFERED": "1"}
        popen = spawn(service_command(*args), full_env, log)
        proc = Process(name, popen, log)
        self.procs.append(proc)
        return proc

    def ensure_router(self) -> None:
        """Start a router unless one listens; the services retry until it is up."""
        if not router_reachable(self.endpoint):
            self.start("router", ["router", "--listen", self.endpoint], {})

    def start_stub(self, seed: int, faults: str, latency_ms: float) -> str:
        """Start the HTTP stub LLM; robots only call it after everyone joined (and retry)."""
        port = free_port()
        env = {
            "STUB_HOST": "127.0.0.1",
            "STUB_PORT": str(port),
            "STUB_SEED": str(seed),
            "STUB_FAULTS": faults,
            "STUB_LATENCY_MS": str(latency_ms),
        }
        self.start("llm-stub", ["llm-stub"], env)
        return f"http://127.0.0.1:{port}/v1"

    def wait(self, names: Sequence[str], timeout_s: float) -> None:
        """Until every named process exited 0; any failure (of any process) ends the wait."""
        deadline = time.monotonic() + timeout_s
        finished: set[str] = set()
        while set(names) - finished:
            for proc in self.procs:
                code = proc.popen.poll()
                if code is None:
                    continue
                if code != 0:
                    raise LaunchFailed(
                        f"{proc.name} exited with code {code}: {tail(self.logs / (proc.name + '.log'))}"
                    )
                finished.add(proc.name)
            if time.monotonic() > deadline:
                raise LaunchFailed(
                    f"run not finished after {timeout_s:.0f} s (waiting for {sorted(set(names) - finished)})"
                )
            time.sleep(0.05)

    def stop_all(self, grace_s: float = STOP_GRACE_S) -> None:
        stop_processes([proc.popen for proc in self.procs], grace_s)
        for proc in self.procs:
            proc.log.close()


def tail(path: Path, lines: int = 5) -> str:
    try:
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return "(no log)"


def clear_previous_run(out_dir: Path) -> list[str]:
    """Remove what an earlier run left in `out_dir` that the new one would otherwise read or leave
    behind as if it were its own: the metrics store (whose rows would count as this run's), the
    exports and the checkpoints. Logs are overwritten service by service. Returns what was removed."""
    removed = []
    for name in (*EXPORT_FILES, *STORE_FILES, "checkpoints"):
        path = out_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        else:
            continue
        removed.append(name)
    return removed


def launch_distributed(cfg: ExperimentConfig, run_id: str, out_dir: Path, endpoint: str = DEFAULT_ENDPOINT,
                       timeout_s: float = 3600.0, notify: Callable[[str], None] = lambda _: None,
                       ) -> dict[str, Any]:  # fmt: skip
    """Run one configuration as processes; returns the summary the metrics service wrote.

    A run directory belongs to one run: an earlier run's outputs in `out_dir` are replaced (and
    `notify` says so), never mixed into this one."""
    removed = clear_previous_run(out_dir)
    if removed:
        finished = "summary.json" in removed
        what = "a finished run" if finished else "an unfinished run"
        notify(f"{out_dir} held {what}: replaced ({', '.join(removed)} removed)")
    out_dir.mkdir(parents=True, exist_ok=True)
    launcher = Launcher(out_dir, endpoint)
    config_file = out_dir / "logs" / "world-config.json"
    config_file.parent.mkdir(parents=True, exist_ok=True)
    config_file.write_text(json.dumps(resolved_config_dict(cfg)), encoding="utf-8")
    try:
        launcher.ensure_router()
        stub_url = None
        if cfg.llm.backend == "stub":
            stub_url = launcher.start_stub(cfg.seed, cfg.llm.stub_faults, cfg.llm.stub_latency_ms)
        for spec in topology(cfg, run_id, config_file, out_dir, endpoint, stub_url):
            launcher.start(spec.name, spec.args, spec.env)
        launcher.wait(["world", "metrics"], timeout_s)
        robots = [p.name for p in launcher.procs if p.name.startswith("robot-")]
        launcher.wait([*robots, "board"], 30.0)
    finally:
        launcher.stop_all()
    summary: dict[str, Any] = json.loads((out_dir / "summary.json").read_text())["configurations"][cfg.config]
    return summary


class LocalLlm:
    """`crossllm run --llm local`: the local-llm service as a child process on a free loopback port.

        with LocalLlm(log_dir) as llm:
            overrides = local_llm_config_overrides(llm.base_url)

    Entering starts `python -m crossllm.services.local_llm` and waits (bounded) for its /health;
    leaving stops it with the stop ladder. A child that exits early fails with its log's tail."""

    def __init__(self, log_dir: Path, startup_timeout_s: float = 180.0) -> None:
        self.log_path = log_dir / "local-llm.log"
        self.startup_timeout_s = startup_timeout_s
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
        with self.log_path.open("wb") as log:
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
