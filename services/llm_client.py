"""The real policy writer: an OpenAI-compatible chat-completions client (SPEC sections 2-3, 8).

`HttpPolicyWriter` (async, for the robot services) and `SyncHttpPolicyWriter` (the sync
PolicyWriter protocol, for in-process runs; `complete_all` calls it from N threads) share one
I/O-free core, `ChatCompletionsCall`: it builds the request, classifies what came back and decides
retries as a generator of steps (send attempt n / sleep s); each writer only drives that generator
with its own transport call and sleep.

Transport problems are never raised: an unreachable or broken LLM is a failed call (`text=None`
plus a short `error`) and the robot falls back as SPEC section 2 says. A hostile server is bounded:
an attempt ends `timeout_s` after it started whatever the server does (a server dribbling bytes
is cut off), a body longer than `max_response_bytes` is cut off unread, a body that is not UTF-8
JSON (NaN literals, numbers out of range, nesting past orjson's limit) is a failed attempt whose
error names the cause, and a Retry-After (seconds or an HTTP date) is honoured up to
`max_backoff_s`. Both writers run the same async exchange (the sync one in a private event loop).

The API key is read once, from the environment (`api_key_env`) or a file (`api_key_file`), and
never appears in a repr, a log line, an error string or a response.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime
import email.utils
import functools
import inspect
import logging
import os
import re
import ssl
import time
from collections.abc import Awaitable, Callable, Coroutine, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import httpx
import orjson

from contracts.http import ATTEMPT_HEADER
from shared.config import MAX_BACKOFF_S, LlmEndpoint
from shared.llm.writers import LlmRequest, LlmResponse
from shared.policy.prompts import policy_json_schema

log = logging.getLogger(__name__)

MAX_DELAY_S = MAX_BACKOFF_S
"""Cap on one wait between attempts (an endpoint's max_backoff_s is at most this)."""
UNREACHABLE_MIN_DELAY_S = 1.0
"""Least wait between the extra attempts at a server that is not listening (see unreachable_s)."""
MAX_KEY_FILE_BYTES = 64 * 1024
_DETAIL_CHARS = 200
_RETRYABLE_STATUS = frozenset({408, 429})  # plus every 5xx
_RETRY_AFTER_STATUS = frozenset({429, 503})
ORJSON_MAX_DEPTH = 1024
"""orjson refuses documents nested deeper than this."""

Clock = Callable[[], float]
_T = TypeVar("_T")


class LlmClientError(ValueError):
    """A client that cannot be built (configuration); transport failures are never raised."""


class MissingApiKey(LlmClientError):
    """The endpoint's API-key source (environment variable or file) is unset, empty or unusable."""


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


@dataclass(frozen=True)
class Received:
    """A whole response of one attempt, its body read within the caps."""

    status: int
    headers: httpx.Headers
    body: bytes = field(repr=False)


class ResponseTooLarge(Exception):
    """The body passed `max_response_bytes` (by its Content-Length, or while it was read)."""

    def __init__(self, status: int, cap: int, received: int, declared: int | None) -> None:
        self.status, self.cap, self.received, self.declared = status, cap, received, declared
        if declared is not None and declared > cap and received <= cap:
            what = f"Content-Length {declared} exceeds the {cap}-byte cap (max_response_bytes)"
        else:
            what = f"more than {cap} bytes (max_response_bytes); cut off after {received}"
        super().__init__(what)


class AttemptTimedOut(Exception):
    """The whole attempt (connect, send, headers, body) outlasted `timeout_s`."""

    def __init__(self, timeout_s: float, received: int, status: int | None) -> None:
        self.timeout_s, self.received, self.status = timeout_s, received, status
        phase = "no response headers" if status is None else f"body incomplete after {received} bytes"
        super().__init__(f"attempt not complete within {timeout_s} s ({phase})")


Outcome = Received | httpx.Response | Exception
"""What one attempt produced: a response (read within the caps), or the error that ended it."""


@dataclass(frozen=True)
class AttemptRecord:
    """What one attempt cost, for an observer (the fault campaign): never exported."""

    robot_id: str
    policy_round: int
    stage: str
    attempt: int
    seconds: float
    bytes_read: int
    status: int | None
    failure: str | None  # None: a completion came back


AttemptObserver = Callable[[AttemptRecord], None]


@dataclass(frozen=True)
class _Reply:
    text: str
    status: int
    prompt_tokens: int | None
    completion_tokens: int | None
    extra: dict[str, str]


@dataclass(frozen=True)
class _Failure:
    summary: str  # "HTTP 500", "timeout", "connection error", "malformed response body", ...
    detail: str | None
    retryable: bool
    status: int | None = None
    retry_after_s: float | None = None
    unreachable: bool = False  # nothing listening (connection refused): see unreachable_s


def read_api_key(endpoint: LlmEndpoint) -> str | None:
    """The key from os.environ[endpoint.api_key_env] or the file endpoint.api_key_file, or None
    when neither is configured. No message ever quotes the key (or any part of the file)."""
    if endpoint.api_key_env:
        name = endpoint.api_key_env
        value = os.environ.get(name, "").strip()
        where = f"environment variable {name} (api_key_env)"
    elif endpoint.api_key_file:
        path = Path(endpoint.api_key_file).expanduser()
        where = f"api_key_file {path}"
        value = _read_key_file(endpoint, path, where)
    else:
        return None
    if not value:
        raise MissingApiKey(f"LLM endpoint {endpoint.base_url}: {where} is not set or empty")
    if not value.isprintable() or not value.isascii():
        raise MissingApiKey(
            f"LLM endpoint {endpoint.base_url}: {where} holds characters that cannot go into an "
            "HTTP header (the key must be one line of printable ASCII)"
        )
    return value


def _read_key_file(endpoint: LlmEndpoint, path: Path, where: str) -> str:
    try:
        with path.open("rb") as handle:
            raw = handle.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise MissingApiKey(f"LLM endpoint {endpoint.base_url}: {where} cannot be read ({reason})") from None
    if len(raw) > MAX_KEY_FILE_BYTES:
        raise MissingApiKey(
            f"LLM endpoint {endpoint.base_url}: {where} is larger than {MAX_KEY_FILE_BYTES} bytes: not a key"
        )
    try:
        return raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise MissingApiKey(f"LLM endpoint {endpoint.base_url}: {where} is not UTF-8 text") from None


SCRUB_MIN_RUN = 8
"""A run of this many consecutive characters of the key is masked too (a server echoing a part)."""


def scrub_secret(text: str, secret: str, min_run: int = SCRUB_MIN_RUN) -> str:
    """`text` with every occurrence of `secret`, and of any `min_run` consecutive characters of it
    (so a truncated or partly masked echo), replaced by `***`."""
    if not secret or not text:
        return text
    run = min(min_run, len(secret))
    hidden = [False] * len(text)
    for i in range(len(secret) - run + 1):
        piece = secret[i : i + run]
        at = text.find(piece)
        while at != -1:
            hidden[at : at + run] = [True] * run
            at = text.find(piece, at + 1)
    out: list[str] = []
    for i, ch in enumerate(text):
        if not hidden[i]:
            out.append(ch)
        elif i == 0 or not hidden[i - 1]:
            out.append("***")
    return "".join(out)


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


def _retry_after_s(headers: httpx.Headers, now: float) -> float | None:
    """The wait a server asked for, uncapped: OpenAI's retry-after-ms, else Retry-After in seconds
    or as an HTTP date (`now` = wall-clock seconds; a past date is 0). Unreadable, negative or
    NaN values are ignored (None: the client's own backoff applies)."""
    raw_ms = headers.get("retry-after-ms")
    if raw_ms is not None:
        value = _seconds(raw_ms)
        if value is not None:
            return value / 1000.0
    raw = headers.get("retry-after")
    if raw is None:
        return None
    value = _seconds(raw)
    if value is not None:
        return value
    try:
        when = email.utils.parsedate_to_datetime(raw.strip())
    except (TypeError, ValueError, IndexError, OverflowError):
        return None
    if when.tzinfo is None:  # "-0000": UTC by RFC 5322
        when = when.replace(tzinfo=datetime.UTC)
    try:
        return max(0.0, when.timestamp() - now)
    except (OverflowError, OSError, ValueError):
        return None


def _seconds(raw: str) -> float | None:
    text = raw.strip()
    if not re.fullmatch(r"\+?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?|inf(inity)?", text, re.IGNORECASE):
        return None  # an HTTP date, or garbage ("-5", "nan", "soon")
    return float(text)


def _decoded(body: bytes) -> str:
    return body.decode("utf-8", errors="replace")


def _server_message(body: bytes) -> str | None:
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        return _short(_decoded(body)) or None
    if isinstance(data, dict):
        err = data.get("error", data.get("detail"))
        if isinstance(err, dict) and isinstance(err.get("message"), str):
            return _short(err["message"])
        if isinstance(err, str):
            return _short(err)
    return _short(_decoded(body)) or None


def json_problem(body: bytes, exc: ValueError) -> str:
    """Why `body` is not JSON orjson accepts, in words a log reader understands."""
    if not body.strip():
        return "empty body"
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as bad:
        return f"not UTF-8 (byte 0x{body[bad.start]:02x} at offset {bad.start})"
    message = str(exc)
    pos = getattr(exc, "pos", None)
    at = f" at char {pos}" if isinstance(pos, int) else ""
    if "depth limit" in message or "recursion" in message.lower():
        return f"nested deeper than {ORJSON_MAX_DEPTH} levels{at}"
    if isinstance(pos, int):
        if pos > 0 and text[pos - 1] == "-":  # orjson points past the sign
            pos -= 1
            at = f" at char {pos}"
        literal = re.match(r"-?(NaN|Infinity|inf|nan)\b", text[pos : pos + 12])
        if literal:
            return f"{literal.group(0)} literal{at} (not JSON)"
    if "infinity" in message or "out of range" in message:
        return f"number out of range{at}"
    if "end of data" in message:
        return f"truncated{at} ({len(body)} bytes)"
    return _short(message)


def _token_count(usage: Mapping[str, Any], key: str) -> int | None:
    value = usage.get(key)
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else None


def _parse_completion(status: int, body: bytes) -> _Reply | _Failure:
    def malformed(why: str) -> _Failure:
        return _Failure("malformed response body", why, retryable=True, status=status)

    try:
        data = orjson.loads(body)
    except (orjson.JSONDecodeError, ValueError, RecursionError, MemoryError) as exc:
        problem = exc if isinstance(exc, ValueError) else ValueError(type(exc).__name__)
        return malformed(f"not valid JSON: {json_problem(body, problem)}")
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
        status=status,
        prompt_tokens=_token_count(usage, "prompt_tokens"),
        completion_tokens=_token_count(usage, "completion_tokens"),
        extra={"finish_reason": finish} if isinstance(finish, str) else {},
    )


