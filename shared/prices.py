"""What an LLM call costs in money (issue #23 item 4): a price table per model, USD per million
tokens for input, cached input and output, and the arithmetic on one call's token counts.

Users of LLM-in-the-loop RL ask what a run costs before how many tokens it spent; the tokens are
already counted per call (prompt, completion and, where the server says so, cached prompt
tokens), so a call's cost is a pure function of those counts and its model's price. A model the
table does not name costs 0: the stub and the local model are free, and the default table is
empty. Costs are kept as whole nano-dollars wherever they are summed (`nano_usd`), so a budget
reads the same sum whatever order the calls' costs arrive in (the world adds them as the robots
report; the in-process runner in slot order).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

NANO = 1_000_000_000
"""Nano-dollars per dollar: the unit in which costs are summed."""


class ModelPrice(BaseModel):
    """One model's price, USD per million tokens (a provider's list price; check its page)."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)

    input: float = Field(ge=0.0)
    """USD per 1M prompt tokens that were not served from the provider's prompt cache."""
    cached_input: float | None = Field(default=None, ge=0.0)
    """USD per 1M prompt tokens served from the prompt cache; None = the input price."""
    output: float = Field(ge=0.0)
    """USD per 1M completion tokens."""

    def cost_usd(self, prompt: int | None, completion: int | None, cached: int | None = None) -> float:
        """The call's cost: cached prompt tokens at the cached price, the rest of the prompt at
        the input price, the completion at the output price; a count the server did not report
        is 0. Rounded to the nano-dollar, the unit costs are summed in."""
        n_prompt = prompt or 0
        n_cached = min(cached or 0, n_prompt)
        cached_price = self.input if self.cached_input is None else self.cached_input
        output = (completion or 0) * self.output
        usd = ((n_prompt - n_cached) * self.input + n_cached * cached_price + output) / 1e6
        return nano_usd(usd) / NANO


def nano_usd(usd: float) -> int:
    """`usd` as whole nano-dollars (the exact, order-free unit of a sum of costs)."""
    return round(usd * NANO)


def price_of(prices: dict[str, ModelPrice], backend: str, model: str) -> ModelPrice | None:
    """The price a call of `model` is charged at: None (free) for a model the table does not
    name, and for every call without an LLM (backend `none`)."""
    if backend == "none":
        return None
    return prices.get(model)


EXAMPLE_PRICES_DATE = "2026-12-25"
"""When the example prices below were written down (see docs/llms.md: they are examples, not
quotes; a provider's page has the current price)."""
