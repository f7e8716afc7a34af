"""Reading what a server sent: a completion's text and token counts, a server's error message,
why a body is not JSON, and a Retry-After (seconds or an HTTP date)."""

from __future__ import annotations

import datetime
import email.utils
import re
from collections.abc import Mapping
from typing import Any

import httpx
import orjson

from services.llm_client.outcomes import Failure, Reply

_DETAIL_CHARS = 200
ORJSON_MAX_DEPTH = 1024
"""orjson refuses documents nested deeper than this."""


def short(text: str) -> str:
    flat = re.sub(r"\s+", " ", "".join(ch if ch.isprintable() else " " for ch in text)).strip()
    return flat if len(flat) <= _DETAIL_CHARS else flat[: _DETAIL_CHARS - 3] + "..."


def retry_after_s(headers: httpx.Headers, now: float) -> float | None:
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


def server_message(body: bytes) -> str | None:
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        return short(_decoded(body)) or None
    if isinstance(data, dict):
        err = data.get("error", data.get("detail"))
        if isinstance(err, dict) and isinstance(err.get("message"), str):
            return short(err["message"])
        if isinstance(err, str):
            return short(err)
    return short(_decoded(body)) or None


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
    return short(message)


def _token_count(usage: Mapping[str, Any], key: str) -> int | None:
    value = usage.get(key)
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else None


def _cached_tokens(usage: Mapping[str, Any]) -> int | None:
    """The prompt tokens a server served from its cache: OpenAI's `prompt_tokens_details.
    cached_tokens` (the price table charges them at the cached-input price)."""
    details = usage.get("prompt_tokens_details")
    return _token_count(details, "cached_tokens") if isinstance(details, dict) else None


def parse_completion(status: int, body: bytes) -> Reply | Failure:
    def malformed(why: str) -> Failure:
        return Failure("malformed response body", why, retryable=True, status=status)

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
    return Reply(
        text=content,
        status=status,
        prompt_tokens=_token_count(usage, "prompt_tokens"),
        completion_tokens=_token_count(usage, "completion_tokens"),
        cached_tokens=_cached_tokens(usage),
        extra={"finish_reason": finish} if isinstance(finish, str) else {},
    )
