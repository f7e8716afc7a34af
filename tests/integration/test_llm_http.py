"""The HTTP stub LLM server and the OpenAI-compatible client: in memory (ASGITransport,
MockTransport) and over real loopback HTTP."""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import orjson
import pytest
from pydantic import ValidationError

from services.llm_client import HttpPolicyWriter, SyncHttpPolicyWriter
from services.llm_client.api_key import MissingApiKey
from services.llm_stub import (
    StubServerSettings,
    TransportFault,
    background_server,
    create_app,
    pick_transport_fault,
)
from shared.config import PAPER_MODELS, LlmEndpoint
from shared.llm.stub import StubFaults, estimate_tokens, stub_reply
from shared.llm.writers import LlmRequest, StubPolicyWriter, complete_all
from shared.policy.prompts import policy_json_schema
from tests.helpers import REPO, loopback_port, paper_messages, ready_info

MESSAGES = [
    {"role": "system", "content": "You write robot policies."},
    {"role": "user", "content": "Write the initial policy for round 1 of 30."},
]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("STUB_"):
            monkeypatch.delenv(name)


def llm_request(robot_id: str = "r1", model: str = "Phi-4") -> LlmRequest:
    return LlmRequest(
        robot_id=robot_id,
        model=model,
        policy_round=1,
        stage="init",
        mode=None,
        messages=tuple(paper_messages(model, robot_id)),
    )


# ---------------------------------------------------------------------------------------------
# The stub server, in memory


def stub_client(**settings: Any) -> httpx.AsyncClient:
    app = create_app(StubServerSettings(**settings))
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://stub")


async def chat(client: httpx.AsyncClient, body: Any, attempt: int | None = None) -> httpx.Response:
    headers = {} if attempt is None else {"x-crossllm-attempt": str(attempt)}
    content = body if isinstance(body, bytes) else orjson.dumps(body)
    return await client.post("/v1/chat/completions", content=content, headers=headers)


async def test_completion_has_the_openai_shape_and_the_stub_reply() -> None:
    async with stub_client() as client:
        response = await chat(client, {"model": "Phi-4", "messages": MESSAGES, "seed": 7, "temperature": 0.2})
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/json"
    body = response.json()
    assert set(body) == {"id", "object", "created", "model", "system_fingerprint", "choices", "usage"}
    assert body["object"] == "chat.completion" and body["model"] == "Phi-4"
    assert body["system_fingerprint"] == "fp_crossllm_stub"
    assert isinstance(body["created"], int) and body["id"].startswith("chatcmpl-")
    (choice,) = body["choices"]
    assert choice["index"] == 0 and choice["finish_reason"] == "stop"
    assert choice["message"]["role"] == "assistant"
    content = choice["message"]["content"]
    assert content == stub_reply(7, "Phi-4", MESSAGES)
    prompt_tokens = estimate_tokens("".join(m["content"] for m in MESSAGES))
    assert body["usage"] == {
        "prompt_tokens": prompt_tokens,
        "completion_tokens": estimate_tokens(content),
        "total_tokens": prompt_tokens + estimate_tokens(content),
    }


async def test_replies_are_deterministic_and_honour_the_seed() -> None:
    messages = paper_messages()
    async with stub_client(seed=3) as client:
        first = await chat(client, {"model": "Phi-4", "messages": messages, "seed": 11})
        again = await chat(client, {"model": "Phi-4", "messages": messages, "seed": 11})
        other = await chat(client, {"model": "Phi-4", "messages": messages, "seed": 12})
        unseeded = await chat(client, {"model": "Phi-4", "messages": messages})
    assert first.content == again.content
    assert first.json()["choices"][0]["message"]["content"] == stub_reply(11, "Phi-4", messages)
    assert other.json()["choices"][0]["message"]["content"] == stub_reply(12, "Phi-4", messages)
    assert (
        other.json()["choices"][0]["message"]["content"] != first.json()["choices"][0]["message"]["content"]
    )
    assert unseeded.json()["choices"][0]["message"]["content"] == stub_reply(3, "Phi-4", messages)


