"""Running experiments as supervised processes: the tool's one way to start, supervise and stop them.

- `processes`    — spawn (dies with the tool), the stop ladder, `Supervisor` (on-failure restarts);
- `forkserver`   — services forked from one process that imported their code (services/zygote.py);
- `router`       — `Router`: a Zenoh router process for as long as a context lasts;
- `health`       — what the supervisor reads beside exit codes: heartbeats, start-up failures, free space;
- `topology`     — the services of one run, and who each one is under a secure profile;
- `run_identity` — RUN_DIR/run.json: which run a directory holds, whether it can be resumed, its router;
- `run_lock`     — RUN_DIR/.lock: one live owner per run directory;
- `deadline`     — how long a healthy run may take;
- `launcher`     — `Launcher` supervises one run's processes; `launch_distributed` runs one configuration;
- `stop`         — a StopRequest to a run's world (`crossllm stop`);
- `local_llm`    — the local LLM server of `crossllm run --llm local`;
- `runs`         — what `crossllm run` runs: configurations one after another, or a resumption.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from crossllm.launch.launcher import RunStopped, launch_distributed
    from crossllm.launch.local_llm import LocalLlmError, serving_local_llm
    from crossllm.launch.processes import (
        PRIVATE_ENDPOINT,
        SERVICE_MODULES,
        free_port,
        service_command,
        spawn,
        stop_processes,
    )
    from crossllm.launch.router import Router
    from crossllm.launch.run_identity import ResumeError, check_run_id, run_connect
    from crossllm.launch.run_lock import RunDirBusy
    from crossllm.launch.runs import ConfigFailed, RunSettings, resume_run, run_configs
    from crossllm.launch.stop import request_stop
    from crossllm.launch.topology import LAUNCHER_IDENTITY, SecureProfileError, check_grouping

_HOME = {  # name -> its module: imported on first use, so that `crossllm run` imports what it runs
    "RunStopped": "launcher",
    "launch_distributed": "launcher",
    "LocalLlmError": "local_llm",
    "serving_local_llm": "local_llm",
    "PRIVATE_ENDPOINT": "processes",
    "SERVICE_MODULES": "processes",
    "free_port": "processes",
    "service_command": "processes",
    "spawn": "processes",
    "stop_processes": "processes",
    "Router": "router",
    "ResumeError": "run_identity",
    "check_run_id": "run_identity",
    "run_connect": "run_identity",
    "RunDirBusy": "run_lock",
    "ConfigFailed": "runs",
    "RunSettings": "runs",
    "resume_run": "runs",
    "run_configs": "runs",
    "request_stop": "stop",
    "LAUNCHER_IDENTITY": "topology",
    "SecureProfileError": "topology",
    "check_grouping": "topology",
}


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    globals()[name] = value
    return value


__all__ = [
    "LAUNCHER_IDENTITY",
    "PRIVATE_ENDPOINT",
    "SERVICE_MODULES",
    "ConfigFailed",
    "LocalLlmError",
    "ResumeError",
    "Router",
    "RunDirBusy",
    "RunSettings",
    "RunStopped",
    "SecureProfileError",
    "check_grouping",
    "check_run_id",
    "free_port",
    "launch_distributed",
    "request_stop",
    "resume_run",
    "run_configs",
    "run_connect",
    "service_command",
    "serving_local_llm",
    "spawn",
    "stop_processes",
]
