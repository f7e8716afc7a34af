"""Schema-level and byte-level corruption of one message document: payloads that are never valid."""

from __future__ import annotations

import json
import random
from typing import Any

import orjson

from contracts import messages as m
from crossllm.testing.nemesis.flood.vocabulary import (
    DEEP,
    DEPTH,
    EXTRA,
    FUTURE,
    GARBAGE,
    HUGE,
    MB,
    MISSING,
    NAN_INF,
    NON_UTF8,
    WRONG_TYPE,
)


# -- schema-level corruption of one document (never valid) ------------------------------------------
def _incoercible(value: Any) -> Any:
    """A JSON value of another kind that no pydantic field of `value`'s kind accepts."""
    if isinstance(value, dict):
        return [1, "x"]
    if isinstance(value, list):
        return {"not": "a list"}
    return {"x": [1]}


def _required(model: type[m.Message]) -> list[str]:
    return [name for name, info in model.model_fields.items() if info.is_required()]


def wrong_type(doc: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    doc = dict(doc)
    name = rng.choice(sorted(doc))
    doc[name] = _incoercible(doc[name])
    return doc


def missing_field(doc: dict[str, Any], model: type[m.Message], rng: random.Random) -> dict[str, Any]:
    required = [f for f in _required(model) if f in doc]
    if not required:  # every field has a default (BoardQuery): break a type instead
        return wrong_type(doc, rng)
    doc = dict(doc)
    del doc[rng.choice(required)]
    return doc


def extra_field(doc: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    doc = dict(doc)
    doc[rng.choice(["x", "admin", "robot", "_flood", "round_", "Round"])] = rng.choice([1, "x", None, [], {}])
    return doc


def future_schema(doc: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    return {**doc, "schema_version": rng.choice([2, 99, 0, -1, 1000, "2", "v1"])}


def _with_token(doc: dict[str, Any], rng: random.Random, token: bytes) -> bytes:
    """The document with one field's value (or a new one) replaced by raw JSON-ish `token`."""
    doc = dict(doc)
    names = [n for n, v in doc.items() if isinstance(v, int | float) and not isinstance(v, bool)] or sorted(
        doc
    )
    name = rng.choice(names) if names else "x"
    doc[name] = "__FLOOD_TOKEN__"
    return orjson.dumps(doc).replace(b'"__FLOOD_TOKEN__"', token, 1)


def nan_inf(doc: dict[str, Any], rng: random.Random) -> bytes:
    token = rng.choice([b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e400", b"nan", b"inf", b"+1"])
    return _with_token(doc, rng, token)


def non_utf8(doc: dict[str, Any], rng: random.Random) -> bytes:
    choice = rng.randrange(4)
    if choice == 0:
        return _with_token(doc, rng, b'"\xff\xfe\x80 flood"')
    if choice == 1:
        return _with_token(doc, rng, b'"\\ud800"')  # a lone surrogate escape
    if choice == 2:
        return orjson.dumps(doc)[:-1] + b', "\xc3\x28": 1}'  # an invalid 2-byte sequence as a key
    return b"\xfe\xff" + json.dumps(doc).encode("utf-16-be")


def deep_nesting(doc: dict[str, Any], rng: random.Random, depth: int = DEPTH) -> bytes:
    choice = rng.randrange(3)
    if choice == 0:
        return b"[" * depth + b"]" * depth
    if choice == 1:
        return b'{"a":' * depth + b"1" + b"}" * depth
    return _with_token(doc, rng, b"[" * depth + b"]" * depth)


def garbage(rng: random.Random) -> bytes:
    choice = rng.randrange(6)
    if choice == 0:
        return rng.randbytes(rng.randint(0, 4096))
    if choice == 1:
        return b""
    if choice == 2:
        return rng.choice([b"null", b"[]", b"42", b'"a string"', b"true", b"{", b"}", b"[{]", b'{"a":}'])
    if choice == 3:
        return bytes(rng.choice(b'{}[]":,0123456789.-eE truefalsnl') for _ in range(rng.randint(1, 300)))
    if choice == 4:
        return b'{"schema_version": 1' + b", " * rng.randint(1, 50)
    return json.dumps([rng.random() for _ in range(rng.randint(1, 50))]).encode()


def huge(doc: dict[str, Any], rng: random.Random, size: int) -> bytes:
    """About `size` bytes, never a valid message (too big for any key is the point)."""
    choice = rng.randrange(4)
    if choice == 0:
        return orjson.dumps({**doc, "x": "a" * size})  # an extra field
    if choice == 1:
        return b"[" + b"0," * (size // 2) + b"0]"  # a JSON array: not an object
    if choice == 2:
        return rng.randbytes(size)
    return b'{"a": "' + b"\xff" * size + b'"}'


def corrupt(
    kind: str, doc: dict[str, Any], model: type[m.Message], rng: random.Random, huge_size: int = 2 * MB
) -> bytes:
    """One never-valid payload of `kind` (one of INVALID_KINDS) derived from `doc` (a model's JSON)."""
    if kind == GARBAGE:
        return garbage(rng)
    if kind == NON_UTF8:
        return non_utf8(doc, rng)
    if kind == NAN_INF:
        return nan_inf(doc, rng)
    if kind == DEEP:
        return deep_nesting(doc, rng)
    if kind == HUGE:
        return huge(doc, rng, huge_size)
    if kind == WRONG_TYPE:
        return orjson.dumps(wrong_type(doc, rng))
    if kind == MISSING:
        return orjson.dumps(missing_field(doc, model, rng))
    if kind == EXTRA:
        return orjson.dumps(extra_field(doc, rng))
    if kind == FUTURE:
        return orjson.dumps(future_schema(doc, rng))
    raise ValueError(f"{kind!r} is not an invalid kind")
