"""The one LLM-writer factory (services/llm_writers.py): which writer each robot gets."""

from __future__ import annotations

from typing import Any

from services.llm_client import HttpPolicyWriter, SyncHttpPolicyWriter
from services.llm_writers import (
    ThreadedStub,
    async_writer,
    roster_writer,
    slot_endpoint,
    stub_writer,
    sync_writer,
    tick_writer,
)
from shared.config import ExperimentConfig, resolve_config
from shared.llm.stub import StubFaults
from shared.llm.writers import RoutedPolicyWriter, StubPolicyWriter


def _cfg(preset: str = "C4", **over: Any) -> ExperimentConfig:
    return resolve_config(preset, overrides=[("seed", 7), *over.items()])


def _http(**over: Any) -> ExperimentConfig:
    return _cfg(**{"llm.backend": "http", "llm.endpoint": {"base_url": "http://llm.test/v1"}}, **over)


def test_the_stub_carries_seed_faults_and_latency() -> None:
    assert stub_writer(_cfg()) == StubPolicyWriter(7, StubFaults(), 0.0)
    cfg = _cfg(**{"llm.stub_faults": "garbage=0.5", "llm.stub_latency_ms": 3.0})
    assert stub_writer(cfg) == StubPolicyWriter(7, StubFaults.parse("garbage=0.5"), 3.0)


def test_the_roster_writer_is_the_stub_or_one_http_writer_per_robot() -> None:
    assert roster_writer(_cfg()) == stub_writer(_cfg())
    routed = roster_writer(_http())
    assert isinstance(routed, RoutedPolicyWriter)
    assert sorted(routed.writers) == ["r1", "r2", "r3"]
    for writer in routed.writers.values():
        assert isinstance(writer, SyncHttpPolicyWriter)
        writer.close()


def test_a_robot_calls_its_endpoint_else_the_stub_url_else_the_stub() -> None:
    stub, http = _cfg(), _http()
    assert slot_endpoint(stub, 0) is None
    assert isinstance(sync_writer(stub, 0), StubPolicyWriter)
    assert async_writer(stub, 0) == ThreadedStub(stub_writer(stub))
    writer = sync_writer(http, 1)
    assert isinstance(writer, SyncHttpPolicyWriter)
    writer.close()
    assert isinstance(async_writer(http, 1), HttpPolicyWriter)
    endpoint = slot_endpoint(stub, 2, "http://stub.test")
    assert endpoint is not None
    assert (endpoint.base_url, endpoint.response_format) == ("http://stub.test", "none")
    writer = sync_writer(stub, 2, "http://stub.test")
    assert isinstance(writer, SyncHttpPolicyWriter)
    writer.close()
    assert slot_endpoint(http, 0, "http://stub.test") == http.endpoint_for(http.robots[0])


def test_only_the_tick_llm_controller_gets_a_tick_writer() -> None:
    assert tick_writer(_cfg(), 0) is None
    assert tick_writer(_cfg("C3"), 0) is None
    assert tick_writer(_cfg("LLM-per-tick"), 0) == stub_writer(_cfg("LLM-per-tick"))
