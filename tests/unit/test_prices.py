"""Cost in money (issue #23 item 4): the price arithmetic, cost_usd on every call row, and the
money budget beside the token budget, in process and through the services (in-memory bus).

Hand values: a reply of 60 prompt + 40 completion tokens. At the test table
Llama-3.3-70B-Instruct (r1) costs (60 * 1.0 + 40 * 2.0) / 1e6 = 140e-6 USD a call, Phi-4 (r2)
(60 * 0.5 + 40 * 0.5) / 1e6 = 50e-6, and Llama-3.1-70B-Instruct (r3) is not in the table: 0.
One boundary of the three robots: 190e-6 USD.
"""

from __future__ import annotations

import asyncio
import json
import threading
from pathlib import Path
from typing import Any

import pytest

from services.in_memory import run_in_memory
from services.llm_client.reading import parse_completion
from services.llm_writers import ThreadedStub
from shared.config import ConfigError, ExperimentConfig, resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import LlmRequest, LlmResponse
from shared.prices import ModelPrice, nano_usd, price_of
from shared.robot.boundary import BoundaryPlan, plan_boundary

PRICES = {"Llama-3.3-70B-Instruct": {"input": 1.0, "output": 2.0}, "Phi-4": {"input": 0.5, "output": 0.5}}
REPLY = json.dumps({
    "step_size": 2.0, "near_step_size": 0.25, "max_turn_deg": 45.0, "align_threshold_deg": 5.0,
    "near_distance": 4.0, "far_misaligned": "TURN_ONLY", "far_aligned": "TURN_AND_FORWARD",
    "near_misaligned": "TURN_AND_FORWARD_SMALL", "near_aligned": "FORWARD",
    "mission": "m", "rationale": "r", "expected_dqn_improvement": "e", "cross_llm_summary": "c",
})  # fmt: skip


def _cfg(rounds: int = 3, **over: Any) -> ExperimentConfig:
    return resolve_config("C4", overrides=[("rounds", rounds), ("max_ticks", 5), ("llm.prices", PRICES),
                                           *over.items()])  # fmt: skip


