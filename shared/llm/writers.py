"""The policy-writer seam: what an LLM call is, whatever answers it (SPEC sections 2-3).

The core never talks HTTP: a `PolicyWriter` turns one `LlmRequest` into one `LlmResponse`. The
deterministic stub lives here; a real OpenAI-compatible client implements the same protocol at
the service edge.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from shared.llm.stub import NO_FAULTS, StubFaults, estimate_tokens, stub_reply

Stage = Literal["init", "refine", "tick"]


@dataclass(frozen=True)
class LlmRequest:
    """One boundary call: the robot's prompt for the policy of `policy_round`."""

    robot_id: str
    model: str
    policy_round: int
    stage: Stage
    mode: str | None  # UCB advice z^{k+1}; None at init and wherever UCB is off
    messages: tuple[dict[str, str], ...]
    tick: int | None = None  # tick-level calls only (per-tick-LLM baseline)
    context: Mapping[str, Any] | None = field(default=None, compare=False, repr=False)
    """The data the messages were rendered from (shared/policy/context.py), for a writer that reads
    data, not text (the rule-based advisor); never sent to an LLM, never recorded. None for
    tick-level calls."""


@dataclass(frozen=True)
class LlmResponse:
    """What came back. `text` None means no reply at all (the caller falls back)."""

    text: str | None
    latency_ms: float = 0.0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    http_status: int | None = None
    retries: int = 0
    error: str | None = None
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def truncated(self) -> bool:
        """The server stopped at max_tokens (OpenAI's finish_reason `length`): the reply is cut."""
        return self.extra.get("finish_reason") == "length"


class WriterAbort(Exception):
    """A writer failure that must stop the run instead of becoming a fallback (e.g. a replay
    that no longer matches its recording)."""


class PolicyWriter(Protocol):
    """Anything that answers an LlmRequest; must be safe to call from several threads at once."""

    def complete(self, request: LlmRequest) -> LlmResponse: ...


@dataclass(frozen=True)
class StubPolicyWriter:
    """The deterministic stub LLM behind the PolicyWriter seam: same prompt, same reply."""

    seed: int
    faults: StubFaults = NO_FAULTS
    latency_ms: float = 0.0

    def complete(self, request: LlmRequest) -> LlmResponse:
        text = stub_reply(self.seed, request.model, request.messages, self.faults)
        prompt = "".join(m["content"] for m in request.messages)
        return LlmResponse(
            text=text,
            latency_ms=self.latency_ms,
            prompt_tokens=estimate_tokens(prompt),
            completion_tokens=estimate_tokens(text),
        )


@dataclass(frozen=True)
class RoutedPolicyWriter:
    """One writer per robot (each robot owns its LLM): requests go to their robot's writer."""

    writers: dict[str, PolicyWriter]

    def complete(self, request: LlmRequest) -> LlmResponse:
        return self.writers[request.robot_id].complete(request)


BUDGET_ERROR = "token budget exhausted"


def tokens_of(response: LlmResponse) -> int:
    """Prompt + completion tokens a call spent (0 where the backend reported none)."""
    return (response.prompt_tokens or 0) + (response.completion_tokens or 0)


def calls_allowed(budget: int | None, spent: int) -> bool:
    """A boundary's calls are made only while the calls before it spent less than the budget."""
    return budget is None or spent < budget


def budget_refusal(budget: int | None, spent: int) -> LlmResponse:
    """What a robot 'receives' when the budget forbids its call: no reply, so it falls back."""
    return LlmResponse(text=None, error=f"{BUDGET_ERROR}: {spent} of {budget} tokens spent")


def complete_all(writer: PolicyWriter, requests: Sequence[LlmRequest]) -> list[LlmResponse]:
    """The N calls of one boundary, issued concurrently (one worker thread per robot, as in the
    paper); results come back in request order whatever order they finish in."""

    def guarded(request: LlmRequest) -> LlmResponse:
        try:
            return writer.complete(request)
        except WriterAbort:
            raise
        except Exception as exc:  # a writer bug or outage is a failed call, never a crashed run
            return LlmResponse(text=None, error=f"{type(exc).__name__}: {exc}")

    if len(requests) <= 1:
        return [guarded(r) for r in requests]
    with ThreadPoolExecutor(max_workers=len(requests), thread_name_prefix="llm") as pool:
        return list(pool.map(guarded, requests))
