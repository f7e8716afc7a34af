"""Helpers shared by the tests (import them as `from tests.helpers import ...`).

The fixtures built on them are in tests/conftest.py.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from contracts import messages as m
from crossllm.launch.launcher import Launcher
from crossllm.launch.processes import RestartPolicy
from shared.learning import DqnAgent, LearnerSpec, double_dqn_spec, vanilla_dqn_spec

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


@dataclass
class RawCapture:
    """What `raw_capture` saw: (key, payload, attachment) of every put, and every liveliness
    token that came up (its key) or went (`gone`)."""

    samples: list[tuple[str, bytes, bytes | None]] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    gone: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def snapshot(self) -> tuple[list[tuple[str, bytes, bytes | None]], list[str], list[str]]:
        with self.lock:
            return list(self.samples), list(self.tokens), list(self.gone)


@contextmanager
def raw_capture(endpoint: str, pattern: str, liveliness: str) -> Iterator[RawCapture]:
    """A plain Zenoh client session of the test's own (no Bus: nothing decoded, verified or
    dropped) subscribed to `pattern` and to the liveliness tokens under `liveliness`, as an
    outside tool on the router would be; closed on the way out."""
    import zenoh

    from services.bus.zenoh_bus import open_session

    seen = RawCapture()

    def on_sample(sample: Any) -> None:
        attachment = None if sample.attachment is None else bytes(sample.attachment.to_bytes())
        with seen.lock:
            seen.samples.append((str(sample.key_expr), bytes(sample.payload.to_bytes()), attachment))

    def on_token(sample: Any) -> None:
        with seen.lock:
            (seen.tokens if sample.kind == zenoh.SampleKind.PUT else seen.gone).append(str(sample.key_expr))

    session = open_session("client", [endpoint], from_env=False)
    try:
        session.declare_subscriber(pattern, on_sample)
        session.liveliness().declare_subscriber(liveliness, on_token, history=True)
        yield seen
    finally:
        session.close()


def queued(sub: Any) -> list[Any]:
    """The messages a bus Subscription holds now, without waiting."""
    out = []
    while not sub.queue.empty():
        sample = sub.queue.get_nowait()
        assert sample is not None
        out.append(sample.message)
    return out


async def take_acked(sub: Any, rows: int, timeout_s: float = 5.0) -> list[tuple[str, list[str]]]:
    """(robot, ids) of the next RowsAck messages of `sub` until they acknowledge `rows` rows in
    all (each within `timeout_s`): metrics sends one per robot per group commit, not one per row."""
    got: list[tuple[str, list[str]]] = []
    while sum(len(ids) for _, ids in got) < rows:
        ack = (await sub.get(timeout_s)).message
        assert isinstance(ack, m.RowsAck), ack
        got.append((ack.robot_id, list(ack.ids)))
    return got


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


# ---------------------------------------------------------------- shared by unit and integration tests
# (an integration test never imports a unit test module: what both use lives here)


# -- the launcher on tiny fake services (`python -c ...`)

FAST_RESTARTS = RestartPolicy(max_restarts=3, first_backoff_s=0.05, max_backoff_s=0.1)

FLAKY = """
import pathlib, sys
counter, fails, final = pathlib.Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
n = int(counter.read_text()) if counter.exists() else 0
counter.write_text(str(n + 1))
print(f"start {n + 1}", flush=True)
sys.exit(1 if n < fails else final)
"""
"""A fake service: exits 1 on its first `fails` starts, then `final`; counts its starts in a file."""


# -- waiting on a distributed run's files ------------------------------------------------------
def wait_for(condition: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll until `condition()`; returns the seconds it took (fails the test after `timeout_s`)."""
    started = time.monotonic()
    while not condition():
        if time.monotonic() - started > timeout_s:
            pytest.fail(f"{what}: not within {timeout_s:.0f} s")
        time.sleep(0.02)
    return time.monotonic() - started


def log_has(path: Path, text: str) -> Callable[[], bool]:
    def check() -> bool:
        try:
            return text in path.read_text(errors="replace")
        except OSError:
            return False

    return check


def services(out: Path) -> dict[str, dict[str, Any]]:
    doc: dict[str, dict[str, Any]] = json.loads((out / "logs" / "services.json").read_text())
    return doc


