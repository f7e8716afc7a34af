"""The OpenAI-compatible chat-completions app serving the deterministic stub (SPEC section 8).

POST /v1/chat/completions answers with `stub_reply(seed, model, messages, faults)` in the OpenAI
response shape: a chat.completion, or with `stream: true` its chat.completion.chunk events ending in
`data: [DONE]` (see `streaming`); `response_format` json_object / json_schema gets the same reply
as pure JSON (see `formats`). Replies are optionally broken at the transport level (see
`transport`). GET /v1/models lists the advertised models and GET /v1/models/{id} shows one; GET
/health and /healthz report liveness. A bad request body is a 400 with an OpenAI-style error
(`{"error": {"message", "type", "param", "code"}}`) naming what is wrong and where, never a 500.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
from collections.abc import AsyncIterator, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import orjson
from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import Response, StreamingResponse
from starlette.routing import Route

from contracts.http import ATTEMPT_HEADER
from services.llm_stub.formats import FORMAT_TYPES, ResponseFormat, honoured, json_content
from services.llm_stub.settings import StubServerSettings
from services.llm_stub.streaming import broken_events, chunk_events
from services.llm_stub.transport import TransportFault, malformed_variant, pick_transport_fault
from shared.llm.stub import estimate_tokens, stub_reply

SYSTEM_FINGERPRINT = "fp_crossllm_stub"
"""Every completion's system_fingerprint: one backend configuration, always."""


class BadRequest(ValueError):
    """A request the stub refuses with a 400; the message says what and where, `param` names the
    offending field as OpenAI's error bodies do (`messages[1].content`), `code` the kind of problem."""

    def __init__(self, message: str, param: str | None = None, code: str | None = None) -> None:
        super().__init__(message)
        self.param, self.code = param, code


@dataclass(frozen=True)
class ChatRequest:
    """The part of a chat-completions body the stub reads (everything else is ignored)."""

    model: str
    messages: tuple[dict[str, str], ...]
    seed: int | None
    stream: bool = False
    include_usage: bool = False
    """stream_options.include_usage: a last chunk with the usage and no choices."""
    response_format: ResponseFormat | None = None


def _json(payload: Any, status: int = 200, headers: Mapping[str, str] | None = None) -> Response:
    return Response(orjson.dumps(payload), status_code=status, headers=headers, media_type="application/json")


def error_payload(
    message: str, kind: str, param: str | None = None, code: str | None = None
) -> dict[str, Any]:
    """OpenAI's error body."""
    return {"error": {"message": message, "type": kind, "param": param, "code": code}}


MAX_BODY_BYTES = 16 * 2**20
"""A chat request larger than this is refused (413) before it is read whole: the longest prompt
of a K = 30 run is a few tens of kB."""