async def test_unknown_fields_and_extra_message_keys_are_ignored() -> None:
    named = [{**m, "name": "robot"} for m in MESSAGES]
    body = {
        "model": "Phi-4",
        "messages": named,
        "seed": 1,
        "n": 1,
        "user": "robot-1",
        "logit_bias": {"50256": -100},
    }
    async with stub_client() as client:
        response = await chat(client, body)
    assert response.json()["choices"][0]["message"]["content"] == stub_reply(1, "Phi-4", MESSAGES)


async def test_any_model_name_is_served_and_content_faults_apply() -> None:
    async with stub_client(faults="garbage=1") as client:
        response = await chat(client, {"model": "acme/some-model:v2", "messages": MESSAGES, "seed": 0})
    body = response.json()
    assert response.status_code == 200 and body["model"] == "acme/some-model:v2"
    expected = stub_reply(0, "acme/some-model:v2", MESSAGES, StubFaults(garbage=1.0))
    assert body["choices"][0]["message"]["content"] == expected
    assert expected != stub_reply(0, "acme/some-model:v2", MESSAGES)


async def test_models_and_health() -> None:
    async with stub_client() as client:
        models = (await client.get("/v1/models")).json()
        health = await client.get("/health")
        healthz = await client.get("/healthz")
        missing = await client.get("/v2/nothing")
        wrong_method = await client.get("/v1/chat/completions")
    assert models["object"] == "list"
    assert [m["id"] for m in models["data"]] == list(PAPER_MODELS)
    assert all(m["object"] == "model" for m in models["data"])
    assert health.json() == {"status": "ok"} == healthz.json()
    assert missing.status_code == 404 and "error" in missing.json()
    assert wrong_method.status_code == 405 and "error" in wrong_method.json()


def test_settings_read_the_stub_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STUB_PORT", "8123")
    monkeypatch.setenv("STUB_MODELS", "a, b")
    monkeypatch.setenv("STUB_HTTP_500", "0.25")
    settings = StubServerSettings()
    assert (settings.port, settings.models, settings.http_500) == (8123, ["a", "b"], 0.25)
    monkeypatch.setenv("STUB_MODELS", '["x"]')
    assert StubServerSettings().models == ["x"]
    with pytest.raises(ValidationError, match="unknown fault kind"):
        StubServerSettings(faults="gremlins=0.5")
    with pytest.raises(ValidationError):
        StubServerSettings(http_429=1.5)


BAD_BODIES: list[tuple[bytes | Any, str]] = [
    (b"{not json", "not valid JSON"),
    (b"\xff\xfe", "not valid JSON"),
    ([1, 2], "must be a JSON object"),
    ({"messages": MESSAGES}, "'model' is required"),
    ({"model": "", "messages": MESSAGES}, "'model' is required"),
    ({"model": 3, "messages": MESSAGES}, "'model' is required"),
    ({"model": "Phi-4"}, "'messages' is required"),
    ({"model": "Phi-4", "messages": "hello"}, "'messages' is required"),
    ({"model": "Phi-4", "messages": []}, "(empty)"),
    ({"model": "Phi-4", "messages": ["hello"]}, "messages[0] must be an object"),
    ({"model": "Phi-4", "messages": [{"role": "user"}]}, "messages[0].content must be a string"),
    ({"model": "Phi-4", "messages": [MESSAGES[0], {"role": "user", "content": None}]}, "messages[1].content"),
    ({"model": "Phi-4", "messages": [{"role": 5, "content": "x"}]}, "messages[0].role must be a string"),
    ({"model": "Phi-4", "messages": MESSAGES, "seed": "1"}, "'seed' must be an integer"),
    ({"model": "Phi-4", "messages": MESSAGES, "seed": 1.5}, "'seed' must be an integer"),
    ({"model": "Phi-4", "messages": MESSAGES, "seed": True}, "'seed' must be an integer"),
]