def _received_bytes(outcome: Outcome) -> int:
    if isinstance(outcome, Received):
        return len(outcome.body)
    if isinstance(outcome, ResponseTooLarge | AttemptTimedOut):
        return outcome.received
    if isinstance(outcome, httpx.Response):
        return len(outcome.content)
    return 0


class ChatCompletionsCall:
    """Everything about one endpoint except I/O: payload, headers, outcome classification and the
    retry schedule. Stateless between calls, so one instance serves many threads at once.
    `clock` times calls and attempts; `now` (wall-clock seconds) reads Retry-After dates."""

    def __init__(
        self,
        endpoint: LlmEndpoint,
        seed: int,
        api_key: str | None,
        clock: Clock,
        now: Clock = time.time,
        on_attempt: AttemptObserver | None = None,
    ) -> None:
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
        self._now = now
        self._on_attempt = on_attempt

    def __repr__(self) -> str:
        source = (
            f"api_key_env={self.endpoint.api_key_env!r}"
            if self.endpoint.api_key_env or not self.endpoint.api_key_file
            else f"api_key_file={self.endpoint.api_key_file!r}"
        )
        return f"ChatCompletionsCall(url={self.url!r}, seed={self.seed}, {source})"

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
        headers = {
            "content-type": "application/json",
            "accept-encoding": "identity",  # the byte cap then bounds what is read, not a decompressor
            ATTEMPT_HEADER: str(attempt),
        }
        if self._api_key is not None:
            headers["authorization"] = f"Bearer {self._api_key}"
        return headers

    def scrub(self, text: str) -> str:
        """Defence in depth: no error text may carry the key, whatever a server echoes."""
        return scrub_secret(text, self._api_key) if self._api_key else text

    def classify(self, outcome: Outcome) -> _Reply | _Failure:
        if isinstance(outcome, AttemptTimedOut):
            return _Failure("timeout", str(outcome), retryable=True, status=outcome.status)
        if isinstance(outcome, ResponseTooLarge):
            return _Failure("response too large", str(outcome), retryable=True, status=outcome.status)
        if isinstance(outcome, httpx.TimeoutException):
            detail = f"no response within {self.endpoint.timeout_s} s ({type(outcome).__name__})"
            return _Failure("timeout", detail, retryable=True)
        if isinstance(outcome, httpx.TransportError | OSError):
            refused = isinstance(outcome, httpx.ConnectError | ConnectionRefusedError)
            said = str(outcome) or "the server closed or reset the connection"
            detail = _short(f"{type(outcome).__name__}: {said}")
            return _Failure("connection error", detail, retryable=True, unreachable=refused)
        if isinstance(outcome, Exception):
            return _Failure("transport error", _short(f"{type(outcome).__name__}: {outcome}"), retryable=True)
        if isinstance(outcome, httpx.Response):
            outcome = Received(outcome.status_code, outcome.headers, outcome.content)
        status = outcome.status
        if 200 <= status < 300:
            return _parse_completion(status, outcome.body)
        retryable = status in _RETRYABLE_STATUS or status >= 500
        honoured = status in _RETRY_AFTER_STATUS
        return _Failure(
            f"HTTP {status}",
            _server_message(outcome.body),
            retryable=retryable,
            status=status,
            retry_after_s=_retry_after_s(outcome.headers, self._now()) if honoured else None,
        )

    def delay_s(self, retry_index: int, retry_after_s: float | None) -> float:
        """Exponential backoff backoff_s * 2**i, unless the server said when to come back; either
        way at most max_backoff_s."""
        cap = self.endpoint.max_backoff_s
        if retry_after_s is not None:
            return min(retry_after_s, cap)
        return min(self.endpoint.backoff_s * 2.0**retry_index, cap)

    def steps(self, request: LlmRequest) -> Generator[Step, Outcome | None, LlmResponse]:
        """The whole call as steps: send attempt 0, [sleep, send attempt 1, ...], then the result.
        The driver answers each Send with its Outcome and each Sleep with None."""
        payload = orjson.dumps(self.payload(request))
        start = self._clock()
        retries, slept = 0, 0.0
        while True:
            sent = time.monotonic()  # not self._clock: attempt times are for the observer only
            outcome = yield Send(retries, payload, self.headers(retries))
            assert outcome is not None, "a Send step must be answered with its outcome"
            elapsed = time.monotonic() - sent
            result = self.classify(outcome)
            if self._on_attempt is not None:
                self._on_attempt(self._attempt_record(request, retries, elapsed, outcome, result))
            if isinstance(result, _Reply):
                return LlmResponse(
                    text=self.scrub(result.text),  # a server echoing the key: not into a transcript
                    latency_ms=(self._clock() - start) * 1000.0,
                    prompt_tokens=result.prompt_tokens,
                    completion_tokens=result.completion_tokens,
                    http_status=result.status,
                    retries=retries,
                    extra=result.extra,
                )
            # nothing listening (a server restarting): retried past max_retries while the backoff
            # slept so far is below unreachable_s (counted in scheduled delays: deterministic)
            waiting = result.unreachable and slept < self.endpoint.unreachable_s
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

    def _attempt_record(
        self, request: LlmRequest, attempt: int, elapsed: float, outcome: Outcome, result: _Reply | _Failure
    ) -> AttemptRecord:
        return AttemptRecord(
            robot_id=request.robot_id,
            policy_round=request.policy_round,
            stage=request.stage,
            attempt=attempt,
            seconds=elapsed,
            bytes_read=_received_bytes(outcome),
            status=result.status,
            failure=None if isinstance(result, _Reply) else self._error(result, 0),
        )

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


