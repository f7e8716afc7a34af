"""One round-boundary step of one robot (SPEC sections 2-3), minus the call itself.

At a boundary a robot either installs DEFAULT_POLICY without any call (no LLM: the RL-only
baseline), keeps its policy without any call (past the advice timing M, `refine_rounds`),
"receives" a refusal because the token budget is spent, or calls its LLM; whatever
came back is then installed and recorded as one llm_calls.jsonl line plus one transcript line.
The in-process runner (N sync calls at once) and the robot service (one awaited call) both do
exactly this; they differ only in how they make the call and where the rows go.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from contracts import messages as m
from shared.config import ExperimentConfig
from shared.exports import llm_call_row
from shared.llm.writers import LlmRequest, LlmResponse, budget_refusal, calls_allowed, tokens_of
from shared.policy.parsing import unparseable_reason
from shared.robot.agent import PolicyInstall, RobotAgent

BoundaryKind = Literal["default", "keep", "refuse", "call"]


@dataclass(frozen=True)
class BoundaryPlan:
    """What a boundary does: `default` (install DEFAULT_POLICY, no call, no row), `keep` (keep the
    current policy, no call, no row), `refuse` (the budget is spent: install `refusal` as the
    reply) or `call` (ask the LLM)."""

    kind: BoundaryKind
    refusal: LlmResponse | None = None  # set exactly when kind is `refuse`


def calls_writer(cfg: ExperimentConfig, policy_round: int) -> bool:
    """Whether the boundary producing policy `policy_round` asks the policy writer: never without
    one (backend `none`), and past the advice timing M (`refine_rounds`) only the first M
    refinements (policies 2..M+1) do. The metrics service expects a boundary row exactly then."""
    if cfg.llm.backend == "none":
        return False
    return cfg.refine_rounds is None or policy_round <= cfg.refine_rounds + 1


def plan_boundary(cfg: ExperimentConfig, tokens_spent: int, policy_round: int) -> BoundaryPlan:
    """The boundary's plan from the LLM backend, the advice timing and the tokens the calls before
    it spent."""
    if cfg.llm.backend == "none":
        return BoundaryPlan("default")
    if not calls_writer(cfg, policy_round):
        return BoundaryPlan("keep")
    budget = cfg.llm.token_budget
    if calls_allowed(budget, tokens_spent):
        return BoundaryPlan("call")
    return BoundaryPlan("refuse", budget_refusal(budget, tokens_spent))


@dataclass(frozen=True)
class BoundaryCall:
    """One installed boundary reply: the install and its row (llm_calls.jsonl line + transcript)."""

    install: PolicyInstall
    row: m.LlmCallRow

    @property
    def tokens(self) -> int:
        """Prompt + completion tokens the call spent (counted against the budget)."""
        return tokens_of(self.install.response)


def install_reply(agent: RobotAgent, request: LlmRequest, response: LlmResponse) -> BoundaryCall:
    """Install `response` (sanitized, or the stage's fallback) as `agent`'s policy and record it.
    A reply that came back but held no recoverable dict gets an `error` saying why (a failed call
    already has its own)."""
    install = agent.install(request, response)
    error = response.error
    if not install.parsed and error is None:
        error = unparseable_reason(response.text)
    return BoundaryCall(install, llm_call_row(install, request.messages, response.text, error))