@pytest.mark.parametrize(("body", "fragment"), BAD_BODIES)
async def test_bad_requests_are_400_with_an_openai_error(body: Any, fragment: str) -> None:
    async with stub_client() as client:
        response = await chat(client, body)
    assert response.status_code == 400
    error = response.json()["error"]
    assert error["type"] == "invalid_request_error"
    assert fragment in error["message"]


async def test_bad_attempt_header_is_400() -> None:
    async with stub_client() as client:
        response = await client.post(
            "/v1/chat/completions",
            content=orjson.dumps({"model": "Phi-4", "messages": MESSAGES}),
            headers={"x-crossllm-attempt": "second"},
        )
    assert response.status_code == 400 and "x-crossllm-attempt" in response.json()["error"]["message"]


async def test_transport_faults_at_probability_one() -> None:
    body = {"model": "Phi-4", "messages": MESSAGES, "seed": 0}
    async with stub_client(http_429=1.0) as client:
        limited = await chat(client, body)
    assert limited.status_code == 429 and limited.headers["retry-after"] == "0"
    assert limited.json()["error"]["type"] == "rate_limit_error"
    async with stub_client(http_500=1.0) as client:
        failed = await chat(client, body)
    assert failed.status_code == 500 and failed.json()["error"]["type"] == "server_error"
    async with stub_client(timeout=1.0, timeout_sleep_s=0.2) as client:
        start = time.perf_counter()
        slow = await chat(client, body)
        assert time.perf_counter() - start >= 0.2
    assert slow.status_code == 200 and slow.json()["choices"][0]["message"]["content"]


async def test_malformed_bodies_are_unparseable_or_lack_choices() -> None:
    kinds = set()
    async with stub_client(malformed=1.0) as client:
        for seed in range(12):
            response = await chat(client, {"model": "Phi-4", "messages": MESSAGES, "seed": seed})
            assert response.status_code == 200
            try:
                data = orjson.loads(response.content)
            except orjson.JSONDecodeError:
                kinds.add("not json")
            else:
                assert "choices" not in data
                kinds.add("no choices")
    assert kinds == {"not json", "no choices"}


async def test_a_retry_can_succeed_where_the_first_attempt_failed() -> None:
    odds: dict[TransportFault, float] = {"http_500": 0.5}
    seed = next(
        s
        for s in range(64)
        if pick_transport_fault(odds, s, "Phi-4", MESSAGES, 0) == "http_500"
        and pick_transport_fault(odds, s, "Phi-4", MESSAGES, 1) is None
    )
    body = {"model": "Phi-4", "messages": MESSAGES, "seed": seed}
    async with stub_client(http_500=0.5) as client:
        assert (await chat(client, body, attempt=0)).status_code == 500
        assert (await chat(client, body, attempt=0)).status_code == 500  # same attempt, same fault
        assert (await chat(client, body, attempt=1)).status_code == 200


async def test_latency_is_slept() -> None:
    async with stub_client(latency_ms=100) as client:
        start = time.perf_counter()
        response = await chat(client, {"model": "Phi-4", "messages": MESSAGES})
    assert response.status_code == 200 and time.perf_counter() - start >= 0.1


# ---------------------------------------------------------------------------------------------
# The client, against scripted transports

Script = list[httpx.Response | Exception]


def ok(content: str = '{"step_size": 1.0}', **extra: Any) -> httpx.Response:
    body = {
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
        ],
        "usage": {"prompt_tokens": 120, "completion_tokens": 40, "total_tokens": 160},
        **extra,
    }
    return httpx.Response(200, json=body)


def error(status: int, message: str = "boom", headers: dict[str, str] | None = None) -> httpx.Response:
    return httpx.Response(status, json={"error": {"message": message, "type": "x"}}, headers=headers)