async def exchange(client: httpx.AsyncClient, call: ChatCompletionsCall, step: Send) -> Outcome:
    """One attempt: POST, then read the body within the caps. The whole attempt (connect, send,
    headers, every chunk of the body) ends `timeout_s` after it began; the body is cut off as
    soon as it passes `max_response_bytes` (or announces more in its Content-Length)."""
    endpoint = call.endpoint
    cap = endpoint.max_response_bytes
    received = 0
    status: int | None = None
    try:
        async with asyncio.timeout(endpoint.timeout_s):
            request = client.stream("POST", call.url, content=step.payload, headers=dict(step.headers))
            async with request as response:
                status = response.status_code
                declared = _content_length(response.headers)
                if declared is not None and declared > cap:
                    return ResponseTooLarge(status, cap, 0, declared)
                chunks: list[bytes] = []
                async for chunk in response.aiter_bytes():
                    received += len(chunk)
                    if received > cap:
                        return ResponseTooLarge(status, cap, received, declared)
                    chunks.append(chunk)
                return Received(status, response.headers, b"".join(chunks))
    except TimeoutError:
        return AttemptTimedOut(endpoint.timeout_s, received, status)
    except (httpx.HTTPError, OSError, ValueError) as exc:  # ValueError: e.g. a bad header value
        return exc


