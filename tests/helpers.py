"""Helpers shared by the tests (import them as `from tests.helpers import ...`).

The fixtures built on them are in tests/conftest.py.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
"""The repository's root: pyproject.toml, docker-compose.yml, deploy/, the source folders."""


def paper_messages(model: str = "Phi-4", robot_id: str = "r1") -> list[dict[str, str]]:
    """The initialisation prompt of a paper robot (r1's start, the paper's goal, K = 30)."""
    from shared.policy.prompts import init_messages

    world = {"min": -50, "max": 50, "topology": "box"}
    start = {"x": 49.0, "y": 40.0, "heading": 225.0, "distance": 58.0}
    return init_messages(
        robot_id=robot_id,
        model=model,
        rounds_total=30,
        goal=(10, -5),
        world=world,
        max_ticks=1000,
        start=start,
    )


def loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (only for what cannot bind port 0 itself
    and report it: a server under test gets port 0 and a ready file, see `ready_info`)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def ready_info(path: Path, proc: subprocess.Popen[Any], what: str, timeout_s: float = 60) -> dict[str, Any]:
    """The JSON object a server started with CROSSLLM_READY_FILE=path wrote there once it listened
    (the server bound port 0 itself); fails naming `what` when it exits first or takes too long."""
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, f"{what} exited with {proc.returncode} before writing {path}"
        assert time.monotonic() < deadline, f"{what} did not write its ready file {path} in {timeout_s} s"
        time.sleep(0.05)
    info = json.loads(path.read_text(encoding="utf-8"))
    assert isinstance(info, dict), f"{what}: ready file {path} holds {info!r}"
    return info


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """`python -m crossllm ARGS` in a fresh interpreter from the repository root, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "crossllm", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@contextmanager
def zenoh_router(endpoint: str = "tcp/127.0.0.1:0", timeout_s: float = 60) -> Iterator[str]:
    """A Zenoh router as its own process (`python -m services.router`, started by the tool's
    `Router`); by default it binds a free loopback port itself and reports it. Yields its endpoint
    once a client can reach it, and stops it afterwards."""
    from crossllm.launch import Router

    with Router(endpoint, start_timeout_s=timeout_s) as router:
        yield router.endpoint


def queued(sub: Any) -> list[Any]:
    """The messages a bus Subscription holds now, without waiting."""
    out = []
    while not sub.queue.empty():
        sample = sub.queue.get_nowait()
        assert sample is not None
        out.append(sample.message)
    return out


def pids_with_env(*pairs: str) -> list[int]:
    """Live processes whose environment holds every `KEY=value` of `pairs` (zombies have none)."""
    wanted = [pair.encode() for pair in pairs]
    pids = []
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            env = environ.read_bytes().split(b"\0")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if all(pair in env for pair in wanted):
            pids.append(int(environ.parent.name))
    return pids


def pids_of_run(run_id: str) -> list[int]:
    """Every live process of one run (the launcher gives each child CROSSLLM_RUN_ID)."""
    return pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