class Scripted:
    """A MockTransport handler answering from a script (the last item repeats), recording requests."""

    def __init__(self, *script: httpx.Response | Exception) -> None:
        self.script = list(script)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        item = self.script[min(len(self.requests), len(self.script)) - 1]
        if isinstance(item, Exception):
            raise item
        return item

    @property
    def attempts(self) -> list[str]:
        return [r.headers["x-crossllm-attempt"] for r in self.requests]

    def body(self, i: int = 0) -> Any:
        return orjson.loads(self.requests[i].content)


class Sleeps:
    def __init__(self) -> None:
        self.calls: list[float] = []

    async def __call__(self, seconds: float) -> None:
        self.calls.append(seconds)


def endpoint(**fields: Any) -> LlmEndpoint:
    return LlmEndpoint(base_url="http://llm.test/v1", **fields)


def writer(handler: Scripted, sleeps: Sleeps, clock: Callable[[], float] | None = None, **fields: Any) -> Any:
    return HttpPolicyWriter(
        endpoint(**fields),
        seed=5,
        transport=httpx.MockTransport(handler),
        sleep=sleeps,
        clock=clock or time.perf_counter,
    )


def fake_clock(*values: float) -> Callable[[], float]:
    it = iter(values)
    return lambda: next(it)


async def test_success_records_text_usage_status_and_latency() -> None:
    handler, sleeps = Scripted(ok("hello policy")), Sleeps()
    async with writer(handler, sleeps, clock=fake_clock(10.0, 10.25)) as client:
        response = await client.complete(llm_request())
    assert response.text == "hello policy"
    assert (response.prompt_tokens, response.completion_tokens) == (120, 40)
    assert (response.http_status, response.retries, response.error) == (200, 0, None)
    assert response.latency_ms == pytest.approx(250.0)
    assert response.extra == {"finish_reason": "stop"}
    (request,) = handler.requests
    assert request.method == "POST" and str(request.url) == "http://llm.test/v1/chat/completions"
    assert handler.attempts == ["0"] and "authorization" not in request.headers
    body = handler.body()
    assert body["model"] == "Phi-4" and body["seed"] == 5 and body["max_tokens"] == 800
    assert body["messages"] == paper_messages()
    assert "temperature" not in body and sleeps.calls == []


async def test_temperature_and_max_tokens_follow_the_endpoint() -> None:
    handler = Scripted(ok())
    async with writer(handler, Sleeps(), temperature=0.3, max_tokens=None) as client:
        await client.complete(llm_request())
    assert handler.body()["temperature"] == 0.3 and "max_tokens" not in handler.body()


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        ("json_schema", {"type": "json_schema", "json_schema": {"name": "policy", "strict": True}}),
        ("json_object", {"type": "json_object"}),
        ("none", None),
    ],
)
async def test_response_format_per_mode(mode: str, expected: dict[str, Any] | None) -> None:
    handler = Scripted(ok())
    async with writer(handler, Sleeps(), response_format=mode) as client:
        await client.complete(llm_request())
    sent = handler.body().get("response_format")
    if expected is None:
        assert sent is None
    else:
        if mode == "json_schema":
            expected["json_schema"]["schema"] = policy_json_schema()
        assert sent == expected


def timeout_error() -> Exception:
    return httpx.ReadTimeout(
        "timed out", request=httpx.Request("POST", "http://llm.test/v1/chat/completions")
    )


def connect_error() -> Exception:
    return httpx.ConnectError("refused", request=httpx.Request("POST", "http://llm.test/v1/chat/completions"))


@pytest.mark.parametrize(
    ("failure", "sleep"),
    [
        (error(429, headers={"Retry-After": "0"}), 0.0),
        (error(500), 0.5),
        (error(503), 0.5),
        (timeout_error(), 0.5),
        (connect_error(), 0.5),
        (httpx.Response(200, content=b'{"choices": [{"mess'), 0.5),
        (httpx.Response(200, json={"id": "x", "usage": {}}), 0.5),
        (httpx.Response(200, json={"choices": [{"message": {"role": "assistant", "content": None}}]}), 0.5),
    ],
    ids=["429", "500", "503", "timeout", "connect", "not-json", "no-choices", "null-content"],
)
async def test_retryable_failures_are_retried(failure: httpx.Response | Exception, sleep: float) -> None:
    handler, sleeps = Scripted(failure, ok("second time lucky")), Sleeps()
    async with writer(handler, sleeps) as client:
        response = await client.complete(llm_request())
    assert response.text == "second time lucky"
    assert (response.retries, response.http_status, response.error) == (1, 200, None)
    assert handler.attempts == ["0", "1"] and sleeps.calls == [sleep]


