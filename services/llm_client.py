"""The real policy writer: an OpenAI-compatible chat-completions client (SPEC sections 2-3, 8).

`HttpPolicyWriter` (async, for the robot services) and `SyncHttpPolicyWriter` (the sync
PolicyWriter protocol, for in-process runs; `complete_all` calls it from N threads) share one
I/O-free core, `ChatCompletionsCall`: it builds the request, classifies what came back and decides
retries as a generator of steps (send attempt n / sleep s); each writer only drives that generator
with its own transport call and sleep.

Transport problems are never raised: an unreachable or broken LLM is a failed call (`text=None`
plus a short `error`) and the robot falls back as SPEC section 2 says. The API key is read once
from the environment and never appears in a repr, a log line, an error string or a response.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import re
import time
from collections.abc import Awaitable, Callable, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import httpx
import orjson

from crossllm.contracts.http import ATTEMPT_HEADER
from crossllm.shared.config import LlmEndpoint
from crossllm.shared.llm.writers import LlmRequest, LlmResponse
from crossllm.shared.policy.prompts import policy_json_schema

log = logging.getLogger(__name__)

MAX_DELAY_S = 30.0
"""Cap on one wait between attempts, whether from backoff or from a server's Retry-After."""
UNREACHABLE_MIN_DELAY_S = 1.0
"""Least wait between the extra attempts at a server that is not listening (see unreachable_s)."""
_DETAIL_CHARS = 200
_RETRYABLE_STATUS = frozenset({408, 429})  # plus every 5xx

Clock = Callable[[], float]


class LlmClientError(ValueError):
    """A client that cannot be built (configuration); transport failures are never raised."""


class MissingApiKey(LlmClientError):
    """The endpoint names an API-key environment variable that is unset, empty or unusable."""


@dataclass(frozen=True)
class Send:
    """Step: POST `payload` as attempt number `attempt` with `headers`."""

    attempt: int
    payload: bytes = field(repr=False)
    headers: Mapping[str, str] = field(repr=False)  # holds the Authorization header


@dataclass(frozen=True)
class Sleep:
    """Step: wait `seconds` before the next attempt."""

    seconds: float


Step = Send | Sleep
Outcome = httpx.Response | Exception
"""What one attempt produced: a response, or the transport error it raised."""


@dataclass(frozen=True)
class _Reply:
    text: str
    status: int
    prompt_tokens: int | None
    completion_tokens: int | None
    extra: dict[str, str]


@dataclass(frozen=True)
class _Failure:
    summary: str  # "HTTP 500", "timeout", "connection error", "malformed response body"
    detail: str | None
    retryable: bool
    status: int | None = None
    retry_after_s: float | None = None


def read_api_key(endpoint: LlmEndpoint) -> str | None:
    """The key from os.environ[endpoint.api_key_env], or None when no variable is configured."""
    name = endpoint.api_key_env
    if not name:
        return None
    value = os.environ.get(name, "").strip()
    if not value:
        raise MissingApiKey(
            f"LLM endpoint {endpoint.base_url}: environment variable {name} (api_key_env) is not set or empty"
        )
    if not value.isprintable() or not value.isascii():
        raise MissingApiKey(
            f"LLM endpoint {endpoint.base_url}: environment variable {name} holds characters "
            "that cannot go into an HTTP header"
        )
    return value


def response_format_payload(
    mode: str, integer_fields: Sequence[str] = (), text_max_chars: int = 600
) -> dict[str, Any] | None:
    """SPEC section 2 [decision]: ask for structured output where the backend supports it.
    `integer_fields` are declared `integer` in the schema (see `policy_json_schema`)."""
    if mode == "json_schema":
        schema = policy_json_schema(integer_fields, text_max_chars)
        return {"type": "json_schema", "json_schema": {"name": "policy", "strict": True, "schema": schema}}
    if mode == "json_object":
        return {"type": "json_object"}
    return None


def _short(text: str) -> str:
    flat = re.sub(r"\s+", " ", "".join(ch if ch.isprintable() else " " for ch in text)).strip()
    return flat if len(flat) <= _DETAIL_CHARS else flat[: _DETAIL_CHARS - 3] + "..."


def _retry_after_s(headers: httpx.Headers) -> float | None:
    """Retry-After in seconds (or OpenAI's retry-after-ms); HTTP dates are ignored."""
    for name, scale in (("retry-after-ms", 0.001), ("retry-after", 1.0)):
        raw = headers.get(name)
        if raw is None:
            continue
        try:
            value = float(raw.strip()) * scale
        except ValueError:
            continue
        if math.isfinite(value) and value >= 0.0:
            return min(value, MAX_DELAY_S)
    return None


def _server_message(response: httpx.Response) -> str | None:
    try:
        data = orjson.loads(response.content)
    except orjson.JSONDecodeError:
        return _short(response.text) or None
    if isinstance(data, dict):
        err = data.get("error", data.get("detail"))
        if isinstance(err, dict) and isinstance(err.get("message"), str):
            return _short(err["message"])
        if isinstance(err, str):
            return _short(err)
    return _short(response.text) or None


