"""`ChatCompletionsCall`, the I/O-free core of both writers: the request (payload, headers,
response format), the classification of what came back and the retry loop, as a generator of
steps."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Generator, Sequence
from typing import Any

import httpx
import orjson

from contracts.http import ATTEMPT_HEADER
from services.llm_client.api_key import LlmClientError, scrub_secret
from services.llm_client.outcomes import (
    AttemptObserver,
    AttemptRecord,
    AttemptTimedOut,
    Failure,
    Outcome,
    Received,
    Reply,
    ResponseTooLarge,
    Send,
    Sleep,
    Step,
)
from services.llm_client.reading import parse_completion, retry_after_s, server_message, short
from shared.config import MAX_BACKOFF_S, LlmEndpoint
from shared.llm.writers import LlmRequest, LlmResponse
from shared.policy.prompts import policy_json_schema

log = logging.getLogger("services.llm_client")  # the package's name, as before it was split

MAX_DELAY_S = MAX_BACKOFF_S
"""Cap on one wait between attempts (an endpoint's max_backoff_s is at most this)."""
UNREACHABLE_MIN_DELAY_S = 1.0
"""Least wait between the extra attempts at a server that is not listening (see unreachable_s)."""
_RETRYABLE_STATUS = frozenset({408, 429})  # plus every 5xx
_RETRY_AFTER_STATUS = frozenset({429, 503})

Clock = Callable[[], float]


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

    def classify(self, outcome: Outcome) -> Reply | Failure:
        if isinstance(outcome, AttemptTimedOut):
            return Failure("timeout", str(outcome), retryable=True, status=outcome.status)
        if isinstance(outcome, ResponseTooLarge):
            return Failure("response too large", str(outcome), retryable=True, status=outcome.status)
        if isinstance(outcome, httpx.TimeoutException):
            detail = f"no response within {self.endpoint.timeout_s} s ({type(outcome).__name__})"
            return Failure("timeout", detail, retryable=True)
        if isinstance(outcome, httpx.TransportError | OSError):
            refused = isinstance(outcome, httpx.ConnectError | ConnectionRefusedError)
            said = str(outcome) or "the server closed or reset the connection"
            detail = short(f"{type(outcome).__name__}: {said}")
            return Failure("connection error", detail, retryable=True, unreachable=refused)
        if isinstance(outcome, Exception):
            return Failure("transport error", short(f"{type(outcome).__name__}: {outcome}"), retryable=True)
        if isinstance(outcome, httpx.Response):
            outcome = Received(outcome.status_code, outcome.headers, outcome.content)
        status = outcome.status
        if 200 <= status < 300:
            return parse_completion(status, outcome.body)
        retryable = status in _RETRYABLE_STATUS or status >= 500
        honoured = status in _RETRY_AFTER_STATUS
        return Failure(
            f"HTTP {status}",
            server_message(outcome.body),
            retryable=retryable,
            status=status,
            retry_after_s=retry_after_s(outcome.headers, self._now()) if honoured else None,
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
            if isinstance(result, Reply):
                return LlmResponse(
                    text=self.scrub(result.text),  # a server echoing the key: not into a transcript
                    latency_ms=(self._clock() - start) * 1000.0,
                    prompt_tokens=result.prompt_tokens,
                    completion_tokens=result.completion_tokens,
                    cached_tokens=result.cached_tokens,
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
        self, request: LlmRequest, attempt: int, elapsed: float, outcome: Outcome, result: Reply | Failure
    ) -> AttemptRecord:
        return AttemptRecord(
            robot_id=request.robot_id,
            policy_round=request.policy_round,
            stage=request.stage,
            attempt=attempt,
            seconds=elapsed,
            bytes_read=_received_bytes(outcome),
            status=result.status,
            failure=None if isinstance(result, Reply) else self._error(result, 0),
        )

    def _error(self, failure: Failure, retries: int) -> str:
        text = failure.summary + (f" after {retries} retries" if retries else "")
        if failure.detail:
            text += f": {failure.detail}"
        return self.scrub(text)
