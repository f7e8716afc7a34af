"""The LLM client's caps and fallbacks against the hostile server (`crossllm.testing.hostile_server`)
on 127.0.0.1, started in the test, with small timeouts."""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Iterator
from typing import Any

import pytest

from crossllm.testing.hostile import (
    CHUNK,
    CONTENT_VARIANTS,
    HOSTILE_KINDS,
    STATUS_5XX,
    VARIANTS,
    FaultPlan,
    HostileKind,
    layer_of,
    retry_after_variant,
)
from crossllm.testing.hostile_server import HostileServer
from services.llm_client import AttemptRecord, HttpPolicyWriter, SyncHttpPolicyWriter
from services.llm_client.reading import ORJSON_MAX_DEPTH
from shared.config import LlmEndpoint, resolve_config
from shared.llm.writers import LlmResponse
from shared.policy.schema import (
    DEFAULT_POLICY,
    TEXT_FIELD_MAX_CHARS,
)
from shared.robot.agent import RobotAgent
from shared.robot.boundary import install_reply

TIMEOUT_S = 0.4


# -- against a real hostile server on loopback -----------------------------------------------------
def _endpoint(server: HostileServer, **fields: Any) -> LlmEndpoint:
    values: dict[str, Any] = dict(
        timeout_s=TIMEOUT_S, max_retries=0, backoff_s=0.01, max_backoff_s=0.05, unreachable_s=0.0
    )
    return LlmEndpoint(base_url=server.base_url, response_format="none", **{**values, **fields})


@pytest.fixture
def hostile() -> Iterator[Any]:
    servers: list[HostileServer] = []

    def start(kind: HostileKind, variant: int | None = None, **plan: Any) -> HostileServer:
        pinned = {kind: variant} if variant is not None else {}
        fields: dict[str, Any] = {"stall_s": 2.0, "dribble_gap_s": 0.05, **plan}
        server = HostileServer(FaultPlan(rates={kind: 1.0}, pinned=pinned, **fields))
        server.start()
        servers.append(server)
        return server

    yield start
    for server in servers:
        server.stop()


class Recorder:
    def __init__(self) -> None:
        self.attempts: list[AttemptRecord] = []
        self.sleeps: list[float] = []

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)


def _complete(
    endpoint: LlmEndpoint, agent: RobotAgent | None = None, **kw: Any
) -> tuple[Any, Recorder, float]:
    agent = agent or RobotAgent(resolve_config("C3"), 0)
    recorder = Recorder()
    writer = SyncHttpPolicyWriter(
        endpoint, 0, sleep=recorder.sleep, on_attempt=recorder.attempts.append, **kw
    )
    request = agent.init_request()
    start = time.monotonic()
    response = writer.complete(request)
    return install_reply(agent, request, response), recorder, time.monotonic() - start


@pytest.mark.parametrize("variant", range(VARIANTS["huge_body"]), ids=["content-length", "chunked", "close"])
def test_a_10_mb_body_is_cut_at_the_byte_cap(hostile: Any, variant: int) -> None:
    server = hostile("huge_body", variant)
    call, recorder, elapsed = _complete(_endpoint(server, timeout_s=5.0, max_response_bytes=256 * 1024))
    (attempt,) = recorder.attempts
    assert attempt.bytes_read <= 256 * 1024 + CHUNK  # never the 10 MB
    if variant == 0:  # refused on its Content-Length alone
        assert attempt.bytes_read == 0
        assert re.search(r"Content-Length \d{8} exceeds the 262144-byte cap", call.row.error)
    else:
        assert attempt.bytes_read > 256 * 1024
        assert "more than 262144 bytes (max_response_bytes); cut off after" in call.row.error
    assert call.row.error.startswith("response too large")
    assert (call.row.parsed, call.row.fallback, call.row.http_status) == (False, "default", 200)
    assert elapsed < 5.0  # cut off at the cap, not at the 5 s timeout (it takes ~0.1 s here)


@pytest.mark.parametrize("variant", range(VARIANTS["dribble"]), ids=["body", "headers"])
def test_a_dribbling_server_is_cut_at_the_time_cap(hostile: Any, variant: int) -> None:
    """One byte every 50 ms never trips httpx's per-read timeout (0.4 s); the attempt cap does."""
    server = hostile("dribble", variant)
    call, recorder, elapsed = _complete(_endpoint(server))
    (attempt,) = recorder.attempts
    # cut at the cap: the dribble would go on for a minute (the slack is for a loaded machine)
    assert TIMEOUT_S <= attempt.seconds < TIMEOUT_S + 2.0 and elapsed < TIMEOUT_S + 2.5
    phase = "body incomplete after" if variant == 0 else "no response headers"
    assert call.row.error.startswith(f"timeout: attempt not complete within {TIMEOUT_S} s ({phase}")
    assert (call.row.parsed, call.row.fallback) == (False, "default")
    assert 0 < attempt.bytes_read < 20 if variant == 0 else attempt.bytes_read == 0


def test_the_async_writer_has_the_same_time_cap(hostile: Any) -> None:
    server = hostile("dribble", 0)

    async def call() -> tuple[LlmResponse, float]:
        async with HttpPolicyWriter(_endpoint(server, max_retries=1), 0, sleep=_no_sleep) as writer:
            start = time.monotonic()
            response = await writer.complete(RobotAgent(resolve_config("C3"), 0).init_request())
            return response, time.monotonic() - start

    response, elapsed = asyncio.run(call())
    assert response.text is None and response.retries == 1
    assert response.error is not None and response.error.startswith("timeout after 1 retries: attempt not")
    assert 2 * TIMEOUT_S <= elapsed < 2 * TIMEOUT_S + 2.5  # the dribble would go on for a minute


