"""Re-executing a run from its recorded LLM replies, with no LLM at all (reproducibility).

Every call of the original run is in `llm_transcripts.jsonl` (request messages, raw reply) and
`llm_calls.jsonl` (tokens, status). Replaying hands each request its recorded reply, after checking
that the request is exactly the one recorded: a different prompt means the code or configuration
changed, and the replay stops instead of silently producing a different run.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from shared.llm.writers import LlmRequest, LlmResponse, WriterAbort

CallKey = tuple[str, int, str, int | None]  # robot_id, round, stage, tick (tick-level calls only)


class RecordingMismatch(WriterAbort):
    """The replayed run asked something the recorded run did not."""


@dataclass(frozen=True)
class RecordedCall:
    messages: tuple[dict[str, str], ...]
    reply: str | None
    prompt_tokens: int | None
    completion_tokens: int | None
    http_status: int | None
    truncated: bool = False


@dataclass
class RecordedPolicyWriter:
    """A PolicyWriter answering from a recorded run."""

    calls: Mapping[CallKey, RecordedCall]
    used: set[CallKey] = field(default_factory=set)

    @classmethod
    def from_rows(
        cls, transcripts: Iterable[Mapping[str, Any]], llm_calls: Iterable[Mapping[str, Any]]
    ) -> RecordedPolicyWriter:
        usage = {(c["robot_id"], int(c["round"]), c["stage"], c.get("tick")): c for c in llm_calls}
        calls: dict[CallKey, RecordedCall] = {}
        for t in transcripts:
            key = (t["robot_id"], int(t["round"]), t["stage"], t.get("tick"))
            u = usage.get(key, {})
            calls[key] = RecordedCall(
                messages=tuple(dict(m) for m in t["messages"]),
                reply=t["reply"],
                prompt_tokens=u.get("prompt_tokens"),
                completion_tokens=u.get("completion_tokens"),
                http_status=u.get("http_status"),
                truncated=u.get("truncated") is True,
            )
        return cls(calls)

    def complete(self, request: LlmRequest) -> LlmResponse:
        key = (request.robot_id, request.policy_round, request.stage, request.tick)
        recorded = self.calls.get(key)
        if recorded is None:
            raise RecordingMismatch(f"{key}: the recorded run made no such call")
        if recorded.messages != tuple(request.messages):
            index = next(
                (
                    i
                    for i, (a, b) in enumerate(zip(recorded.messages, request.messages, strict=False))
                    if a != b
                ),
                min(len(recorded.messages), len(request.messages)),
            )
            raise RecordingMismatch(
                f"{key}: message {index} differs from the recorded prompt (code or config changed?)"
            )
        self.used.add(key)
        return LlmResponse(
            text=recorded.reply,
            prompt_tokens=recorded.prompt_tokens,
            completion_tokens=recorded.completion_tokens,
            http_status=recorded.http_status,
            extra={"finish_reason": "length"} if recorded.truncated else {},
        )
