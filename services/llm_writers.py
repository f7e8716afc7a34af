"""Every LLM writer a run uses, chosen in one place.

A robot's writer answers from, in this order: the rule-based advisor (backend `rule`), its slot's
own HTTP endpoint (backend `http`), the HTTP stub at `stub_url` (when one is given), or the
deterministic stub in this process. It comes
sync (the `PolicyWriter` protocol: the in-process runner's concurrent calls, the tick-LLM
controller's calls from a worker thread) or async (the robot service's awaited calls).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Protocol

from services.llm_client import HttpPolicyWriter, SyncHttpPolicyWriter
from shared.config import ExperimentConfig, LlmEndpoint
from shared.control.factory import calls_llm_per_tick
from shared.llm.rule import RulePolicyWriter
from shared.llm.stub import StubFaults
from shared.llm.writers import (
    LlmRequest,
    LlmResponse,
    PolicyWriter,
    RoutedPolicyWriter,
    StubPolicyWriter,
)


class AsyncWriter(Protocol):
    async def complete(self, request: LlmRequest) -> LlmResponse: ...


@dataclass
class ThreadedStub:
    """A pure in-process writer (the stub when no HTTP stub is configured, the rule-based
    advisor) behind the async interface."""

    stub: PolicyWriter

    async def complete(self, request: LlmRequest) -> LlmResponse:
        return await asyncio.to_thread(self.stub.complete, request)


def stub_writer(cfg: ExperimentConfig) -> StubPolicyWriter:
    """The in-process deterministic stub with the configuration's seed, faults and latency."""
    faults = StubFaults.parse(cfg.llm.stub_faults) if cfg.llm.stub_faults else StubFaults()
    return StubPolicyWriter(cfg.seed, faults, cfg.llm.stub_latency_ms)


def slot_endpoint(cfg: ExperimentConfig, slot_index: int, stub_url: str | None = None) -> LlmEndpoint | None:
    """The HTTP endpoint robot `slot_index` calls, or None for the in-process stub."""
    endpoint = cfg.endpoint_for(cfg.robots[slot_index]) if cfg.llm.backend == "http" else None
    if endpoint is None and stub_url:
        endpoint = LlmEndpoint(base_url=stub_url, response_format="none")
    return endpoint


def sync_writer(cfg: ExperimentConfig, slot_index: int, stub_url: str | None = None) -> PolicyWriter:
    """Robot `slot_index`'s blocking writer (thread-safe)."""
    if cfg.llm.backend == "rule":
        return RulePolicyWriter(cfg.seed)
    endpoint = slot_endpoint(cfg, slot_index, stub_url)
    return SyncHttpPolicyWriter(endpoint, cfg.seed) if endpoint is not None else stub_writer(cfg)


def async_writer(cfg: ExperimentConfig, slot_index: int, stub_url: str | None = None) -> AsyncWriter:
    """Robot `slot_index`'s async writer (close it with `aclose()` where it has one)."""
    if cfg.llm.backend == "rule":
        return ThreadedStub(RulePolicyWriter(cfg.seed))
    endpoint = slot_endpoint(cfg, slot_index, stub_url)
    return HttpPolicyWriter(endpoint, cfg.seed) if endpoint is not None else ThreadedStub(stub_writer(cfg))


def tick_writer(cfg: ExperimentConfig, slot_index: int, stub_url: str | None = None) -> PolicyWriter | None:
    """The blocking writer robot `slot_index`'s controller calls every tick; None for controllers
    that make no tick-level calls."""
    return sync_writer(cfg, slot_index, stub_url) if calls_llm_per_tick(cfg) else None


def roster_writer(cfg: ExperimentConfig) -> PolicyWriter:
    """The in-process runner's writer for the whole roster: each robot's own endpoint behind one
    `RoutedPolicyWriter` (backend `http`), the rule-based advisor (backend `rule`), else the stub."""
    if cfg.llm.backend == "rule":
        return RulePolicyWriter(cfg.seed)
    if cfg.llm.backend != "http":
        return stub_writer(cfg)
    writers: dict[str, PolicyWriter] = {}
    for index, slot in enumerate(cfg.robots):
        if cfg.endpoint_for(slot) is None:  # unreachable: ExperimentConfig validates the endpoints
            raise ValueError(f"robot {slot.robot_id} has no LLM endpoint")
        writers[slot.robot_id] = sync_writer(cfg, index)
    return RoutedPolicyWriter(writers)