def _token_count(usage: Mapping[str, Any], key: str) -> int | None:
    value = usage.get(key)
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else None


def _parse_completion(response: httpx.Response) -> _Reply | _Failure:
    def malformed(why: str) -> _Failure:
        return _Failure("malformed response body", why, retryable=True, status=response.status_code)

    try:
        data = orjson.loads(response.content)
    except orjson.JSONDecodeError as exc:
        return malformed(f"not valid JSON ({exc})")
    if not isinstance(data, dict):
        return malformed(f"top level is {type(data).__name__}, not an object")
    choices = data.get("choices")
    if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
        return malformed("no choices")
    message = choices[0].get("message")
    content = message.get("content") if isinstance(message, dict) else None
    if not isinstance(content, str):
        return malformed("choices[0].message.content is not a string")
    usage = data.get("usage")
    usage = usage if isinstance(usage, dict) else {}
    finish = choices[0].get("finish_reason")
    return _Reply(
        text=content,
        status=response.status_code,
        prompt_tokens=_token_count(usage, "prompt_tokens"),
        completion_tokens=_token_count(usage, "completion_tokens"),
        extra={"finish_reason": finish} if isinstance(finish, str) else {},
    )


class ChatCompletionsCall:
    """Everything about one endpoint except I/O: payload, headers, outcome classification and the
    retry schedule. Stateless between calls, so one instance serves many threads at once."""

    def __init__(self, endpoint: LlmEndpoint, seed: int, api_key: str | None, clock: Clock) -> None:
        self.endpoint = endpoint
        self.seed = seed
        self.url = endpoint.base_url.rstrip("/") + "/chat/completions"
        self._integer_fields = tuple(endpoint.schema_integer_fields)
        try:  # an unknown field name fails when the writer is built, not at the first call
            response_format_payload(
                endpoint.response_format, self._integer_fields, endpoint.schema_text_max_chars
            )
        except ValueError as exc:
            raise LlmClientError(f"LLM endpoint {endpoint.base_url}: {exc}") from exc
        self._api_key = api_key
        self._clock = clock

    def __repr__(self) -> str:
        key_env = self.endpoint.api_key_env
        return f"ChatCompletionsCall(url={self.url!r}, seed={self.seed}, api_key_env={key_env!r})"

    def payload(self, request: LlmRequest) -> dict[str, Any]:
        body: dict[str, Any] = {
            "model": request.model,
            "messages": [dict(m) for m in request.messages],
            "seed": self.seed,
        }
        if self.endpoint.temperature is not None:
            body["temperature"] = self.endpoint.temperature
        if self.endpoint.max_tokens is not None:
            body["max_tokens"] = self.endpoint.max_tokens
        response_format = response_format_payload(
            self.endpoint.response_format, self._integer_fields, self.endpoint.schema_text_max_chars
        )
        if response_format is not None:
            body["response_format"] = response_format
        return body

    def headers(self, attempt: int) -> dict[str, str]:
        headers = {"content-type": "application/json", ATTEMPT_HEADER: str(attempt)}
        if self._api_key is not None:
            headers["authorization"] = f"Bearer {self._api_key}"
        return headers

    def scrub(self, text: str) -> str:
        """Defence in depth: no error text may carry the key, whatever a server echoes."""
        return text.replace(self._api_key, "***") if self._api_key else text

    def classify(self, outcome: Outcome) -> _Reply | _Failure:
        if isinstance(outcome, httpx.TimeoutException):
            detail = f"no response within {self.endpoint.timeout_s} s ({type(outcome).__name__})"
            return _Failure("timeout", detail, retryable=True)
        if isinstance(outcome, httpx.TransportError | OSError):
            return _Failure(
                "connection error", _short(f"{type(outcome).__name__}: {outcome}"), retryable=True
            )
        if isinstance(outcome, Exception):
            return _Failure("transport error", _short(f"{type(outcome).__name__}: {outcome}"), retryable=True)
        status = outcome.status_code
        if 200 <= status < 300:
            return _parse_completion(outcome)
        retryable = status in _RETRYABLE_STATUS or status >= 500
        return _Failure(
            f"HTTP {status}",
            _server_message(outcome),
            retryable=retryable,
            status=status,
            retry_after_s=_retry_after_s(outcome.headers) if retryable else None,
        )

    def delay_s(self, retry_index: int, retry_after_s: float | None) -> float:
        """Exponential backoff backoff_s * 2**i, unless the server said when to come back."""
        if retry_after_s is not None:
            return retry_after_s
        return min(self.endpoint.backoff_s * 2.0**retry_index, MAX_DELAY_S)

    def steps(self, request: LlmRequest) -> Generator[Step, Outcome | None, LlmResponse]:
        """The whole call as steps: send attempt 0, [sleep, send attempt 1, ...], then the result.
        The driver answers each Send with its Outcome and each Sleep with None."""
        payload = orjson.dumps(self.payload(request))
        start = self._clock()
        retries, slept = 0, 0.0
        while True:
            outcome = yield Send(retries, payload, self.headers(retries))
            assert outcome is not None, "a Send step must be answered with its outcome"
            result = self.classify(outcome)
            if isinstance(result, _Reply):
                return LlmResponse(
                    text=result.text,
                    latency_ms=(self._clock() - start) * 1000.0,
                    prompt_tokens=result.prompt_tokens,
                    completion_tokens=result.completion_tokens,
                    http_status=result.status,
                    retries=retries,
                    extra=result.extra,
                )
            # nothing listening (a server restarting): retried past max_retries while the backoff
            # slept so far is below unreachable_s (counted in scheduled delays: deterministic)
            waiting = result.summary == "connection error" and slept < self.endpoint.unreachable_s
            if not result.retryable or (retries >= self.endpoint.max_retries and not waiting):
                error = self._error(result, retries)
                log.warning("LLM call for %s (%s) failed: %s", request.robot_id, request.model, error)
                return LlmResponse(
                    text=None,
                    latency_ms=(self._clock() - start) * 1000.0,
                    http_status=result.status,
                    retries=retries,
                    error=error,
                )
            delay = self.delay_s(retries, result.retry_after_s)
            if retries >= self.endpoint.max_retries:
                delay = max(delay, UNREACHABLE_MIN_DELAY_S)
            slept += delay
            log.info(
                "LLM call for %s (%s) attempt %d failed: %s; retrying in %.3g s",
                request.robot_id, request.model, retries, self._error(result, 0), delay,
            )  # fmt: skip
            yield Sleep(delay)
            retries += 1

    def _error(self, failure: _Failure, retries: int) -> str:
        text = failure.summary + (f" after {retries} retries" if retries else "")
        if failure.detail:
            text += f": {failure.detail}"
        return self.scrub(text)


