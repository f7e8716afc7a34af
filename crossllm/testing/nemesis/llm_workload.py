"""The LLM fault campaign's workload: its settings (`Campaign`), the hostile server as a process,
and in-process experiments whose robots' real HTTP writers are traced call by call."""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
import unicodedata
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from crossllm.launch import free_port, spawn, stop_processes
from crossllm.testing.hostile import (
    FaultEvent,
    FaultPlan,
    event_from_dict,
)
from services.llm_client import AttemptRecord, SyncHttpPolicyWriter
from services.run_dir import write_run
from shared.config import ExperimentConfig, LlmEndpoint, generated_roster, resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import LlmRequest, LlmResponse, PolicyWriter, RoutedPolicyWriter

SERVER_START_S = 30.0


@dataclass(frozen=True)
class Campaign:
    """The workload, the client's caps and the fault plan of one campaign."""

    faults: int = 1000
    seed: int = 0
    rates: str = "all=0.06"
    config: str = "C3"
    robots: int = 6
    rounds: int = 10
    max_ticks: int = 30
    jobs: int = 3
    max_experiments: int = 60
    deadline_s: float = 300.0
    timeout_s: float = 1.0
    max_retries: int = 2
    backoff_s: float = 0.01
    max_backoff_s: float = 0.05
    max_response_bytes: int = 1 << 20
    stall_s: float = 3.0
    dribble_gap_s: float = 0.1

    def endpoint(self, base_url: str) -> LlmEndpoint:
        return LlmEndpoint(
            base_url=base_url,
            timeout_s=self.timeout_s,
            max_retries=self.max_retries,
            backoff_s=self.backoff_s,
            max_backoff_s=self.max_backoff_s,
            max_response_bytes=self.max_response_bytes,
            unreachable_s=0.0,
        )

    def plan(self) -> FaultPlan:
        return FaultPlan.parse(
            self.rates, seed=self.seed, stall_s=self.stall_s, dribble_gap_s=self.dribble_gap_s
        )

    def experiment_config(self, index: int, base_url: str) -> ExperimentConfig:
        roster = [slot.model_dump(mode="json") for slot in generated_roster(self.robots)]
        overrides = [
            ("seed", self.seed * 100_000 + index),
            ("rounds", self.rounds),
            ("max_ticks", self.max_ticks),
            ("roster", roster),
            ("llm.backend", "http"),
            ("llm.endpoint", self.endpoint(base_url).model_dump(mode="json")),
        ]
        return resolve_config(self.config, overrides=overrides, where="llm fault campaign")


class HostileProcess:
    """The hostile server as its own process (`python -m crossllm.testing.hostile_server`) on a
    free loopback port, its output in `log_path`; its counts and events read over HTTP."""

    def __init__(self, campaign: Campaign, log_path: Path) -> None:
        campaign.plan()  # a bad plan fails here, naming the bad part
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}/v1"
        self.argv = [
            sys.executable, "-m", "crossllm.testing.hostile_server", "--faults", campaign.rates,
            "--seed", str(campaign.seed), "--stub-seed", str(campaign.seed), "--port", str(self.port),
            "--stall-s", str(campaign.stall_s), "--dribble-gap-s", str(campaign.dribble_gap_s),
        ]  # fmt: skip
        self.log_path = log_path
        self._proc: Any = None

    def __enter__(self) -> HostileProcess:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("wb") as log:
            self._proc = spawn(self.argv, {**os.environ, "PYTHONUNBUFFERED": "1"}, log)
        deadline = time.monotonic() + SERVER_START_S
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{self.port}/health", timeout=2.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"the hostile LLM server did not start (see {self.log_path})")
            time.sleep(0.05)

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None:
            stop_processes([self._proc])

    def _get(self, path: str) -> Any:
        response = httpx.get(f"http://127.0.0.1:{self.port}{path}", timeout=30.0)
        response.raise_for_status()
        return json.loads(response.content)  # stdlib json: Infinity is a Retry-After of 1e999

    def counts(self) -> dict[str, Any]:
        counts: dict[str, Any] = self._get("/faults")
        return counts

    def events(self) -> list[FaultEvent]:
        return [event_from_dict(e) for e in self._get("/faults/events")]


@dataclass
class CallTrace:
    """One call as the client saw it: its attempts, the waits between them, its wall time."""

    request: LlmRequest
    response: LlmResponse
    attempts: list[AttemptRecord]
    sleeps: list[float]
    seconds: float


class ObservedWriter:
    """A robot's real HTTP writer, with every attempt and wait of every call recorded. A robot
    makes one call at a time, so the attempts and sleeps between two calls belong to one call."""

    def __init__(self, endpoint: LlmEndpoint, seed: int) -> None:
        self._attempts: list[AttemptRecord] = []
        self._sleeps: list[float] = []
        self.calls: list[CallTrace] = []
        self.crashes: list[str] = []
        self._inner = SyncHttpPolicyWriter(
            endpoint, seed, sleep=self._sleep, on_attempt=self._attempts.append
        )

    def _sleep(self, seconds: float) -> None:
        self._sleeps.append(seconds)
        time.sleep(seconds)

    def complete(self, request: LlmRequest) -> LlmResponse:
        self._attempts.clear()
        self._sleeps.clear()
        start = time.monotonic()
        try:
            response = self._inner.complete(request)
        except Exception:
            self.crashes.append(traceback.format_exc(limit=8))
            raise
        trace = CallTrace(
            request, response, list(self._attempts), list(self._sleeps), time.monotonic() - start
        )
        self.calls.append(trace)
        return response


@dataclass
class ExperimentOutcome:
    index: int
    run_dir: Path
    config: ExperimentConfig
    calls: list[CallTrace] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    crashes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    unsanitized_prompts: int = 0  # prompts carrying a control character an LLM reply put there


def run_one(campaign: Campaign, index: int, base_url: str, out: Path) -> ExperimentOutcome:
    """One experiment against the hostile server; its exports written, its calls traced."""
    cfg = campaign.experiment_config(index, base_url)
    run_id = f"llm-faults-s{campaign.seed}-{index:03d}"
    outcome = ExperimentOutcome(index, out / run_id, cfg)
    start = time.monotonic()
    endpoint = cfg.llm.endpoint
    assert endpoint is not None
    writers = {slot.robot_id: ObservedWriter(endpoint, cfg.seed) for slot in cfg.robots}
    routed: dict[str, PolicyWriter] = dict(writers)
    try:
        result = run_experiment(cfg, RoutedPolicyWriter(routed), run_id)
        write_run(outcome.run_dir, result)
        lines = (outcome.run_dir / "llm_calls.jsonl").read_text(encoding="utf-8").splitlines()
        outcome.rows = [json.loads(line) for line in lines]
        outcome.unsanitized_prompts = sum(1 for t in result.transcripts if _has_control(t["messages"]))
    except Exception:
        outcome.crashes.append(f"experiment {index}: {traceback.format_exc(limit=12)}")
    for writer in writers.values():
        outcome.calls += writer.calls
        outcome.crashes += [f"writer of experiment {index}: {c}" for c in writer.crashes]
    outcome.seconds = time.monotonic() - start
    return outcome


def _has_control(messages: Sequence[Mapping[str, str]]) -> bool:
    """Whether a prompt holds a control character other than newline and tab: the sanitizer strips
    them from every text field an LLM wrote before the field reaches any prompt (SPEC 2)."""
    return any(unicodedata.category(ch) == "Cc" and ch not in "\n\t" for m in messages for ch in m["content"])
