"""The stub LLM as the official `openai` client sees it (issue #10 item 4): a real stub process
(`python -m services.llm_stub`) on 127.0.0.1, called with openai.OpenAI and
openai.AsyncOpenAI, plus raw httpx checks of the SSE framing.

Expected values are written out (token counts from the stub's 4-characters-a-token rule, the
chunk layout, the error bodies); the reply texts themselves come from `stub_reply`, the function
the stub must serve unchanged.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import jsonschema
import openai
import pytest

from services.llm_client import SyncHttpPolicyWriter
from services.llm_stub.transport import malformed_variant
from shared.config import PAPER_MODELS, LlmEndpoint
from shared.llm.stub import stub_reply
from shared.llm.writers import LlmRequest, StubPolicyWriter
from shared.policy.parsing import parse_policy_reply
from shared.policy.prompts import policy_json_schema
from tests.helpers import REPO, paper_messages, ready_info

FENCED = "Llama-3.3-70B-Instruct"  # writes ```json fences with prose around them
BARE = "Phi-4"  # writes one line of bare JSON
PREFIXED = "Llama-3.1-70B-Instruct"  # writes "Here is the initial policy:" before the JSON
SCHEMA = policy_json_schema()
JSON_SCHEMA_FORMAT: Any = {
    "type": "json_schema",
    "json_schema": {"name": "policy", "strict": True, "schema": SCHEMA},
}


def tokens(text: str) -> int:
    """The stub's usage rule written out: a token per 4 characters, rounded up."""
    return -(-len(text) // 4)


# ------------------------------------------------------------------------------------ the servers
def _start(env: dict[str, str]) -> Iterator[str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("STUB_")}
    ready = Path(tempfile.mkdtemp(prefix="stub-ready-")) / "ready.json"
    process = subprocess.Popen(
        [sys.executable, "-m", "services.llm_stub", "--port", "0"],
        cwd=REPO,
        env={**clean, **env, "CROSSLLM_READY_FILE": str(ready)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        base = ready_info(ready, process, "the stub server")["url"].removesuffix("/v1")
        deadline = time.monotonic() + 60.0
        while True:
            try:
                if httpx.get(f"{base}/health", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert process.poll() is None, process.stderr.read().decode() if process.stderr else ""
            assert time.monotonic() < deadline, "the stub server did not come up within 60 s"
            time.sleep(0.05)
        yield f"{base}/v1"
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)
        if process.stderr is not None:
            process.stderr.close()
        shutil.rmtree(ready.parent, ignore_errors=True)


@pytest.fixture(scope="module")
def stub_url() -> Iterator[str]:
    """The stub as `crossllm run` starts it: seed 0, no faults, response_format honoured."""
    yield from _start({"STUB_SEED": "0"})


@pytest.fixture(scope="module")
def faulty_url() -> Iterator[str]:
    """Every attempt draws the `malformed` transport fault."""
    yield from _start({"STUB_MALFORMED": "1.0"})


@pytest.fixture
def client(stub_url: str) -> Iterator[openai.OpenAI]:
    with openai.OpenAI(base_url=stub_url, api_key="sk-none", max_retries=0, timeout=20.0) as c:
        yield c


# ------------------------------------------------------------------------------------ models
def test_models_list_and_retrieve(client: openai.OpenAI) -> None:
    listed = client.models.list()
    assert [m.id for m in listed.data] == list(PAPER_MODELS)
    assert {(m.object, m.owned_by, m.created) for m in listed.data} == {("model", "crossllm-stub", 0)}
    phi = client.models.retrieve("Phi-4")
    assert (phi.id, phi.object, phi.owned_by) == ("Phi-4", "model", "crossllm-stub")
    with pytest.raises(openai.NotFoundError) as caught:
        client.models.retrieve("gpt-none")
    assert caught.value.status_code == 404
    assert caught.value.body == {
        "message": "The model `gpt-none` does not exist (the stub lists: "
        "Llama-3.3-70B-Instruct, Phi-4, Llama-3.1-70B-Instruct)",
        "type": "invalid_request_error",
        "param": "model",
        "code": "model_not_found",
    }


# ------------------------------------------------------------------------------------ completions
def test_completion_is_the_stub_reply_in_openai_shape(client: openai.OpenAI) -> None:
    messages = paper_messages(FENCED)
    done = client.chat.completions.create(model=FENCED, messages=messages, seed=5)
    content = done.choices[0].message.content
    assert content == stub_reply(5, FENCED, messages)
    assert "```json" in content  # without response_format: the model's habit, fences and all
    assert (done.object, done.created, done.model, done.system_fingerprint) == (
        "chat.completion", 0, FENCED, "fp_crossllm_stub",
    )  # fmt: skip
    assert done.id.startswith("chatcmpl-") and len(done.id) == len("chatcmpl-") + 24
    assert (len(done.choices), done.choices[0].finish_reason, done.choices[0].message.role) == (
        1, "stop", "assistant",
    )  # fmt: skip
    prompt = tokens(messages[0]["content"] + messages[1]["content"])
    assert done.usage is not None
    assert (done.usage.prompt_tokens, done.usage.completion_tokens, done.usage.total_tokens) == (
        prompt, tokens(content), prompt + tokens(content),
    )  # fmt: skip


def test_text_parts_are_read_as_their_joined_text(client: openai.OpenAI) -> None:
    parts: Any = [{"type": "text", "text": "Write the policy "}, {"type": "text", "text": "for round 1."}]
    joined = client.chat.completions.create(model=BARE, messages=[{"role": "user", "content": parts}])
    plain = client.chat.completions.create(
        model=BARE, messages=[{"role": "user", "content": "Write the policy for round 1."}]
    )
    assert joined.choices[0].message.content == plain.choices[0].message.content


# ------------------------------------------------------------------------------------ streaming
def _streamed(client: openai.OpenAI, **request: Any) -> tuple[list[Any], Any]:
    chunks = list(client.chat.completions.create(stream=True, **request))
    request.pop("stream_options", None)  # a 400 without stream (as OpenAI)
    return chunks, client.chat.completions.create(**request)


@pytest.mark.parametrize("model", PAPER_MODELS)
def test_stream_joins_to_the_completion(client: openai.OpenAI, model: str) -> None:
    chunks, whole = _streamed(client, model=model, messages=paper_messages(model), seed=3)
    content = whole.choices[0].message.content
    assert chunks[0].choices[0].delta.role == "assistant" and chunks[0].choices[0].delta.content == ""
    assert "".join(c.choices[0].delta.content or "" for c in chunks) == content
    assert len(chunks) == 2 + len(content.split())  # role, one per word (and its spaces), finish
    assert [c.choices[0].finish_reason for c in chunks] == [None] * (len(chunks) - 1) + ["stop"]
    assert chunks[-1].choices[0].delta.content is None
    assert {(c.id, c.object, c.created, c.model, c.system_fingerprint) for c in chunks} == {
        (whole.id, "chat.completion.chunk", 0, model, "fp_crossllm_stub")
    }
    assert all(c.usage is None for c in chunks)


def test_stream_usage_chunk_equals_the_completion_usage(client: openai.OpenAI) -> None:
    chunks, whole = _streamed(
        client, model=PREFIXED, messages=paper_messages(PREFIXED), stream_options={"include_usage": True}
    )
    *body, last = chunks
    assert last.choices == [] and last.usage == whole.usage
    assert whole.usage.completion_tokens == tokens(whole.choices[0].message.content)
    assert all(c.usage is None for c in body) and body[-1].choices[0].finish_reason == "stop"


async def test_async_client_streams_and_completes(stub_url: str) -> None:
    messages = paper_messages(FENCED)
    async with openai.AsyncOpenAI(
        base_url=stub_url, api_key="sk-none", max_retries=0, timeout=20.0
    ) as client:
        whole = await client.chat.completions.create(model=FENCED, messages=messages, seed=8)
        stream = await client.chat.completions.create(
            model=FENCED, messages=messages, seed=8, stream=True, response_format=JSON_SCHEMA_FORMAT
        )
        pieces = [c.choices[0].delta.content or "" async for c in stream]
        structured = await client.chat.completions.create(
            model=FENCED, messages=messages, seed=8, response_format=JSON_SCHEMA_FORMAT
        )
    assert whole.choices[0].message.content == stub_reply(8, FENCED, messages)
    assert "".join(pieces) == structured.choices[0].message.content
    jsonschema.validate(json.loads("".join(pieces)), SCHEMA)


def test_sse_framing_over_raw_http(stub_url: str) -> None:
    body = {
        "model": BARE,
        "messages": paper_messages(BARE),
        "stream": True,
        "stream_options": {"include_usage": True},
    }
    with httpx.stream("POST", f"{stub_url}/chat/completions", json=body, timeout=20.0) as response:
        raw = response.read()
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/event-stream")
    assert response.headers["cache-control"] == "no-cache"
    assert raw.endswith(b"\n\ndata: [DONE]\n\n")
    events = raw.decode().split("\n\n")
    assert events[-1] == ""  # every event ends in a blank line
    events = events[:-1]
    assert all(e.startswith("data: ") and "\n" not in e for e in events)
    assert events[-1] == "data: [DONE]"
    chunks = [json.loads(e.removeprefix("data: ")) for e in events[:-1]]
    assert chunks[0]["choices"] == [
        {"index": 0, "delta": {"role": "assistant", "content": ""}, "logprobs": None, "finish_reason": None}
    ]
    assert chunks[-2]["choices"] == [{"index": 0, "delta": {}, "logprobs": None, "finish_reason": "stop"}]
    assert chunks[-1]["choices"] == [] and set(chunks[-1]["usage"]) == {
        "prompt_tokens", "completion_tokens", "total_tokens",
    }  # fmt: skip
    assert [c["usage"] for c in chunks[:-1]] == [None] * (len(chunks) - 1)
    content = "".join(c["choices"][0]["delta"].get("content", "") for c in chunks[:-1])
    assert content == stub_reply(0, BARE, body["messages"])


# ------------------------------------------------------------------------------------ response_format
@pytest.mark.parametrize("model", [*PAPER_MODELS, "acme/some-model:v2"])
@pytest.mark.parametrize("kind", ["json_object", "json_schema"])
def test_json_formats_return_pure_json_with_the_same_policy(
    client: openai.OpenAI, model: str, kind: str
) -> None:
    messages = paper_messages(model)
    form = JSON_SCHEMA_FORMAT if kind == "json_schema" else {"type": "json_object"}
    content = (
        client.chat.completions.create(model=model, messages=messages, seed=4, response_format=form)
        .choices[0]
        .message.content
    )
    assert content is not None and content.startswith("{") and content.endswith("}")
    parsed = json.loads(content)  # pure JSON: no prose, no fence
    jsonschema.validate(parsed, SCHEMA)
    habitual = stub_reply(4, model, messages)
    assert parsed == parse_policy_reply(habitual)  # the format changed, the policy did not
    if model in (FENCED, PREFIXED):
        assert content != habitual and content in habitual  # the body the habit wrapped, verbatim
    if model == BARE:
        assert content == habitual


def test_text_format_keeps_the_habit(client: openai.OpenAI) -> None:
    messages = paper_messages(PREFIXED)
    content = (
        client.chat.completions.create(model=PREFIXED, messages=messages, response_format={"type": "text"})
        .choices[0]
        .message.content
    )
    assert content == stub_reply(0, PREFIXED, messages) and content.startswith(
        "Here is the initial policy:\n{"
    )


def test_crossllm_client_gets_the_habit_without_a_format_and_pure_json_with_one(stub_url: str) -> None:
    """Our client as a run's robots use it (response_format none): the in-process stub's reply byte
    for byte; with LlmEndpoint's default (json_schema) pure JSON carrying the same policy."""
    request = LlmRequest(
        robot_id="r1",
        model=FENCED,
        policy_round=1,
        stage="init",
        mode=None,
        messages=tuple(paper_messages(FENCED)),
    )
    expected = StubPolicyWriter(seed=6).complete(request).text
    assert expected is not None and "```json" in expected
    results = {}
    for fmt in ("none", "json_schema"):
        endpoint = LlmEndpoint(base_url=stub_url, max_retries=0, timeout_s=20.0, response_format=fmt)
        with SyncHttpPolicyWriter(endpoint, seed=6) as writer:
            results[fmt] = writer.complete(request)
    assert results["none"].text == expected
    structured = results["json_schema"].text
    assert structured is not None and structured != expected
    jsonschema.validate(json.loads(structured), SCHEMA)
    assert parse_policy_reply(structured) == parse_policy_reply(expected)
    assert results["none"].prompt_tokens == results["json_schema"].prompt_tokens


# ------------------------------------------------------------------------------------ errors
BAD_REQUESTS: list[tuple[dict[str, Any], str, str]] = [
    ({"n": 2}, "n", "'n' = 2 is not supported: the stub writes one choice per request (n must be 1)"),
    ({"n": 0}, "n", "'n' must be a positive integer, got int 0"),
    ({"response_format": {"type": "xml"}}, "response_format.type",
     "'response_format.type' must be one of 'text', 'json_object', 'json_schema', got 'xml'"),
    ({"response_format": {"type": "json_schema"}}, "response_format.json_schema",
     "'response_format.json_schema' is required with type 'json_schema' and must be an object "
     "{name, schema, strict}, got null"),
    ({"response_format": {"type": "json_schema", "json_schema": {"schema": {}}}},
     "response_format.json_schema.name",
     "'response_format.json_schema.name' must be a non-empty string, got null"),
    ({"stream_options": {"include_usage": True}}, "stream_options",
     "'stream_options' is only allowed when 'stream' is true"),
    ({"stream": True, "stream_options": {"include_usage": "yes"}}, "stream_options.include_usage",
     "'stream_options.include_usage' must be a boolean, got str 'yes'"),
    ({"messages": [{"role": "user", "content": 5}]}, "messages[0].content",
     "messages[0].content must be a string, got int"),
    ({"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "x"}}]}]},
     "messages[0].content[0]",
     "messages[0].content[0] must be a text part {type: 'text', text: string} (the stub reads text only), "
     "got 'image_url'"),
]  # fmt: skip


@pytest.mark.parametrize(("fields", "param", "message"), BAD_REQUESTS)
def test_bad_requests_are_openai_400s(
    client: openai.OpenAI, fields: dict[str, Any], param: str, message: str
) -> None:
    request: dict[str, Any] = {"model": BARE, "messages": [{"role": "user", "content": "hi"}], **fields}
    with pytest.raises(openai.BadRequestError) as caught:
        client.chat.completions.create(**request)
    assert caught.value.status_code == 400
    code = "unsupported_value" if fields.get("n") == 2 else None
    assert caught.value.body == {
        "message": message,
        "type": "invalid_request_error",
        "param": param,
        "code": code,
    }


def test_a_malformed_body_is_a_400_naming_the_place(stub_url: str) -> None:
    response = httpx.post(
        f"{stub_url}/chat/completions", content=b'{"model": "Phi-4", "messages": [', timeout=10.0
    )
    assert response.status_code == 400
    error = response.json()["error"]
    assert error["type"] == "invalid_request_error" and error["param"] is None
    assert error["message"].startswith("request body is not valid JSON: ") and "char 32" in error["message"]


# ------------------------------------------------------------------------------------ faults
def _seed_with_variant(variant: int, model: str, messages: list[dict[str, str]]) -> int:
    return next(s for s in range(64) if malformed_variant(s, model, messages, 0) == variant)


def test_malformed_streams_break_mid_way(faulty_url: str) -> None:
    messages = [{"role": "user", "content": "Write the initial policy."}]
    truncated, cut = (_seed_with_variant(v, BARE, messages) for v in (0, 1))
    with openai.OpenAI(base_url=faulty_url, api_key="sk-none", max_retries=0, timeout=20.0) as client:
        with pytest.raises(json.JSONDecodeError):
            list(client.chat.completions.create(model=BARE, messages=messages, seed=truncated, stream=True))
        with pytest.raises(openai.APIConnectionError):
            list(client.chat.completions.create(model=BARE, messages=messages, seed=cut, stream=True))
    body = {"model": BARE, "messages": messages, "seed": truncated, "stream": True}
    raw = httpx.post(f"{faulty_url}/chat/completions", json=body, timeout=20.0).content
    *whole, broken, end = raw.split(b"\n\n")
    assert end == b"" and b"[DONE]" not in raw and all(json.loads(e[6:]) for e in whole)
    assert broken.startswith(b'data: {"id":"chatcmpl-')
    with pytest.raises(json.JSONDecodeError):
        json.loads(broken[6:])
    full = len(stub_reply(truncated, BARE, messages).split()) + 3  # role, words, finish, [DONE]
    assert len(whole) == full // 2
    with pytest.raises(httpx.RemoteProtocolError):
        httpx.post(f"{faulty_url}/chat/completions", json={**body, "seed": cut}, timeout=20.0)


def test_injected_errors_reach_the_openai_client_before_the_stream() -> None:
    """A 429 comes before the first byte: the client raises RateLimitError from create(), streamed or not."""
    for url in _start({"STUB_HTTP_429": "1.0"}):
        with openai.OpenAI(base_url=url, api_key="sk-none", max_retries=0, timeout=20.0) as client:
            for stream in (False, True):
                with pytest.raises(openai.RateLimitError) as caught:
                    client.chat.completions.create(
                        model=BARE, messages=[{"role": "user", "content": "hi"}], stream=stream
                    )
                assert caught.value.status_code == 429
                assert caught.value.body == {
                    "message": "rate limit reached (injected by the stub)",
                    "type": "rate_limit_error",
                    "param": None,
                    "code": None,
                }


def test_the_hostile_server_refuses_streams_in_openai_shape() -> None:
    """Its faults break whole bodies; a stream request is a 400, not a body the SSE reader skips."""
    from crossllm.testing.hostile import FaultPlan
    from crossllm.testing.hostile_server import hostile_server

    with hostile_server(FaultPlan.parse("")) as server:
        with openai.OpenAI(
            base_url=server.base_url, api_key="sk-none", max_retries=0, timeout=20.0
        ) as client:
            whole = client.chat.completions.create(model=BARE, messages=[{"role": "user", "content": "hi"}])
            with pytest.raises(openai.BadRequestError) as caught:
                client.chat.completions.create(
                    model=BARE, messages=[{"role": "user", "content": "hi"}], stream=True
                )
        assert server.log.counts()["bad_requests"] == 1
    assert whole.choices[0].message.content == stub_reply(0, BARE, [{"role": "user", "content": "hi"}])
    assert caught.value.body == {
        "message": "'stream' must be false: the hostile server answers whole bodies only",
        "type": "invalid_request_error",
        "param": None,
        "code": None,
    }


async def test_strict_models_and_the_ignore_mode() -> None:
    """STUB_STRICT_MODELS: an unlisted model is OpenAI's 404; STUB_RESPONSE_FORMAT=ignore: the habit
    for everyone, response_format or not (in memory: the app itself, no process)."""
    from services.llm_stub import StubServerSettings, create_app

    app = create_app(StubServerSettings(strict_models=True, response_format="ignore", models=[FENCED]))
    messages = paper_messages(FENCED)
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://stub") as http:
        unknown = await http.post("/v1/chat/completions", json={"model": "Phi-4", "messages": messages})
        served = await http.post(
            "/v1/chat/completions",
            json={"model": FENCED, "messages": messages, "response_format": {"type": "json_object"}},
        )
    assert unknown.status_code == 404
    assert unknown.json()["error"] == {
        "message": f"The model `Phi-4` does not exist (the stub lists: {FENCED})",
        "type": "invalid_request_error",
        "param": "model",
        "code": "model_not_found",
    }
    assert served.json()["choices"][0]["message"]["content"] == stub_reply(0, FENCED, messages)


def test_a_body_past_the_limit_is_refused_with_413_and_the_stub_goes_on(stub_url: str) -> None:
    from services.llm_stub.app import MAX_BODY_BYTES

    huge = b'{"model": "Phi-4", "messages": [{"role": "user", "content": "' + b"x" * MAX_BODY_BYTES + b'"}]}'
    refused = httpx.post(f"{stub_url}/chat/completions", content=huge, timeout=30.0,
                         headers={"content-type": "application/json"})  # fmt: skip
    assert refused.status_code == 413, refused.text
    assert refused.json()["error"]["code"] == "request_too_large"
    fine = httpx.post(f"{stub_url}/chat/completions", json={"model": "Phi-4", "messages": [
        {"role": "user", "content": "policy?"}]}, timeout=30.0)  # fmt: skip
    assert fine.status_code == 200, fine.text