async def test_gives_up_after_max_retries_with_exponential_backoff() -> None:
    handler, sleeps = Scripted(error(500, "overloaded")), Sleeps()
    async with writer(handler, sleeps, max_retries=3, backoff_s=0.5) as client:
        response = await client.complete(llm_request())
    assert response.text is None and response.retries == 3 and response.http_status == 500
    assert response.error == "HTTP 500 after 3 retries: overloaded"
    assert handler.attempts == ["0", "1", "2", "3"] and sleeps.calls == [0.5, 1.0, 2.0]


async def test_timeouts_and_connection_errors_give_up_without_a_status() -> None:
    handler, sleeps = Scripted(timeout_error()), Sleeps()
    async with writer(handler, sleeps, max_retries=2, timeout_s=60.0) as client:
        response = await client.complete(llm_request())
    assert (response.text, response.http_status, response.retries) == (None, None, 2)
    assert response.error == "timeout after 2 retries: no response within 60.0 s (ReadTimeout)"
    handler = Scripted(connect_error())
    async with writer(handler, sleeps, max_retries=0, unreachable_s=0.0) as client:
        response = await client.complete(llm_request())
    assert response.error == "connection error: ConnectError: refused" and response.retries == 0


async def test_a_server_not_listening_is_waited_for_past_max_retries() -> None:
    """A restarting LLM server (connection refused) is retried until `unreachable_s` of backoff:
    a stub or model server restarted by its supervisor costs no fallback policy."""
    back = Scripted(connect_error(), connect_error(), connect_error(), connect_error(), ok("back again"))
    sleeps = Sleeps()
    async with writer(back, sleeps, max_retries=1, backoff_s=0.5, unreachable_s=60.0) as client:
        response = await client.complete(llm_request())
    assert (response.text, response.retries, response.error) == ("back again", 4, None)
    assert sleeps.calls == [0.5, 1.0, 2.0, 4.0]
    gone, sleeps = Scripted(connect_error()), Sleeps()
    async with writer(gone, sleeps, max_retries=1, backoff_s=0.5, unreachable_s=5.0) as client:
        response = await client.complete(llm_request())
    assert response.retries == 4 and sleeps.calls == [0.5, 1.0, 2.0, 4.0]  # slept 7.5 >= 5: given up
    assert response.error == "connection error after 4 retries: ConnectError: refused"
    busy, sleeps = Scripted(error(503)), Sleeps()  # a server that answers is not waited for
    async with writer(busy, sleeps, max_retries=1, backoff_s=0.5, unreachable_s=60.0) as client:
        response = await client.complete(llm_request())
    assert response.retries == 1 and sleeps.calls == [0.5]


async def test_malformed_final_failure_says_why() -> None:
    handler = Scripted(httpx.Response(200, json={"object": "chat.completion"}))
    async with writer(handler, Sleeps(), max_retries=1) as client:
        response = await client.complete(llm_request())
    assert response.error == "malformed response body after 1 retries: no choices"
    assert response.http_status == 200 and response.text is None


@pytest.mark.parametrize("status", [400, 401, 404, 422])
async def test_other_4xx_are_not_retried(status: int) -> None:
    handler, sleeps = Scripted(error(status, "bad thing")), Sleeps()
    async with writer(handler, sleeps) as client:
        response = await client.complete(llm_request())
    assert (response.text, response.retries, response.http_status) == (None, 0, status)
    assert response.error == f"HTTP {status}: bad thing"
    assert len(handler.requests) == 1 and sleeps.calls == []


