"""Recover a policy dict from whatever an LLM replied (SPEC section 2, paper section III-B).

A JSON object first, else a Python dict literal (`ast.literal_eval`, never `eval`), from anywhere in
the text: bare, inside code fences, or with prose around it. [decision] When the text holds several
objects, the first one that carries a policy field wins (models often echo an example first, but
an example usually comes without the fields, and a reply that restates the old policy before the
new one is rare); failing that, the first object.
"""

from __future__ import annotations

import ast
import json
import re
from collections.abc import Iterator
from typing import Any

from shared.policy.schema import POLICY_FIELDS

MAX_REPLY_CHARS = 50_000  # longer replies are cut before parsing: literal_eval is not for megabytes
MAX_SPANS = 64  # `{` positions tried at most, so brace-ridden garbage stays cheap
_FENCE = re.compile(r"```[a-zA-Z0-9_-]*[ \t]*\n?(.*?)```", re.DOTALL)
# a JSON string literal (group 1, kept whole) or a comma before a closing bracket (group 2, the bracket)
_TRAILING_COMMA = re.compile(r'("(?:[^"\\]|\\.)*")|,\s*([}\]])')
_NESTINGS = ("policy", "motion", "parameters", "regional_actions", "rho", "actions")


def _int_or_float(digits: str) -> int | float:
    """A JSON integer; one past Python's int-string limit (4300 digits) becomes a float (+-inf), so
    the object still parses and the sanitizer finds the field invalid (not finite)."""
    try:
        return int(digits)
    except ValueError:
        return float(digits)


def _json_loads(text: str) -> Any:
    return json.loads(text, parse_int=_int_or_float)


def _loads_without_trailing_commas(text: str) -> Any:
    """JSON with every comma before a closing bracket dropped; one inside a string literal is kept."""
    return _json_loads(_TRAILING_COMMA.sub(lambda m: m[1] or m[2], text))


def _load(candidate: str) -> dict[str, Any] | None:
    """JSON, then a Python literal, then JSON with trailing commas removed."""
    for attempt in (_json_loads, ast.literal_eval, _loads_without_trailing_commas):
        try:
            value = attempt(candidate)
        except (ValueError, SyntaxError, TypeError, RecursionError, MemoryError, OverflowError):
            continue
        if isinstance(value, dict):
            return {str(k): v for k, v in value.items()}
    return None


def _outside_strings(text: str, start: int = 0) -> Iterator[tuple[int, str]]:
    """(index, character) of `text` from `start` that lie outside '...' and "..." literals
    (backslash escapes honoured; the quotes themselves are not yielded)."""
    quote, escaped = "", False
    for i in range(start, len(text)):
        ch = text[i]
        if quote:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        else:
            yield i, ch


def _span_end(text: str, open_at: int) -> int:
    """Index of the `}` closing the `{` at open_at (braces inside strings skipped), or -1."""
    depth = 0
    for i, ch in _outside_strings(text, open_at):
        if ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0:
                return i
    return -1


def _objects_in(text: str) -> Iterator[dict[str, Any]]:
    """Each parseable `{...}` span, left to right; an object that parses is skipped as a whole,
    one that does not (truncated, prose inside) is searched for inner objects."""
    start, tries = 0, 0
    while (open_at := text.find("{", start)) != -1 and tries < MAX_SPANS:
        tries += 1
        close_at = _span_end(text, open_at)
        obj = _load(text[open_at : close_at + 1]) if close_at != -1 else None
        if obj is not None:
            yield obj
            start = close_at + 1
        else:
            start = open_at + 1


def _carries_policy(obj: dict[str, Any]) -> bool:
    keys = set(obj)
    for nest in _NESTINGS:
        inner = obj.get(nest)
        if isinstance(inner, dict):
            keys |= set(map(str, inner))
    return bool(keys & set(POLICY_FIELDS))


def recover_dicts(text: str) -> list[dict[str, Any]]:
    """All dicts recoverable from the reply, in order of appearance (whole text, fences, spans)."""
    text = text[:MAX_REPLY_CHARS]
    found: list[dict[str, Any]] = []
    whole = _load(text.strip())
    if whole is not None:
        return [whole]
    for block in _FENCE.findall(text):
        obj = _load(block.strip())
        if obj is not None:
            found.append(obj)
    if found:
        return found
    found.extend(_objects_in(text))
    return found


def parse_policy_reply(text: str | None) -> dict[str, Any] | None:
    """The dict the sanitizer should see, or None when no dict is recoverable (=> fallback)."""
    if not text:
        return None
    candidates = recover_dicts(text)
    if not candidates:
        return None
    for obj in candidates:
        if _carries_policy(obj):
            return obj
    return candidates[0]


MAX_NESTING_SHOWN = 100
"""Bracket nesting past which an unparseable reply is described as too deep."""


def _nesting_depth(text: str) -> int:
    """Deepest bracket nesting outside string literals (an iterative scan: no recursion)."""
    depth = deepest = 0
    for _, ch in _outside_strings(text):
        if ch in "[{(":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]})":
            depth = max(0, depth - 1)
    return deepest


def unparseable_reason(text: str | None) -> str:
    """Why no dict could be recovered from `text` (for the `error` of an llm_calls.jsonl line);
    call it only when parse_policy_reply(text) is None. Deterministic: no positions of chance."""
    if text is None:
        return "no reply"
    if not text.strip():
        return "unparseable reply: empty"
    size = f"{len(text)} chars"
    if len(text) > MAX_REPLY_CHARS:
        size += f", parsed only the first {MAX_REPLY_CHARS}"
    head = text[:MAX_REPLY_CHARS]
    try:
        whole = _json_loads(head.strip())
    except RecursionError:
        return f"unparseable reply: nested too deeply ({size})"
    except (ValueError, TypeError, MemoryError, OverflowError):
        pass
    else:
        kind = "null" if whole is None else type(whole).__name__
        return f"unparseable reply: valid JSON but a {kind}, not an object ({size})"
    depth = _nesting_depth(head)
    if depth > MAX_NESTING_SHOWN:
        return f"unparseable reply: brackets nested {depth} deep ({size})"
    if "{" not in head:
        return f"unparseable reply: no JSON object or Python dict in it ({size})"
    return f"unparseable reply: no JSON object or Python dict could be read ({size})"