async def _bounded_body(request: Request, limit: int) -> bytes | None:
    """The request body, or None once it grows past `limit` bytes (the rest is not read)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        return None
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            return None
        chunks.append(chunk)
    return b"".join(chunks)


def _error(
    status: int,
    message: str,
    kind: str,
    headers: Mapping[str, str] | None = None,
    param: str | None = None,
    code: str | None = None,
) -> Response:
    return _json(error_payload(message, kind, param, code), status, headers)


def _kind_of(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _content_text(value: Any, where: str) -> str:
    """A message's content: a string, or OpenAI's list of text parts (joined)."""
    if isinstance(value, str):
        return value
    if not isinstance(value, list):
        raise BadRequest(f"{where} must be a string, got {_kind_of(value)}", where)
    texts: list[str] = []
    for j, part in enumerate(value):
        at = f"{where}[{j}]"
        if not isinstance(part, dict) or part.get("type") != "text" or not isinstance(part.get("text"), str):
            shown = part.get("type") if isinstance(part, dict) else _kind_of(part)
            raise BadRequest(
                f"{at} must be a text part {{type: 'text', text: string}} (the stub reads text only), "
                f"got {shown!r}",
                at,
            )
        texts.append(part["text"])
    return "".join(texts)


def _optional_bool(data: Mapping[str, Any], key: str, where: str) -> bool:
    value = data.get(key)
    if value is not None and not isinstance(value, bool):
        raise BadRequest(f"'{where}' must be a boolean, got {_kind_of(value)} {value!r}", where)
    return bool(value)


def _stream_options(data: Mapping[str, Any], stream: bool) -> bool:
    options = data.get("stream_options")
    if options is None:
        return False
    if not isinstance(options, dict):
        raise BadRequest(f"'stream_options' must be an object, got {_kind_of(options)}", "stream_options")
    if not stream:
        raise BadRequest("'stream_options' is only allowed when 'stream' is true", "stream_options")
    return _optional_bool(options, "include_usage", "stream_options.include_usage")


def _response_format(value: Any) -> ResponseFormat | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise BadRequest(f"'response_format' must be an object, got {_kind_of(value)}", "response_format")
    kind = value.get("type")
    if kind not in FORMAT_TYPES:
        raise BadRequest(
            f"'response_format.type' must be one of {', '.join(map(repr, FORMAT_TYPES))}, got {kind!r}",
            "response_format.type",
        )
    if kind != "json_schema":
        return ResponseFormat(kind)
    spec = value.get("json_schema")
    if not isinstance(spec, dict):
        raise BadRequest(
            f"'response_format.json_schema' is required with type 'json_schema' and must be an object "
            f"{{name, schema, strict}}, got {_kind_of(spec)}",
            "response_format.json_schema",
        )
    name = spec.get("name")
    if not isinstance(name, str) or not name.strip():
        raise BadRequest(
            f"'response_format.json_schema.name' must be a non-empty string, got {_kind_of(name)}",
            "response_format.json_schema.name",
        )
    schema = spec.get("schema")
    if schema is not None and not isinstance(schema, dict):
        raise BadRequest(
            f"'response_format.json_schema.schema' must be an object (a JSON Schema), got {_kind_of(schema)}",
            "response_format.json_schema.schema",
        )
    strict = _optional_bool(spec, "strict", "response_format.json_schema.strict")
    return ResponseFormat("json_schema", name=name, schema=schema, strict=strict)


def _n(value: Any) -> None:
    if value is None or (value == 1 and not isinstance(value, bool) and isinstance(value, int)):
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise BadRequest(f"'n' must be a positive integer, got {_kind_of(value)} {value!r}", "n")
    raise BadRequest(
        f"'n' = {value} is not supported: the stub writes one choice per request (n must be 1)",
        "n",
        "unsupported_value",
    )


def parse_chat_request(body: bytes) -> ChatRequest:
    """Validate a chat-completions body; raises BadRequest naming the first problem."""
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise BadRequest(f"request body is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise BadRequest(f"request body must be a JSON object, got {_kind_of(data)}")
    model = data.get("model")
    if not isinstance(model, str) or not model.strip():
        raise BadRequest(
            f"'model' is required and must be a non-empty string, got {_kind_of(model)}", "model"
        )
    raw = data.get("messages")
    if not isinstance(raw, list) or not raw:
        raise BadRequest(
            f"'messages' is required and must be a non-empty list of {{role, content}} objects, "
            f"got {_kind_of(raw)}" + (" (empty)" if raw == [] else ""),
            "messages",
        )
    messages: list[dict[str, str]] = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise BadRequest(
                f"messages[{i}] must be an object with 'role' and 'content', got {_kind_of(item)}",
                f"messages[{i}]",
            )
        if not isinstance(item.get("role"), str):
            raise BadRequest(
                f"messages[{i}].role must be a string, got {_kind_of(item.get('role'))}",
                f"messages[{i}].role",
            )
        content = _content_text(item.get("content"), f"messages[{i}].content")
        # Only role and content reach the stub, so extra keys (e.g. `name`) never change a reply.
        messages.append({"role": item["role"], "content": content})
    seed = data.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise BadRequest(f"'seed' must be an integer, got {_kind_of(seed)} {seed!r}", "seed")
    _n(data.get("n"))
    stream = _optional_bool(data, "stream", "stream")
    return ChatRequest(
        model=model,
        messages=tuple(messages),
        seed=seed,
        stream=stream,
        include_usage=_stream_options(data, stream),
        response_format=_response_format(data.get("response_format")),
    )


def parse_attempt(value: str | None) -> int:
    if value is None:
        return 0
    try:
        attempt = int(value.strip())
    except ValueError:
        attempt = -1
    if attempt < 0:
        raise BadRequest(
            f"header {ATTEMPT_HEADER} must be a non-negative integer, got {value!r}", ATTEMPT_HEADER
        )
    return attempt


def completion_body(request: ChatRequest, seed: int, content: str) -> dict[str, Any]:
    """The OpenAI chat.completion object for one reply; `id` is a digest of the exchange."""
    prompt_tokens = estimate_tokens("".join(m["content"] for m in request.messages))
    completion_tokens = estimate_tokens(content)
    digest = hashlib.blake2b(
        orjson.dumps([seed, request.model, list(request.messages), content]), digest_size=12
    ).hexdigest()
    return {
        "id": f"chatcmpl-{digest}",
        "object": "chat.completion",
        "created": 0,  # [decision] constant: responses are byte-identical across runs
        "model": request.model,
        "system_fingerprint": SYSTEM_FINGERPRINT,
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
        ],
        "usage": {
            "prompt_tokens": prompt_tokens,
            "completion_tokens": completion_tokens,
            "total_tokens": prompt_tokens + completion_tokens,
        },
    }


def _event_stream(events: Iterable[bytes]) -> StreamingResponse:
    """The SSE response; a StreamCut raised by `events` drops the connection mid-body."""

    async def body() -> AsyncIterator[bytes]:
        for data in events:
            yield data

    headers = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    return StreamingResponse(body(), media_type="text/event-stream", headers=headers)


def authorized(header: str | None, key: str) -> bool:
    """Whether an Authorization header carries `Bearer <key>` (compared in constant time)."""
    scheme, _, presented = (header or "").partition(" ")
    if scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(presented.strip().encode(), key.encode())


def create_app(settings: StubServerSettings) -> Starlette:
    """The stub server's ASGI app (serve it with uvicorn, or test it with httpx.ASGITransport)."""
    faults = settings.stub_faults
    probabilities: dict[TransportFault, float] = {
        "http_429": settings.http_429,
        "http_500": settings.http_500,
        "timeout": settings.timeout,
        "malformed": settings.malformed,
    }

    required_key = settings.required_key()
    models = list(settings.models)

    def model_not_found(model: str) -> Response:
        listed = ", ".join(models) or "none"
        message = f"The model `{model}` does not exist (the stub lists: {listed})"
        return _error(404, message, "invalid_request_error", param="model", code="model_not_found")

    async def chat_completions(request: Request) -> Response:
        presented = request.headers.get("authorization")
        if required_key is not None and not authorized(presented, required_key):
            # [decision] the worst case on purpose: the presented key echoed in full (OpenAI echoes
            # a masked hint), so the tests prove the client scrubs whatever a server sends back
            shown = (presented or "").partition(" ")[2].strip() or "none"
            return _error(401, f"Incorrect API key provided: {shown}", "invalid_request_error")
        raw = await _bounded_body(request, MAX_BODY_BYTES)
        if raw is None:
            return _error(413, f"request body exceeds {MAX_BODY_BYTES} bytes", "invalid_request_error",
                          code="request_too_large")  # fmt: skip
        try:
            chat = parse_chat_request(raw)
            attempt = parse_attempt(request.headers.get(ATTEMPT_HEADER))
        except BadRequest as exc:
            return _error(400, str(exc), "invalid_request_error", param=exc.param, code=exc.code)
        if settings.strict_models and chat.model not in models:
            return model_not_found(chat.model)
        seed = settings.seed if chat.seed is None else chat.seed
        fault = pick_transport_fault(probabilities, seed, chat.model, chat.messages, attempt)
        if settings.latency_ms > 0.0:
            await asyncio.sleep(settings.latency_ms / 1000.0)
        if fault == "http_429":
            retry_now = {"Retry-After": "0"}
            return _error(429, "rate limit reached (injected by the stub)", "rate_limit_error", retry_now)
        if fault == "http_500":
            return _error(500, "internal server error (injected by the stub)", "server_error")
        if fault == "timeout":
            await asyncio.sleep(settings.timeout_sleep_s)
        content = stub_reply(seed, chat.model, chat.messages, faults)
        wanted = chat.response_format
        if wanted is not None and wanted.wants_json and honoured(settings.response_format):
            content = json_content(content, chat.model)
        body = completion_body(chat, seed, content)
        broken = malformed_variant(seed, chat.model, chat.messages, attempt) if fault == "malformed" else None
        if chat.stream:
            events = chunk_events(body, chat.include_usage)
            return _event_stream(events if broken is None else broken_events(events, broken))
        if broken == 0:
            return Response(orjson.dumps(body)[:-7], media_type="application/json")  # truncated JSON
        if broken == 1:
            return _json({key: value for key, value in body.items() if key != "choices"})
        return _json(body)

    def model_entry(model: str) -> dict[str, Any]:
        return {"id": model, "object": "model", "created": 0, "owned_by": "crossllm-stub"}

    async def list_models(request: Request) -> Response:
        return _json({"object": "list", "data": [model_entry(m) for m in models]})

    async def retrieve_model(request: Request) -> Response:
        model = str(request.path_params["model"])
        return _json(model_entry(model)) if model in models else model_not_found(model)

    async def health(request: Request) -> Response:
        return _json({"status": "ok"})

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        kind = "not_found_error" if exc.status_code == 404 else "invalid_request_error"
        message = f"{request.method} {request.url.path}: {exc.detail}"
        return _error(exc.status_code, message, kind, exc.headers)

    async def server_error(request: Request, exc: Exception) -> Response:
        return _error(500, f"stub failure: {type(exc).__name__}: {exc}", "server_error")

    routes = [
        Route("/v1/chat/completions", chat_completions, methods=["POST"]),
        Route("/v1/models", list_models, methods=["GET"]),
        Route("/v1/models/{model:path}", retrieve_model, methods=["GET"]),
        Route("/health", health, methods=["GET"]),
        Route("/healthz", health, methods=["GET"]),
    ]
    return Starlette(routes=routes, exception_handlers={HTTPException: http_error, Exception: server_error})