class Fixed:
    """Every call answered with the same valid reply of 60 + 40 tokens."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int]] = []
        self._lock = threading.Lock()

    def complete(self, request: LlmRequest) -> LlmResponse:
        with self._lock:
            self.calls.append((request.robot_id, request.policy_round))
        return LlmResponse(REPLY, prompt_tokens=60, completion_tokens=40)


# ---- the arithmetic -----------------------------------------------------------------------------
def test_a_call_costs_its_tokens_at_its_models_price() -> None:
    price = ModelPrice(input=3.0, cached_input=0.3, output=15.0)
    # 1000 prompt tokens of which 400 cached, 200 completion: (600 * 3 + 400 * 0.3 + 200 * 15) / 1e6
    assert price.cost_usd(1000, 200, 400) == pytest.approx((1800 + 120 + 3000) / 1e6, abs=1e-12)
    assert price.cost_usd(1000, 200, 400) == 0.00492
    # no cached price: cached tokens at the input price; no cache count: every prompt token at it
    assert ModelPrice(input=3.0, output=15.0).cost_usd(1000, 200, 400) == 0.006
    assert price.cost_usd(1000, 200) == 0.006
    # counts the server did not report are 0; more cached than prompt tokens is capped at the prompt
    assert price.cost_usd(None, None) == 0.0
    assert price.cost_usd(10, 0, 50) == 0.000003  # 10 * 0.3 / 1e6
    # rounded to the nano-dollar: 1 token at $0.0001 / 1M = 1e-10 USD is 0
    assert ModelPrice(input=0.0001, output=0.0).cost_usd(1, 0) == 0.0
    assert nano_usd(0.00492) == 4_920_000


def test_the_price_table_names_models_and_rejects_bad_prices() -> None:
    table = {"Phi-4": ModelPrice(input=0.07, output=0.14)}
    assert price_of(table, "http", "Phi-4") == table["Phi-4"]
    assert price_of(table, "http", "unknown-model") is None  # not named: free
    assert price_of(table, "none", "Phi-4") is None  # no LLM, no call
    with pytest.raises(ConfigError, match=r"llm.prices.Phi-4.input: Input should be greater than or equal"):
        resolve_config("C4", overrides=[("llm.prices", {"Phi-4": {"input": -1.0, "output": 0.1}})])
    with pytest.raises(ConfigError, match=r"llm.prices.Phi-4.output"):
        resolve_config("C4", overrides=[("llm.prices", {"Phi-4": {"input": 1.0}})])
    with pytest.raises(ConfigError, match=r"llm.cost_budget_usd"):
        resolve_config("C4", overrides=[("llm.cost_budget_usd", -0.5)])


def test_an_openai_usage_block_gives_the_cached_tokens() -> None:
    body = {"choices": [{"message": {"content": "{}"}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": 900, "completion_tokens": 50,
                      "prompt_tokens_details": {"cached_tokens": 512}}}  # fmt: skip
    reply = parse_completion(200, json.dumps(body).encode())
    assert (reply.prompt_tokens, reply.completion_tokens, reply.cached_tokens) == (900, 50, 512)  # type: ignore[union-attr]
    del body["usage"]["prompt_tokens_details"]  # type: ignore[attr-defined]
    assert parse_completion(200, json.dumps(body).encode()).cached_tokens is None  # type: ignore[union-attr]


# ---- the money budget -----------------------------------------------------------------------------
def test_the_money_budget_refuses_as_the_token_budget_does() -> None:
    cfg = _cfg(**{"llm.cost_budget_usd": 0.0002})
    assert plan_boundary(cfg, 0, 2, 0.0) == BoundaryPlan("call")
    assert plan_boundary(cfg, 0, 2, 0.000199) == BoundaryPlan("call")
    refused = plan_boundary(cfg, 0, 2, 0.0002)
    spent = "cost budget exhausted: $0.000200 of $0.0002 spent"
    assert refused.refusal == LlmResponse(text=None, error=spent)
    # the token budget is checked first; either one spent refuses
    both = _cfg(**{"llm.cost_budget_usd": 1.0, "llm.token_budget": 10})
    assert plan_boundary(both, 10, 2, 0.0).refusal == LlmResponse(
        text=None, error="token budget exhausted: 10 of 10 tokens spent"
    )
    assert plan_boundary(_cfg(), 0, 2, 10**6) == BoundaryPlan("call")  # no money budget: always call


def _calls(rows: list[Any]) -> list[tuple[Any, ...]]:
    return [(c.robot_id, c.round, c.fallback, c.cost_usd) for c in rows]


EXPECTED = [  # budget 0.0002: round 1 costs 190e-6 < 0.0002 so round 2 calls too; 380e-6 refuses round 3
    ("r1", 1, "none", 0.00014), ("r2", 1, "none", 0.00005), ("r3", 1, "none", 0.0),
    ("r1", 2, "none", 0.00014), ("r2", 2, "none", 0.00005), ("r3", 2, "none", 0.0),
    ("r1", 3, "previous", 0.0), ("r2", 3, "previous", 0.0), ("r3", 3, "previous", 0.0),
]  # fmt: skip


def test_a_spent_money_budget_makes_no_call_in_process() -> None:
    writer = Fixed()
    result = run_experiment(_cfg(**{"llm.cost_budget_usd": 0.0002}), writer, "money")
    assert sorted(writer.calls) == sorted((r, k) for r in ("r1", "r2", "r3") for k in (1, 2))
    assert _calls(result.llm_calls) == EXPECTED
    assert result.cost_nano == 380_000
    assert result.llm_calls[-1].error == "cost budget exhausted: $0.000380 of $0.0002 spent"


def test_the_services_spend_the_money_budget_as_the_in_process_run(tmp_path: Path) -> None:
    """The world sums PolicyReady.cost_usd and sends it in BoundaryStart/RoundEnd; the robots refuse
    on it: the same calls, costs and fallbacks as in process."""
    writer = Fixed()
    cfg = _cfg(**{"llm.cost_budget_usd": 0.0002})
    asyncio.run(run_in_memory(cfg, "money", tmp_path, lambda c, i: ThreadedStub(writer)))
    lines = [json.loads(line) for line in (tmp_path / "llm_calls.jsonl").read_text().splitlines()]
    got = [(d["robot_id"], d["round"], d["fallback"], d["cost_usd"]) for d in lines]
    assert got == EXPECTED
    assert sorted(writer.calls) == sorted((r, k) for r in ("r1", "r2", "r3") for k in (1, 2))


def test_tick_calls_are_priced_too() -> None:
    cfg = resolve_config("C3", overrides=[("rounds", 1), ("max_ticks", 2), ("controller", "llm_tick"),
                                          ("llm.prices", PRICES)])  # fmt: skip
    result = run_experiment(cfg, Fixed(), "ticks")
    ticks = [c for c in result.llm_calls if c.stage == "tick"]
    assert ticks, "llm_tick makes tick calls"
    per_token = {"r1": (1.0, 2.0), "r2": (0.5, 0.5), "r3": (0.0, 0.0)}  # USD per 1M: input, output
    for row in ticks:
        a, b = per_token[row.robot_id]
        tokens_in, tokens_out = row.prompt_tokens or 0, row.completion_tokens or 0
        assert row.cost_usd == round((tokens_in * a + tokens_out * b) / 1e6, 9)
    assert any(row.cost_usd > 0 for row in ticks)


def test_the_report_sums_the_cost_per_robot_and_run() -> None:
    from shared.metrics.report_data import account_llm_calls, llm_accounting

    rows = [{"robot_id": "r1", "cost_usd": 0.1}, {"robot_id": "r1", "cost_usd": 0.2},
            {"robot_id": "r2", "cost_usd": 0.000000001}, {"robot_id": "r2"}]  # fmt: skip
    per_robot = llm_accounting(rows, ["r1", "r2"])
    assert per_robot["r1"].cost_usd == 0.3 and per_robot["r2"].cost_usd == 1e-9  # an older row: 0
    assert account_llm_calls(rows).cost_usd == 0.300000001
