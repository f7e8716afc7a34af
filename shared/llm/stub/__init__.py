"""The deterministic stub LLM: a pure stand-in for the per-robot policy writer F_M.

`stub_reply(seed, model, messages, faults)` reads the `<context>` block of the prompt, writes a
plausible policy in the model's personality for the requested stage and UCB mode, and renders it
as that model habitually does, optionally broken by one seeded fault (`StubFaults`).
"""

from shared.llm.stub.context import StubContext, read_context
from shared.llm.stub.faults import FAULT_KINDS, NO_FAULTS, FaultKind, StubFaults
from shared.llm.stub.personality import (
    PAPER_PERSONALITIES,
    Personality,
    derived_personality,
    personality_for,
)
from shared.llm.stub.reply import estimate_tokens, stub_reply

__all__ = [
    "FAULT_KINDS",
    "NO_FAULTS",
    "PAPER_PERSONALITIES",
    "FaultKind",
    "Personality",
    "StubContext",
    "StubFaults",
    "derived_personality",
    "estimate_tokens",
    "personality_for",
    "read_context",
    "stub_reply",
]
