"""`stream: true`: a chat completion as OpenAI's Server-Sent Events.

    data: {chat.completion.chunk: delta {role: assistant, content: ""}}
    data: {chat.completion.chunk: delta {content: "piece"}}        one per piece of the content
    data: {chat.completion.chunk: delta {}, finish_reason: "stop"}
    data: {chat.completion.chunk: choices [], usage {...}}         with stream_options.include_usage
    data: [DONE]

The pieces are the content cut after each run of whitespace (a word and the spaces after it), so
they join to exactly the non-streamed content; every chunk carries the completion's id, created,
model and system_fingerprint, and the usage chunk its usage.

A `malformed` transport fault breaks a stream halfway through its events: variant 0 (a truncated
body when not streamed) sends one event whose JSON is cut off and ends the stream there, variant 1
drops the connection there (no finish_reason, no [DONE]: the transfer ends early).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import orjson

_PIECE = re.compile(r"\S+\s*|\s+")

DONE = b"data: [DONE]\n\n"


class StreamCut(Exception):
    """Raised inside a stream to make the server drop the connection mid-body (a transport fault)."""


def pieces(content: str) -> list[str]:
    """The content deltas of a stream, in order; "".join(pieces(c)) == c."""
    return _PIECE.findall(content)


def event(payload: Any) -> bytes:
    return b"data: " + orjson.dumps(payload) + b"\n\n"


def chunk_events(completion: dict[str, Any], include_usage: bool) -> list[bytes]:
    """The whole stream of one completion (from `completion_body`), [DONE] included."""
    (choice,) = completion["choices"]
    head = {key: completion[key] for key in ("id", "model", "system_fingerprint", "created")}

    def chunk(delta: dict[str, Any], finish: str | None) -> dict[str, Any]:
        body: dict[str, Any] = {
            "id": head["id"],
            "object": "chat.completion.chunk",
            "created": head["created"],
            "model": head["model"],
            "system_fingerprint": head["system_fingerprint"],
            "choices": [{"index": 0, "delta": delta, "logprobs": None, "finish_reason": finish}],
        }
        if include_usage:
            body["usage"] = None  # as OpenAI: null on every chunk but the last
        return body

    events = [event(chunk({"role": "assistant", "content": ""}, None))]
    events += [event(chunk({"content": piece}, None)) for piece in pieces(choice["message"]["content"])]
    events.append(event(chunk({}, choice["finish_reason"])))
    if include_usage:
        last = chunk({}, None)
        last["choices"], last["usage"] = [], completion["usage"]
        events.append(event(last))
    events.append(DONE)
    return events


def broken_events(events: list[bytes], variant: int) -> Iterator[bytes]:
    """The stream under a `malformed` fault: the first half of the events, then one event with
    truncated JSON and the end (variant 0) or a dropped connection (variant 1)."""
    half = max(1, len(events) // 2)
    yield from events[:half]
    if variant == 0:
        yield events[half][: max(8, len(events[half]) // 2)] + b"\n\n"
        return
    raise StreamCut("stream cut mid-way (injected by the stub)")
