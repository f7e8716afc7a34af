"""How long a healthy run may take before the launcher gives up on it (SPEC section 8, issue 8)."""

from __future__ import annotations

from shared.config import ExperimentConfig, LlmEndpoint
from shared.eval_schedule import eval_rounds

JOIN_ALLOWANCE_S = 120.0
"""Every service up, connected and joined (the world's default join wait)."""
TICK_BOUND_S = 0.5
"""One lock-step tick of every robot, on a loaded machine (measured: a few ms)."""
BOUNDARY_BOUND_S = 120.0
"""One boundary without a remote LLM (board, stub or no LLM, checkpoints, commit)."""
DEADLINE_MARGIN_S = 120.0
"""Exports and shutdown."""


def llm_call_bound_s(endpoint: LlmEndpoint) -> float:
    """The longest one LLM call can take: every attempt timing out, every backoff waited."""
    from services.llm_client import MAX_DELAY_S  # httpx and the prompts: only a run with a remote LLM

    waits = sum(min(MAX_DELAY_S, endpoint.backoff_s * 2.0**i) for i in range(endpoint.max_retries))
    return endpoint.timeout_s * (endpoint.max_retries + 1) + waits


def run_deadline_s(cfg: ExperimentConfig) -> float:
    """How long a healthy run may take before the launcher gives up on it:
    join + K x (T_max x per-tick bound + per-boundary bound) + margin, where a boundary with a
    remote LLM (`http`) adds its slowest robot's worst call (robots call in parallel), and the
    per-tick-LLM controller adds its capped tick calls; evaluation rollouts add their episodes' ticks."""
    boundary = BOUNDARY_BOUND_S
    tick_calls = 0.0
    if cfg.llm.backend == "http":
        call = max(llm_call_bound_s(ep) for ep in (cfg.endpoint_for(s) for s in cfg.robots) if ep)
        boundary += call
        if cfg.controller == "llm_tick":
            tick_calls = min(cfg.rounds * cfg.max_ticks, cfg.llm.tick_call_cap) * call
    rounds = cfg.rounds * (cfg.max_ticks * TICK_BOUND_S + boundary)
    evals = len(eval_rounds(cfg)) * cfg.eval_episodes * cfg.max_ticks * TICK_BOUND_S
    return JOIN_ALLOWANCE_S + rounds + tick_calls + evals + DEADLINE_MARGIN_S