def run_logs(run_dir: Path, lines: int = 4) -> str:
    """The last lines of every log of a run, for the failure message."""
    out = []
    for log in sorted([*run_dir.glob("logs/*.log"), run_dir / "crossllm-run.log"]):
        if log.exists():
            text = log.read_text(errors="replace").strip().splitlines()[-lines:]
            out.append(f"\n--- {log.name}\n" + "\n".join(line[:300] for line in text))
    return "".join(out)


def py(code: str, *args: object) -> list[str]:
    """The command line running `code` in this interpreter, with `args` as sys.argv[1:]."""
    return [sys.executable, "-c", code, *map(str, args)]


def launcher(tmp_path: Path, notes: list[str] | None = None, **kwargs: object) -> Launcher:
    """A Launcher in tmp_path with quick restarts, its notes appended to `notes`."""
    sink = notes.append if notes is not None else (lambda _: None)
    return Launcher(tmp_path, "tcp/127.0.0.1:1", sink, FAST_RESTARTS, **kwargs)  # type: ignore[arg-type]


# -- the bus


class Lost(RuntimeError):
    """What a test fails a bus subscription with."""


def run_status(phase: str = "running", round_index: int = 0) -> m.RunStatus:
    return m.RunStatus(phase=phase, round=round_index)  # type: ignore[arg-type]


# -- the DQN learners

PRESETS: dict[str, Callable[..., LearnerSpec]] = {"double": double_dqn_spec, "vanilla": vanilla_dqn_spec}
EQUIV_STEPS = 2000
EQUIV_TOL_F64 = 1e-9  # observed ~1e-14 over 2,000 steps


