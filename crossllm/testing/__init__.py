"""The test wing: fault and hostile-input harness for tests, `make chaos` and `make llm-faults`.

- `hostile`: the pure vocabulary of a hostile LLM server (fault kinds, variants, `FaultPlan`) and
  what a correct client makes of each; re-exported here.
- `hostile_server` (`python -m crossllm.testing.hostile_server`): the OpenAI-compatible server that
  breaks the stub's replies on that plan. It imports the product's stub (`services.llm_stub`); the
  product never imports it.
- `nemesis`: faults injected into real runs (process kills, message floods, hostile LLM replies)
  and their checkers.

Nothing in contracts/, shared/, services/ or crossllm/ outside this package imports crossllm.testing
(tests/contract/test_layering.py holds that).
"""

from crossllm.testing.hostile import (
    HOSTILE_KINDS,
    FaultEvent,
    FaultPlan,
    HostileKind,
    layer_of,
    request_key,
)

__all__ = ["HOSTILE_KINDS", "FaultEvent", "FaultPlan", "HostileKind", "layer_of", "request_key"]
