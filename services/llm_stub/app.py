"""The OpenAI-compatible chat-completions app serving the deterministic stub (SPEC section 8).

POST /v1/chat/completions answers with `stub_reply(seed, model, messages, faults)` in the OpenAI
response shape, optionally broken at the transport level (see `transport`); GET /v1/models lists
the advertised models; GET /health and /healthz report liveness. A bad request body is a 400 with
an OpenAI-style error naming what is wrong and where, never a 500.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import orjson
from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Route

from crossllm.contracts.http import ATTEMPT_HEADER
from crossllm.services.llm_stub.settings import StubServerSettings
from crossllm.services.llm_stub.transport import TransportFault, malformed_variant, pick_transport_fault
from crossllm.shared.llm.stub import estimate_tokens, stub_reply


class BadRequest(ValueError):
    """A request the stub refuses with a 400; the message says what and where."""


@dataclass(frozen=True)
class ChatRequest:
    """The part of a chat-completions body the stub reads (everything else is ignored)."""

    model: str
    messages: tuple[dict[str, str], ...]
    seed: int | None


def _json(payload: Any, status: int = 200, headers: Mapping[str, str] | None = None) -> Response:
    return Response(orjson.dumps(payload), status_code=status, headers=headers, media_type="application/json")


def _error(status: int, message: str, kind: str, headers: Mapping[str, str] | None = None) -> Response:
    return _json({"error": {"message": message, "type": kind, "param": None, "code": None}}, status, headers)


def _kind_of(value: Any) -> str:
    return "null" if value is None else type(value).__name__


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
        raise BadRequest(f"'model' is required and must be a non-empty string, got {_kind_of(model)}")
    raw = data.get("messages")
    if not isinstance(raw, list) or not raw:
        raise BadRequest(
            f"'messages' is required and must be a non-empty list of {{role, content}} objects, "
            f"got {_kind_of(raw)}" + (" (empty)" if raw == [] else "")
        )
    messages: list[dict[str, str]] = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise BadRequest(
                f"messages[{i}] must be an object with 'role' and 'content', got {_kind_of(item)}"
            )
        for key in ("role", "content"):
            if not isinstance(item.get(key), str):
                raise BadRequest(f"messages[{i}].{key} must be a string, got {_kind_of(item.get(key))}")
        # Only role and content reach the stub, so extra keys (e.g. `name`) never change a reply.
        messages.append({"role": item["role"], "content": item["content"]})
    seed = data.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise BadRequest(f"'seed' must be an integer, got {_kind_of(seed)} {seed!r}")
    return ChatRequest(model=model, messages=tuple(messages), seed=seed)


def parse_attempt(value: str | None) -> int:
    if value is None:
        return 0
    try:
        attempt = int(value.strip())
    except ValueError:
        attempt = -1
    if attempt < 0:
        raise BadRequest(f"header {ATTEMPT_HEADER} must be a non-negative integer, got {value!r}")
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
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
        ],
        "usage": {
            "prompt_tokens": prompt_tokens,
            "completion_tokens": completion_tokens,
            "total_tokens": prompt_tokens + completion_tokens,
        },
    }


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

    async def chat_completions(request: Request) -> Response:
        presented = request.headers.get("authorization")
        if required_key is not None and not authorized(presented, required_key):
            # [decision] the worst case on purpose: the presented key echoed in full (OpenAI echoes
            # a masked hint), so the tests prove the client scrubs whatever a server sends back
            shown = (presented or "").partition(" ")[2].strip() or "none"
            return _error(401, f"Incorrect API key provided: {shown}", "invalid_request_error")
        try:
            chat = parse_chat_request(await request.body())
            attempt = parse_attempt(request.headers.get(ATTEMPT_HEADER))
        except BadRequest as exc:
            return _error(400, str(exc), "invalid_request_error")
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
        body = completion_body(chat, seed, content)
        if fault == "malformed":
            if malformed_variant(seed, chat.model, chat.messages, attempt) == 0:
                return Response(orjson.dumps(body)[:-7], media_type="application/json")  # truncated JSON
            return _json({key: value for key, value in body.items() if key != "choices"})
        return _json(body)

    models = list(settings.models)

    async def list_models(request: Request) -> Response:
        data = [{"id": m, "object": "model", "created": 0, "owned_by": "crossllm-stub"} for m in models]
        return _json({"object": "list", "data": data})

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
        Route("/health", health, methods=["GET"]),
        Route("/healthz", health, methods=["GET"]),
    ]
    return Starlette(routes=routes, exception_handlers={HTTPException: http_error, Exception: server_error})