def _answer(steps: Generator[Step, Outcome | None, LlmResponse], value: Outcome | None) -> Step | LlmResponse:
    try:
        return steps.send(value)
    except StopIteration as done:
        result: LlmResponse = done.value
        return result


class HttpPolicyWriter:
    """Async OpenAI-compatible policy writer (robot services). Use `async with` or `aclose()`."""

    def __init__(
        self,
        endpoint: LlmEndpoint,
        seed: int,
        *,
        transport: httpx.AsyncBaseTransport | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        clock: Clock = time.perf_counter,
    ) -> None:
        self._call = ChatCompletionsCall(endpoint, seed, read_api_key(endpoint), clock)
        self._sleep = sleep
        self._client = httpx.AsyncClient(transport=transport, timeout=httpx.Timeout(endpoint.timeout_s))

    def __repr__(self) -> str:
        return f"HttpPolicyWriter({self._call!r})"

    async def complete(self, request: LlmRequest) -> LlmResponse:
        steps = self._call.steps(request)
        step: Step | LlmResponse = next(steps)
        while not isinstance(step, LlmResponse):
            if isinstance(step, Sleep):
                await self._sleep(step.seconds)
                step = _answer(steps, None)
            else:
                step = _answer(steps, await self._send(step))
        return step

    async def _send(self, step: Send) -> Outcome:
        try:
            return await self._client.post(self._call.url, content=step.payload, headers=dict(step.headers))
        except (httpx.HTTPError, OSError) as exc:
            return exc

    async def aclose(self) -> None:
        await self._client.aclose()

    async def __aenter__(self) -> HttpPolicyWriter:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()


class SyncHttpPolicyWriter:
    """Blocking OpenAI-compatible policy writer implementing the PolicyWriter protocol; safe to
    call from several threads at once (httpx.Client pools connections under a lock)."""

    def __init__(
        self,
        endpoint: LlmEndpoint,
        seed: int,
        *,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Clock = time.perf_counter,
    ) -> None:
        self._call = ChatCompletionsCall(endpoint, seed, read_api_key(endpoint), clock)
        self._sleep = sleep
        self._client = httpx.Client(transport=transport, timeout=httpx.Timeout(endpoint.timeout_s))

    def __repr__(self) -> str:
        return f"SyncHttpPolicyWriter({self._call!r})"

    def complete(self, request: LlmRequest) -> LlmResponse:
        steps = self._call.steps(request)
        step: Step | LlmResponse = next(steps)
        while not isinstance(step, LlmResponse):
            if isinstance(step, Sleep):
                self._sleep(step.seconds)
                step = _answer(steps, None)
            else:
                step = _answer(steps, self._send(step))
        return step

    def _send(self, step: Send) -> Outcome:
        try:
            return self._client.post(self._call.url, content=step.payload, headers=dict(step.headers))
        except (httpx.HTTPError, OSError) as exc:
            return exc

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> SyncHttpPolicyWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
