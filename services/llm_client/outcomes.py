"""What the I/O-free core and its drivers hand each other: the steps of a call (send attempt n /
sleep s), what one attempt produced, what it cost (for an observer) and how it was classified."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import httpx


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
class Reply:
    text: str
    status: int
    prompt_tokens: int | None
    completion_tokens: int | None
    extra: dict[str, str]
    cached_tokens: int | None = None  # usage.prompt_tokens_details.cached_tokens (OpenAI's field)


@dataclass(frozen=True)
class Failure:
    summary: str  # "HTTP 500", "timeout", "connection error", "malformed response body", ...
    detail: str | None
    retryable: bool
    status: int | None = None
    retry_after_s: float | None = None
    unreachable: bool = False  # nothing listening (connection refused): see unreachable_s