def _content_length(headers: httpx.Headers) -> int | None:
    raw = headers.get("content-length")
    if raw is None:
        return None
    try:
        value = int(raw.strip())
    except ValueError:
        return None
    return value if value >= 0 else None


async def _drive(
    call: ChatCompletionsCall,
    request: LlmRequest,
    client: httpx.AsyncClient,
    sleep: Callable[[float], Awaitable[None] | None],
) -> LlmResponse:
    steps = call.steps(request)
    step: Step | LlmResponse = next(steps)
    while not isinstance(step, LlmResponse):
        if isinstance(step, Sleep):
            slept = sleep(step.seconds)
            if inspect.isawaitable(slept):
                await slept
            step = _answer(steps, None)
        else:
            step = _answer(steps, await exchange(client, call, step))
    return step


@functools.lru_cache(maxsize=1)
def _ssl_context() -> ssl.SSLContext:
    """One verified TLS context for every client (building one costs ~50 ms)."""
    return httpx.create_ssl_context()


def _timeouts(endpoint: LlmEndpoint) -> httpx.Timeout:
    return httpx.Timeout(endpoint.timeout_s)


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
        now: Clock = time.time,
        on_attempt: AttemptObserver | None = None,
    ) -> None:
        self._call = ChatCompletionsCall(endpoint, seed, read_api_key(endpoint), clock, now, on_attempt)
        self._sleep = sleep
        verify: ssl.SSLContext | bool = _ssl_context() if transport is None else True
        self._client = httpx.AsyncClient(transport=transport, timeout=_timeouts(endpoint), verify=verify)

    def __repr__(self) -> str:
        return f"HttpPolicyWriter({self._call!r})"

    async def complete(self, request: LlmRequest) -> LlmResponse:
        return await _drive(self._call, request, self._client, self._sleep)

    async def aclose(self) -> None:
        await self._client.aclose()

    async def __aenter__(self) -> HttpPolicyWriter:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()


