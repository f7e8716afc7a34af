"""OpenAI's `response_format` for the stub: which requests get pure JSON, and that JSON.

The stub writes every reply as its model habitually does (bare, fenced with prose, or prefixed:
`stub_reply`), which is what the project's reply parser exists for. A request that asks for
`json_object` or `json_schema` gets the same reply object as pure JSON instead: the object the
project's parser recovers from the habitual text (`parse_policy_reply`), serialized with the
model's own indentation. So the format changes the envelope of a reply, never the policy in it:
parse(json reply) == parse(habitual reply), field for field.

`honour` (the default, STUB_RESPONSE_FORMAT) shapes every client's reply alike, crossllm's own
included; `ignore` answers every request with the habitual reply (the stub before it knew
response_format). A run's robots send no response_format to the stub (`llm_writers.slot_endpoint`
sets `none` for it), so their transcripts equal the in-process stub's byte for byte either way.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from shared.llm.stub import personality_for
from shared.policy.parsing import parse_policy_reply

FormatType = Literal["text", "json_object", "json_schema"]
FORMAT_TYPES: tuple[FormatType, ...] = ("text", "json_object", "json_schema")
FormatMode = Literal["honour", "ignore"]


@dataclass(frozen=True)
class ResponseFormat:
    """A request's `response_format`: its type and, for json_schema, the schema's name and body."""

    type: FormatType
    name: str | None = None
    schema: Mapping[str, Any] | None = field(default=None, repr=False)
    strict: bool = False

    @property
    def wants_json(self) -> bool:
        return self.type != "text"


def honoured(mode: FormatMode) -> bool:
    """Whether a request's response_format shapes the reply (STUB_RESPONSE_FORMAT)."""
    return mode == "honour"


def _is_json_object(text: str) -> bool:
    try:
        return isinstance(json.loads(text), dict)
    except ValueError:
        return False


def json_content(text: str, model: str) -> str:
    """The reply `text` as pure JSON: unchanged when it already is a JSON object (a bare model, a
    per-tick action), else the object the parser recovers from it, re-serialized. A reply with no
    object in it (the `garbage` content fault) stays as it is: the fault models a reply that
    ignores the format, which a parser must survive."""
    if _is_json_object(text.strip()):
        return text
    obj = parse_policy_reply(text)
    if obj is None:
        return text
    return json.dumps(obj, indent=personality_for(model).indent)
