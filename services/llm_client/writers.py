"""The two writers: `HttpPolicyWriter` (async) and `SyncHttpPolicyWriter` (blocking, thread-safe),
each driving `ChatCompletionsCall`'s steps with the one async exchange (an attempt within its
time and byte caps) and its own sleep."""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import inspect
import ssl
import time
from collections.abc import Awaitable, Callable, Coroutine, Generator
from types import TracebackType
from typing import Any, TypeVar

import httpx

from services.llm_client.api_key import read_api_key
from services.llm_client.call import ChatCompletionsCall, Clock
from services.llm_client.outcomes import (
    AttemptObserver,
    AttemptTimedOut,
    Outcome,
    Received,
    ResponseTooLarge,
    Send,
    Sleep,
    Step,
)
from shared.config import LlmEndpoint
from shared.llm.writers import LlmRequest, LlmResponse

_T = TypeVar("_T")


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


@functools.lru_cache(maxsize=1)
def _no_ca_context() -> ssl.SSLContext:
    """A verifying TLS context that trusts no CA: what a plain http:// endpoint's client gets (the
    stub, a local server), never loading the CA bundle it would not use (~50 ms of every robot's
    start-up); a redirect to https would fail verification, not go unverified."""
    return ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)


def _verify(endpoint: LlmEndpoint, transport: object | None) -> ssl.SSLContext | bool:
    if transport is not None:
        return True
    return _ssl_context() if endpoint.base_url.lower().startswith("https:") else _no_ca_context()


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
        verify = _verify(endpoint, transport)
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
        verify = _verify(self._endpoint, self._transport)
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