def _run_coroutine(factory: Callable[[], Coroutine[Any, Any, _T]]) -> _T:
    """Run a coroutine to completion from sync code: in this thread's own fresh event loop, or in
    a helper thread when this thread already runs a loop."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(factory())
    with concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="llm-sync") as pool:
        return pool.submit(lambda: asyncio.run(factory())).result()


class SyncHttpPolicyWriter:
    """Blocking OpenAI-compatible policy writer implementing the PolicyWriter protocol; safe to
    call from several threads at once. Each call runs the async exchange in its own event loop
    (so the same caps hold: a blocking read cannot outlast timeout_s) with its own connection."""

    def __init__(
        self,
        endpoint: LlmEndpoint,
        seed: int,
        *,
        transport: httpx.AsyncBaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Clock = time.perf_counter,
        now: Clock = time.time,
        on_attempt: AttemptObserver | None = None,
    ) -> None:
        self._call = ChatCompletionsCall(endpoint, seed, read_api_key(endpoint), clock, now, on_attempt)
        self._sleep = sleep
        self._transport = transport
        self._endpoint = endpoint

    def __repr__(self) -> str:
        return f"SyncHttpPolicyWriter({self._call!r})"

    def complete(self, request: LlmRequest) -> LlmResponse:
        return _run_coroutine(lambda: self._complete(request))

    async def _complete(self, request: LlmRequest) -> LlmResponse:
        verify: ssl.SSLContext | bool = _ssl_context() if self._transport is None else True
        async with httpx.AsyncClient(
            transport=self._transport, timeout=_timeouts(self._endpoint), verify=verify
        ) as client:
            return await _drive(self._call, request, client, self._sleep)

    def close(self) -> None:
        """Nothing stays open between calls; kept for the context-manager protocol."""

    def __enter__(self) -> SyncHttpPolicyWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