class Stream:
    """A closed-loop synthetic task where the prior matters: following the one-hot prior
    (argmax of the first five state entries) pays, and the action shifts the next state."""

    def __init__(self, state_dim: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.state_dim = state_dim
        self.state = self.rng.uniform(-1, 1, state_dim).astype(np.float32)
        self.t = 0

    @staticmethod
    def prior(state: np.ndarray) -> np.ndarray:
        p = np.zeros(5, dtype=np.float32)
        p[int(np.argmax(state[:5]))] = 1.0
        return p

    def step(self, action: int) -> tuple[np.ndarray, float, bool]:
        s = self.state
        drift = 0.2 * self.rng.standard_normal(self.state_dim) + 0.1 * (action - 2)
        next_state = np.clip(s + drift, -1.0, 1.0).astype(np.float32)
        reward = (0.1 if action == int(np.argmax(s[:5])) else -0.05) + 0.01 * float(
            self.rng.standard_normal()
        )
        self.t += 1
        done = self.t % 50 == 0
        self.state = self.rng.uniform(-1, 1, self.state_dim).astype(np.float32) if done else next_state
        return next_state, reward, done


def drive(agent: DqnAgent, stream: Stream, steps: int) -> tuple[list[int], list[float | None]]:
    """Closed loop: the agent's actions shape the stream it learns from."""
    actions: list[int] = []
    losses: list[float | None] = []
    for _ in range(steps):
        s = stream.state
        a = agent.select_action(s, stream.prior(s))
        next_state, reward, done = stream.step(a)
        losses.append(agent.observe(s, a, reward, next_state, stream.prior(next_state), done))
        actions.append(a)
    return actions, losses


def run_agent(spec: LearnerSpec, steps: int, seed: int = 0) -> tuple[DqnAgent, list[int]]:
    agent = DqnAgent(spec, seed)
    actions, _ = drive(agent, Stream(spec.state_dim, 123), steps)
    return agent, actions


def max_param_diff(a: DqnAgent, b: DqnAgent) -> float:
    return max(float(np.abs(x - y).max()) for x, y in zip(a.params(), b.params(), strict=True))


# -- the stub LLM's prompts

MIDDLE_POLICY = {
    "step_size": 1.23456,
    "near_step_size": 0.4321,
    "max_turn_deg": 27.5,
    "align_threshold_deg": 12.25,
    "near_distance": 5.5,
    "far_misaligned": "TURN_AND_FORWARD",
    "far_aligned": "FORWARD",
    "near_misaligned": "TURN_ONLY",
    "near_aligned": "FORWARD_SMALL",
}
FAST_POLICY = {
    "step_size": 2.9,
    "near_step_size": 0.8,
    "max_turn_deg": 55.0,
    "align_threshold_deg": 3.0,
    "near_distance": 2.0,
    "far_misaligned": "TURN_ONLY",
    "far_aligned": "TURN_AND_FORWARD",
    "near_misaligned": "TURN_AND_FORWARD_SMALL",
    "near_aligned": "TURN_AND_FORWARD_SMALL",
}


def init_context(**over: Any) -> dict[str, Any]:
    """The <context> block of an initialisation prompt, with `over` replacing its fields."""
    from shared.policy.schema import ACTIONS, POLICY_RANGES

    ctx: dict[str, Any] = {
        "stage": "init",
        "robot_id": "robot-0",
        "model": "Phi-4",
        "policy_round": 1,
        "rounds_total": 30,
        "mode": None,
        "goal": [10, -5],
        "start": {"x": 49, "y": 40, "heading": 220.9, "distance": 59.54},
        "world": {"min": -50, "max": 50, "topology": "box"},
        "ranges": {name: list(bounds) for name, bounds in POLICY_RANGES.items()},
        "actions": [a.value for a in ACTIONS],
        "current_policy": None,
        "history": [],
        "best_own": None,
        "best_shared": None,
        "board": None,
    }
    return ctx | over


def refine_context(mode: str | None, *, board: bool = True, **over: Any) -> dict[str, Any]:
    """The <context> block of a refinement prompt (round 3, two rounds of history) in `mode`."""
    history = [
        {
            "round": 1,
            "policy": MIDDLE_POLICY,
            "success": True,
            "finish_tick": 80,
            "arm": None,
            "credit": None,
            "episode_reward": -0.5,
            "source": "llm",
        },
        {
            "round": 2,
            "policy": MIDDLE_POLICY,
            "success": True,
            "finish_tick": 70,
            "arm": "KEEP_CURRENT",
            "credit": 0.28,
            "episode_reward": -0.3,
            "source": "llm",
        },
    ]
    best_shared = {"robot_id": "robot-2", "finish_tick": 41, "policy": FAST_POLICY}
    ctx = init_context(
        stage="refine",
        policy_round=3,
        mode=mode,
        current_policy=MIDDLE_POLICY,
        history=history,
        best_own={"round": 2, "finish_tick": 70, "policy": MIDDLE_POLICY},
        best_shared=best_shared if board else None,
        board=[{"robot_id": "robot-2"}] if board else None,
    )
    return ctx | over


def context_messages(ctx: dict[str, Any] | None) -> list[dict[str, str]]:
    """A chat whose user message carries `ctx` as a <context> block (none if ctx is None)."""
    block = "" if ctx is None else f"\n<context>\n{json.dumps(ctx)}\n</context>\n"
    return [
        {"role": "system", "content": "You write navigation policies as JSON."},
        {"role": "user", "content": f"Write the policy.{block}Answer with one JSON object."},
    ]


# -- docker-compose.yml

COMPOSE_FILE = REPO / "docker-compose.yml"
E2E = REPO / "deploy" / "compose" / "e2e.sh"
RUN_SERVICES = {"world", "board", "metrics", "secure-world", "secure-board", "secure-metrics"}
"""Never restarted: compose cannot tell their crash from "the run failed"; a restart begins the run again."""
ALL_PROFILES = ["--profile", "scale", "--profile", "secure", "--profile", "view", "--profile", "local-llm"]
TOOL_TIMEOUT_S = 60


def compose_services() -> dict[str, dict[str, Any]]:
    """docker-compose.yml's services, as YAML reads them (the << anchors merged)."""
    import yaml

    doc: dict[str, Any] = yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))
    services: dict[str, dict[str, Any]] = doc["services"]
    return services


# -- campaigns

TINY = (("rounds", 3), ("max_ticks", 200))
"""Overrides that make a cell quick: 3 rounds of at most 200 ticks."""
TINY_FLAGS = ("--rounds", "3", "--max-ticks", "200", "--in-process")
CELL_FILES = ("records.csv", "ticks.csv", "llm_calls.jsonl", "llm_transcripts.jsonl", "summary.json")
"""Every export but config.json, whose provenance block names the code commit and package versions."""