async def _no_sleep(seconds: float) -> None:
    return None


@pytest.mark.parametrize("variant", range(VARIANTS["http_429"]))
def test_retry_after_is_honoured_and_capped(hostile: Any, variant: int) -> None:
    """A 429 every attempt: the waits are the server's Retry-After, capped at max_backoff_s, or the
    backoff where the header is unreadable."""
    server = hostile("http_429", variant)
    endpoint = _endpoint(server, max_retries=2, backoff_s=0.01, max_backoff_s=0.05)
    call, recorder, _ = _complete(endpoint)
    asked = retry_after_variant(variant, time.time())[1]
    want = [min(asked, 0.05)] * 2 if asked is not None else [0.01, 0.02]
    assert recorder.sleeps == pytest.approx(want, abs=1e-3)
    assert (call.row.retries, call.row.http_status, call.row.fallback) == (2, 429, "default")
    assert call.row.error == "HTTP 429 after 2 retries: rate limit reached (injected)"


def _hostile_cases() -> list[tuple[HostileKind, int]]:
    return [(kind, variant) for kind in HOSTILE_KINDS for variant in range(VARIANTS[kind])]


def _expected_cause(kind: HostileKind, variant: int) -> str:
    causes = {
        "timeout": "timeout", "reset": "connection error", "http_429": "HTTP 429",
        "truncated": "malformed response body: not valid JSON: truncated",
        "huge_body": "response too large", "dribble": "timeout",
        "non_utf8": "malformed response body: not valid JSON: not UTF-8",
        "nan": ("malformed response body: not valid JSON: NaN literal",
                "malformed response body: not valid JSON: number out of range")[min(variant, 1)],
        "deep": f"malformed response body: not valid JSON: nested deeper than {ORJSON_MAX_DEPTH} levels",
        "not_policy": "malformed response body: no choices",
    }  # fmt: skip
    if kind == "http_5xx":
        return f"HTTP {STATUS_5XX[variant]}"
    return causes[kind]


@pytest.mark.parametrize(("kind", "variant"), _hostile_cases(), ids=lambda v: str(v))
def test_each_hostile_reply_gets_the_prescribed_fallback(
    hostile: Any, kind: HostileKind, variant: int
) -> None:
    """Every attempt meets the fault (max_retries=1): the row says parsed=false, the stage's
    fallback, and an error naming the cause; a content fault the parser can read is parsed (SPEC 2)."""
    server = hostile(kind, variant)
    agent = RobotAgent(resolve_config("C3"), 0)
    call, recorder, elapsed = _complete(_endpoint(server, max_retries=1), agent)
    row = call.row
    assert elapsed < 2 * TIMEOUT_S + 2.5  # two capped attempts (two 2 s stalls would take 4 s)
    assert all(a.bytes_read <= (1 << 20) + CHUNK for a in recorder.attempts)
    if layer_of(kind, variant) == "transport":
        assert (row.parsed, row.fallback, row.policy_source, row.retries) == (
            False, "default", "fallback_default", 1,
        )  # fmt: skip
        assert row.error.startswith(_expected_cause(kind, variant).replace(":", " after 1 retries:", 1))
        assert agent.policy == DEFAULT_POLICY
        # two attempts, the last one meeting the fault (the row's error says so); on a loaded
        # machine the first can meet the 0.4 s cap before the server has read it, unlogged there
        assert len(recorder.attempts) == 2 and 1 <= server.log.counts()["by_kind"][kind] <= 2
    elif CONTENT_VARIANTS[(kind, variant)]:
        assert (row.parsed, row.fallback, row.error, row.retries) == (True, "none", None, 0)
        if kind == "injection":
            for name, text in agent.texts.items():
                assert len(text) <= TEXT_FIELD_MAX_CHARS and "\x1b" not in text and "\x00" not in text, name
    else:
        assert (row.parsed, row.fallback, row.retries) == (False, "default", 0)
        assert row.error.startswith("unparseable reply: ")
        assert ("nested" in row.error) == (kind == "deep")


def test_a_failed_refinement_keeps_the_previous_policy(hostile: Any) -> None:
    server = hostile("reset", 0)
    agent = RobotAgent(resolve_config("C3"), 0)
    install_reply(agent, agent.init_request(), LlmResponse(text='{"step_size": 2.5}'))
    before = agent.policy
    agent.begin_round(1)
    request = agent.refine_request(None)
    writer = SyncHttpPolicyWriter(_endpoint(server, max_retries=1), 0, sleep=lambda s: None)
    call = install_reply(agent, request, writer.complete(request))
    assert agent.policy == before and before.step_size == 2.5
    assert (call.row.stage, call.row.parsed, call.row.fallback) == ("refine", False, "previous")
    assert call.row.error == (
        "connection error after 1 retries: ReadError: the server closed or reset the connection"
    )


def test_only_a_refused_connection_is_waited_for_past_max_retries(hostile: Any) -> None:
    """unreachable_s is for a server that is not listening (restarting), not for one that answers
    and then resets: a reset is retried max_retries times, no more."""
    server = hostile("reset", 2)
    call, recorder, _ = _complete(_endpoint(server, max_retries=1, unreachable_s=60.0))
    assert call.row.retries == 1 and len(recorder.attempts) == 2
