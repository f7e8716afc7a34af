"""Which policy writer produced a run's policies, in words (issue #23: the report and summary.json
state plainly whether a result is an LLM's or the rule-based advisor's).

Read from a resolved configuration as config.json holds it (a dict), so a report names the advisor
of any run directory without rebuilding its configuration.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from shared.llm.rule import RULE_VERSION


def _models(config: Mapping[str, Any]) -> list[str]:
    roster = config.get("roster") or []
    names = [str(slot.get("model")) for slot in roster if isinstance(slot, Mapping) and slot.get("model")]
    return list(dict.fromkeys(names))


def _llm(config: Mapping[str, Any]) -> Mapping[str, Any]:
    llm = config.get("llm")
    return llm if isinstance(llm, Mapping) else {}


def describe_advisor(config: Mapping[str, Any]) -> str:
    """E.g. `rule-based (crossllm rule v1)`, `LLM: stub`, `LLM: SmolLM2-360M-Instruct (http)`,
    `none (RL-only: DEFAULT_POLICY)`; with the advice timing M, `; refines after rounds 1..M, then
    keeps` (`; initial policy only, then keeps` for M = 0)."""
    llm = _llm(config)
    backend = str(llm.get("backend") or "stub")
    if backend == "rule":
        text = f"rule-based ({RULE_VERSION})"
    elif backend == "none":
        text = "none (RL-only: DEFAULT_POLICY)"
    elif backend == "stub":
        faults = str(llm.get("stub_faults") or "")
        text = "LLM: stub" + (f" (faults {faults})" if faults else "")
    else:
        models = _models(config)
        text = f"LLM: {', '.join(models) if models else '?'} ({backend})"
    m = config.get("refine_rounds")
    if isinstance(m, int) and not isinstance(m, bool):
        text += (
            "; initial policy only, then keeps" if m == 0 else f"; refines after rounds 1..{m}, then keeps"
        )
    return text


def writer_kind(config: Mapping[str, Any]) -> str:
    """The first word of `describe_config`: `LLM`, `rule advisor` or `no LLM`."""
    llm = _llm(config)
    return {"rule": "rule advisor", "none": "no LLM"}.get(str(llm.get("backend") or ""), "LLM")
