"""Our results against the paper's, in words (issue #23 item 7): which configuration is best, where
the ordering matches the paper's and where not, and, with a campaign, whether it resolves each
difference. Pure: the report and the campaign report write the paragraph this returns.

[decision] The orderings compared are the paper's headline ones: median completion ticks of the
successful rounds (Table II, fewer is better; the paper's C4 42 < C2 56 < C3 57 < C1 69) and the
success rate (more is better). A pair of configurations "agrees" when both orderings put them the
same way round; a tie (equal values) agrees with nothing. With a campaign the order is that of the
across-seed means, and each pair comes with P(X better than Y) [95 % CI] from the statistics
block: resolved when the CI excludes 1/2.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping
from typing import Any

from shared.metrics.tables import PAPER_RESULTS, fmt_number

Improvement = Callable[[str, str], Mapping[str, Any] | None]
"""(x, y) -> {"value": P(x better than y), "ci": [low, high]} or None."""

EASY_SUCCESS_RATE = 0.95


def _order(values: Mapping[str, float], lower_is_better: bool) -> list[str]:
    return sorted(values, key=lambda c: (values[c] if lower_is_better else -values[c], c))


def order_text(values: Mapping[str, float], lower_is_better: bool, digits: int = 1) -> str:
    """`C3 (24.0) < C2 (47.0) < C4 (52.0)`: best first, `=` between equal values."""
    order = _order(values, lower_is_better)
    parts = [f"{order[0]} ({fmt_number(values[order[0]], digits)})"]
    for prev, cur in itertools.pairwise(order):
        sign = "=" if values[cur] == values[prev] else ("<" if lower_is_better else ">")
        parts.append(f"{sign} {cur} ({fmt_number(values[cur], digits)})")
    return " ".join(parts)


def pair_agreement(
    ours: Mapping[str, float], paper: Mapping[str, float], lower_is_better: bool
) -> list[tuple[str, str, bool]]:
    """(better per the paper, worse per the paper, whether ours puts them the same way) for every
    pair both have and the paper does not tie; best-first in the paper's order."""
    common = [c for c in _order(paper, lower_is_better) if c in ours]
    out = []
    for i, x in enumerate(common):
        for y in common[i + 1 :]:
            if paper[x] == paper[y]:
                continue
            agrees = ours[x] < ours[y] if lower_is_better else ours[x] > ours[y]
            out.append((x, y, agrees))
    return out


def _p_text(entry: Mapping[str, Any] | None, x: str, y: str, what: str) -> str:
    if entry is None:
        return ""
    low, high = entry["ci"]
    resolved = low > 0.5 or high < 0.5
    return f"P({x} {what} than {y}) = {entry['value']:.2f} [{low:.2f}, {high:.2f}]" + (
        " (resolved)" if resolved else " (not resolved: the CI spans 1/2)"
    )


def comparison_paragraph(
    medians: Mapping[str, float | None],
    success_rates: Mapping[str, float | None],
    improvement: Improvement | None = None,
    source: str = "this run",
    improvement_basis: str = "",
) -> list[str]:
    """Sentences comparing `medians` (successful completion ticks) and `success_rates` per
    configuration with the paper's; [] when no configuration is one of the paper's.
    `improvement_basis` says what the probabilities of improvement were computed on."""
    ours = {c: float(v) for c, v in medians.items() if v is not None and c in PAPER_RESULTS}
    if not ours:
        return []
    paper = {c: float(PAPER_RESULTS[c]["median"]) for c in ours}
    lines = [
        f"By median completion ticks of the successful rounds (fewer is better), {source} orders "
        f"{order_text(ours, True)}; the paper orders {order_text(paper, True)}."
    ]
    best_ours, best_paper = _order(ours, True)[0], _order(paper, True)[0]
    lines.append(
        f"Both find {best_ours} fastest."
        if best_ours == best_paper
        else f"The fastest differs: {best_ours} here, {best_paper} in the paper."
    )
    pairs = pair_agreement(ours, paper, True)
    if pairs:
        agree = [f"{x} < {y}" for x, y, ok in pairs if ok]
        differ = [f"{x} < {y}" for x, y, ok in pairs if not ok]
        text = f"Of the paper's {len(pairs)} pairwise ordering{'s' if len(pairs) != 1 else ''}, "
        text += f"{len(agree)} hold{'s' if len(agree) == 1 else ''} here"
        text += f" ({', '.join(agree)})" if agree else ""
        text += f"; reversed or tied here: {', '.join(differ)}." if differ else "."
        lines.append(text)
        if improvement is not None:
            notes = [_p_text(improvement(x, y), x, y, "faster") for x, y, _ in pairs]
            notes = [n for n in notes if n]
            if notes:
                basis = f" on {improvement_basis}" if improvement_basis else ""
                lines.append(f"The campaign's probability of improvement (per-robot median tick cost{basis}, "
                             "timeouts as T_max): " + "; ".join(notes) + ".")  # fmt: skip
    rates = {c: float(v) for c, v in success_rates.items() if v is not None and c in PAPER_RESULTS}
    if rates:
        paper_rates = {c: float(PAPER_RESULTS[c]["success_rate"]) for c in rates}
        lines.append(
            f"Success rate: {order_text({c: 100 * v for c, v in rates.items()}, False)} % here, "
            f"{order_text({c: 100 * v for c, v in paper_rates.items()}, False)} % in the paper."
        )
        if min(rates.values()) >= EASY_SUCCESS_RATE:
            lines.append(
                "Every configuration succeeds almost always: the open task is easy (no action turns a robot "
                "away from the goal, and an untrained network already reaches it in its first round), so the "
                "comparison rests on completion ticks; obstacles make it harder (docs: Configurations, how "
                "hard is the task)."
            )
    return lines


def medians_of(summaries: Mapping[str, Mapping[str, Any]]) -> dict[str, float | None]:
    return {c: s.get("median") for c, s in summaries.items()}


def success_rates_of(summaries: Mapping[str, Mapping[str, Any]]) -> dict[str, float | None]:
    return {c: s.get("success_rate") for c, s in summaries.items()}
