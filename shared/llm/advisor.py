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


def _urls(config: Mapping[str, Any]) -> str:
    default = _llm(config).get("endpoint")
    urls = []
    for slot in config.get("roster") or []:
        own = slot.get("llm") if isinstance(slot, Mapping) else None
        endpoint = own if isinstance(own, Mapping) else default
        if isinstance(endpoint, Mapping) and endpoint.get("base_url"):
            urls.append(str(endpoint["base_url"]))
    if not urls and isinstance(default, Mapping) and default.get("base_url"):
        urls.append(str(default["base_url"]))
    unique = list(dict.fromkeys(urls))
    return f" at {', '.join(unique)}" if unique else ""


def describe_advisor(config: Mapping[str, Any]) -> str:
    """E.g. `rule-based (crossllm rule v1)`, `LLM: stub`, `LLM: Phi-4 (http at http://h:8080/v1)`,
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
    else:  # the roster's model names, and where they were asked (one local server may answer all)
        models = _models(config)
        text = f"LLM: {', '.join(models) if models else '?'} ({backend}{_urls(config)})"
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
