"""The local LLM server of `crossllm run --llm local`: llama.cpp with the shipped SmolLM2 on a free
loopback port, a slot per robot it answers, for as long as the run lasts; and its restart for a
resumed run (on a new port, the run's endpoint moved to it). A tiny model: this proves the real
plumbing, not the paper's results."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from crossllm.launch.processes import LaunchFailed, free_port, service_command, spawn, stop_processes, tail
from crossllm.launch.run_identity import LocalLlmRecord
from services.local_model import (
    LOCAL_PROMPT_HISTORY,
    LocalLlmUnavailable,
    local_llm_available,
    local_llm_config_overrides,
    moved_local_endpoint,
    wait_healthy,
)
from shared.config import ExperimentConfig

MAX_LOCAL_SLOTS = 16
"""At most this many llama.cpp slots for `--llm local` (each holds an 8,192-token KV cache, ~190 MB
for SmolLM2); a roster of more robots shares them, its extra calls waiting in the server's queue."""
PLACEHOLDER_URL = "http://127.0.0.1:1/v1"
"""Stands in for the server's URL while the configurations are built to count its slots."""


class LocalLlmError(ValueError):
    """The local LLM cannot serve the run: not installed, or its server did not come up (a usage
    error: exit 2)."""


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


def slots_from_env(slots: int) -> int:
    """The slot count a local LLM server gets: a LOCAL_LLM_N_PARALLEL in the environment wins
    (LocalLlm leaves it as it is), so say and record what runs."""
    from_env = os.environ.get("LOCAL_LLM_N_PARALLEL", "")
    return int(from_env) if from_env.isascii() and from_env.isdigit() and int(from_env) > 0 else slots


def local_sets(base_url: str, user_sets: Sequence[str]) -> list[str]:
    """The --set items of a `--llm local` run: every robot at `base_url`, the history as a table
    (a K = 30 prompt fits the slot and the prefix cache serves it); the user's --set still wins."""
    local = [f"{key}={json.dumps(value)}" for key, value in local_llm_config_overrides(base_url)]
    local.append(f"llm.prompt_history={LOCAL_PROMPT_HISTORY}")
    return [*local, *user_sets]


def wanted_slots(configs: Sequence[ExperimentConfig]) -> int:
    """A slot per robot the server answers (not one with its own endpoint), most over the
    configurations, at most MAX_LOCAL_SLOTS (past the cap calls queue); the environment's wins."""
    wanted = max(max(1, sum(slot.llm is None for slot in cfg.robots)) for cfg in configs)
    return slots_from_env(min(wanted, MAX_LOCAL_SLOTS))


@contextlib.contextmanager
def serving_local_llm(
    log_dir: Path, slots: Callable[[], int], echo: Callable[[str], None]
) -> Iterator[LocalLlmRecord]:
    """`crossllm run --llm local`: a local LLM server with `slots()` slots (asked once the local
    LLM is known to be installed) for as long as the context lasts; yields the record run.json
    keeps. LocalLlmError when the local LLM is missing or its server does not come up."""
    missing = local_llm_available()
    if missing:
        raise LocalLlmError(missing)
    count = slots()
    with contextlib.ExitStack() as stack:
        try:
            server = stack.enter_context(LocalLlm(log_dir, n_parallel=count))
        except LaunchFailed as exc:
            raise LocalLlmError(str(exc)) from exc
        echo(f"local LLM serving {server.base_url} ({count} slot(s))")
        yield LocalLlmRecord(server.base_url, count)


def restart_local_llm(
    stack: contextlib.ExitStack, previous: LocalLlmRecord, cfg: ExperimentConfig, run_dir: Path,
    echo: Callable[[str], None],
) -> tuple[ExperimentConfig, LocalLlmRecord]:  # fmt: skip
    """The resumption of a `--llm local` run: its server again (the run's slot count, its log
    appended) until `stack` closes, and the run's endpoint moved to the new server's port."""
    missing = local_llm_available()
    if missing:
        raise LocalLlmError(
            f"run {run_dir} was run with --llm local; resuming it needs the local LLM: {missing}"
        )
    slots = slots_from_env(previous.n_parallel)
    try:
        server = LocalLlm(run_dir / "logs", n_parallel=slots, append_log=True)
        stack.enter_context(server)
    except LaunchFailed as exc:
        raise LocalLlmError(str(exc)) from exc
    echo(f"local LLM serving {server.base_url} ({slots} slot(s)), resuming")
    moved = moved_local_endpoint(cfg, previous.base_url, server.base_url)
    return moved, LocalLlmRecord(server.base_url, slots)