@pytest.mark.parametrize(
    ("headers", "slept"),
    [({"Retry-After": "7"}, 7.0), ({"Retry-After": "999"}, 30.0), ({"retry-after-ms": "250"}, 0.25)],
)
async def test_retry_after_is_honoured_and_capped(headers: dict[str, str], slept: float) -> None:
    handler, sleeps = Scripted(error(429, headers=headers), ok()), Sleeps()
    async with writer(handler, sleeps, backoff_s=0.5) as client:
        response = await client.complete(llm_request())
    assert response.retries == 1 and sleeps.calls == [slept]


async def test_api_key_is_sent_but_never_shown(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    secret = "sk-test-0123456789abcdef"
    monkeypatch.setenv("CROSSLLM_TEST_KEY", secret)
    echo = error(401, f"invalid api key {secret}")
    handler, sleeps = Scripted(error(500, f"upstream rejected Bearer {secret}"), echo), Sleeps()
    caplog.set_level(logging.DEBUG)
    async with writer(handler, sleeps, api_key_env="CROSSLLM_TEST_KEY") as client:
        response = await client.complete(llm_request())
        shown = [repr(client), str(client), repr(client._call), repr(response), caplog.text]
    assert all(r.headers["authorization"] == f"Bearer {secret}" for r in handler.requests)
    assert response.error == "HTTP 401 after 1 retries: invalid api key ***"
    assert "CROSSLLM_TEST_KEY" in repr(client)
    for text in shown:
        assert secret not in text


def test_missing_api_key_variable_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CROSSLLM_ABSENT_KEY", raising=False)
    with pytest.raises(MissingApiKey, match="CROSSLLM_ABSENT_KEY"):
        HttpPolicyWriter(endpoint(api_key_env="CROSSLLM_ABSENT_KEY"), seed=0)
    monkeypatch.setenv("CROSSLLM_ABSENT_KEY", "  ")
    with pytest.raises(MissingApiKey, match="not set or empty"):
        SyncHttpPolicyWriter(endpoint(api_key_env="CROSSLLM_ABSENT_KEY"), seed=0)


def test_sync_writer_retries_and_serves_threads() -> None:
    handler = Scripted(error(500), ok("ok"))
    sleeps: list[float] = []
    with SyncHttpPolicyWriter(
        endpoint(backoff_s=0.25), seed=5, transport=httpx.MockTransport(handler), sleep=sleeps.append
    ) as client:
        first = client.complete(llm_request())
        many = complete_all(client, [llm_request(f"r{i}") for i in range(1, 4)])
    assert (first.text, first.retries, sleeps) == ("ok", 1, [0.25])
    assert [r.text for r in many] == ["ok"] * 3


async def test_writer_through_the_stub_app_matches_the_in_process_stub() -> None:
    """The transport changes nothing: same seed => the same reply as StubPolicyWriter."""
    transport = httpx.ASGITransport(app=create_app(StubServerSettings(http_500=0.5)))
    async with HttpPolicyWriter(
        endpoint(max_retries=10, backoff_s=0.0, response_format="none"),
        seed=9,
        transport=transport,
        sleep=Sleeps(),
    ) as client:
        requests = [llm_request(f"r{i}", model) for i, model in enumerate(PAPER_MODELS, start=1)]
        responses = await asyncio.gather(*(client.complete(r) for r in requests))
    for request, response in zip(requests, responses, strict=True):
        expected = StubPolicyWriter(seed=9).complete(request)
        assert response.text == expected.text and response.error is None
        assert (response.prompt_tokens, response.completion_tokens) == (
            expected.prompt_tokens,
            expected.completion_tokens,
        )


# ---------------------------------------------------------------------------------------------
# Over real loopback HTTP


@pytest.fixture
def live_stub() -> Iterator[Callable[..., Any]]:
    def start(**settings: Any) -> Any:
        return background_server(StubServerSettings(port=0, **settings))

    yield start


def test_background_server_serves_models_and_health(live_stub: Callable[..., Any]) -> None:
    with live_stub(models=["m1"]) as base_url:
        assert httpx.get(f"{base_url}/models", timeout=5).json()["data"][0]["id"] == "m1"
        assert httpx.get(base_url.removesuffix("/v1") + "/health", timeout=5).json() == {"status": "ok"}


async def test_async_and_sync_clients_over_http_with_server_errors(live_stub: Callable[..., Any]) -> None:
    requests = [llm_request(f"r{i}", model) for i, model in enumerate(PAPER_MODELS, start=1)]
    # A seed whose first request fails its first attempt, so retries happen end to end.
    seed = next(
        s
        for s in range(64)
        if pick_transport_fault({"http_500": 0.5}, s, "Llama-3.3-70B-Instruct", requests[0].messages, 0)
    )
    with live_stub(http_500=0.5) as base_url:
        # as a run's robots talk to the stub: no response_format, the habitual replies
        config = LlmEndpoint(
            base_url=base_url, max_retries=10, backoff_s=0.0, timeout_s=5.0, response_format="none"
        )
        async with HttpPolicyWriter(config, seed=seed) as client:
            async_responses = await asyncio.gather(*(client.complete(r) for r in requests))
        with SyncHttpPolicyWriter(config, seed=seed) as sync_client:
            sync_responses = await asyncio.to_thread(complete_all, sync_client, requests)
    expected = [StubPolicyWriter(seed=seed).complete(r).text for r in requests]
    for responses in (async_responses, sync_responses):
        assert [r.error for r in responses] == [None] * 3
        assert [r.text for r in responses] == expected
        assert all(r.http_status == 200 for r in responses)
    assert sum(r.retries for r in async_responses) > 0
    assert [r.retries for r in async_responses] == [r.retries for r in sync_responses]  # deterministic


def test_client_timeout_against_a_stalling_server(live_stub: Callable[..., Any]) -> None:
    with live_stub(timeout=1.0, timeout_sleep_s=1.0) as base_url:
        config = LlmEndpoint(base_url=base_url, max_retries=1, backoff_s=0.0, timeout_s=0.2)
        with SyncHttpPolicyWriter(config, seed=0) as client:
            response = client.complete(llm_request())
    assert response.text is None and response.http_status is None and response.retries == 1
    assert response.error is not None and response.error.startswith("timeout after 1 retries")


def test_unreachable_llm_is_a_failed_call() -> None:
    port = loopback_port()
    config = LlmEndpoint(
        base_url=f"http://127.0.0.1:{port}/v1", max_retries=2, backoff_s=0.0, timeout_s=2.0, unreachable_s=0.0
    )
    with SyncHttpPolicyWriter(config, seed=0) as client:
        response = client.complete(llm_request())
    assert response.text is None and response.retries == 2
    assert response.error is not None and response.error.startswith("connection error after 2 retries")


def test_python_dash_m_serves_the_stub(tmp_path: Path) -> None:
    ready = tmp_path / "stub.ready.json"
    env = {**os.environ, "STUB_SEED": "2", "CROSSLLM_READY_FILE": str(ready)}
    process = subprocess.Popen(
        [sys.executable, "-m", "services.llm_stub", "--port", "0"],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        url = ready_info(ready, process, "the stub server")["url"]
        port = int(url.rsplit(":", 1)[1].removesuffix("/v1"))
        deadline = time.monotonic() + 15
        for _ in itertools.count():
            try:
                body = {"model": "Phi-4", "messages": MESSAGES}
                reply = httpx.post(f"http://127.0.0.1:{port}/v1/chat/completions", json=body, timeout=2)
                break
            except httpx.TransportError:
                assert process.poll() is None, process.stderr.read() if process.stderr else ""
                assert time.monotonic() < deadline, "the stub server did not come up"
                time.sleep(0.05)
        assert reply.json()["choices"][0]["message"]["content"] == stub_reply(2, "Phi-4", MESSAGES)
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)
