"""The README's results tables (ours, the paper's Tables II-IV and the difference), from a run's
summary.json, and the two orderings by median.

Our numbers come from `summary.json` of a `crossllm run --config all` directory, the paper's from
`shared.metrics.tables.PAPER_RESULTS`, and both are rounded by that module's `fmt_number` (half-up,
as the paper prints). docs/index.md includes the same block with `pymdownx.snippets`, so there is
one copy.

`python -m tests.contract.results RUN_DIR` writes the tables between the markers in README.md;
`tests/integration/test_readme_results.py` runs the seed-0 run (`COMMAND`) and fails when the README
differs from what this would write.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from shared.metrics.paper_compare import order_text
from shared.metrics.tables import PAPER_RESULTS, fmt_difference, fmt_number, fmt_tick_median
from tests.helpers import REPO

PAGE = Path("README.md")
START, END = "<!-- --8<-- [start:results] -->", "<!-- --8<-- [end:results] -->"
CONFIGS = ("C1", "C2", "C3", "C4")
ROBOT_MODELS = ("Llama-3.3-70B", "Phi-4", "Llama-3.1-70B")  # the paper's, robot i <-> model i
COMMAND = ("run", "--config", "all", "--rounds", "30", "--max-ticks", "1000", "--seed", "0", "--in-process")
REGENERATE = "python -m tests.contract.results RUN_DIR"

Summary = Mapping[str, Any]


def _num(value: Any, digits: int) -> str:
    return fmt_number(value, digits).replace("-", "−")  # a typographic minus, as the paper prints


def _median(value: Any) -> str:
    return fmt_tick_median(value).replace("-", "−")


def _iqr(s: Summary) -> str:
    iqr = s.get("iqr") or (None, None)
    return f"{_num(iqr[0], 1)}–{_num(iqr[1], 1)}"


def _delta(ours: Any, paper: Any, digits: int) -> str:
    """ours - paper, signed, without the report's % (the README stays short)."""
    return fmt_difference(ours, paper, digits, kind="absolute").replace("-", "−")


# (label, cell, the value its Δ compares or None, Δ digits)
TABLE_II = (
    ("successes of 90", lambda s: str(s.get("successes", "–")), lambda s: s.get("successes"), 0),
    ("median", lambda s: _num(s.get("median"), 1), lambda s: s.get("median"), 1),
    ("IQR (P25–P75)", _iqr, None, 0),
    ("mean", lambda s: _num(s.get("mean"), 1), lambda s: s.get("mean"), 1),
    ("P90", lambda s: _num(s.get("p90"), 1), lambda s: s.get("p90"), 1),
    ("early (rounds 1–5)", lambda s: _median(s.get("early_median")), lambda s: s.get("early_median"), 1),
    ("late (rounds 26–30)", lambda s: _median(s.get("late_median")), lambda s: s.get("late_median"), 1),
    ("I_c %", lambda s: _num(s.get("improvement_pct"), 1), lambda s: s.get("improvement_pct"), 1),
)
TABLE_III = (
    ("LBSE ↑", lambda s: _num(s.get("lbse"), 3), lambda s: s.get("lbse"), 3),
    ("WDC_0.10 ↓", lambda s: _num(s.get("wdc_10"), 1), lambda s: s.get("wdc_10"), 1),
)


def _metric_table(ours: Mapping[str, Summary], rows: Any) -> list[str]:
    lines = [
        "| metric | " + " | ".join(f"{c} ours / paper / Δ" for c in CONFIGS) + " |",
        "|---|" + "---:|" * len(CONFIGS),
    ]
    for label, cell, value, digits in rows:
        cells = []
        for c in CONFIGS:
            text = f"{cell(ours[c])} / {cell(PAPER_RESULTS[c])}"
            if value is not None:
                text += f" / {_delta(value(ours[c]), value(PAPER_RESULTS[c]), digits)}"
            cells.append(text)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def _per_robot_table(ours: Mapping[str, Summary]) -> list[str]:
    n = len(ROBOT_MODELS)
    lines = [
        "| config | " + " | ".join(f"r{i + 1} ours / paper / Δ" for i in range(n)) + " |",
        "|---|" + "---:|" * n,
    ]
    for c in CONFIGS:
        mine = list((ours[c].get("per_robot_median") or {}).values())
        theirs = list(PAPER_RESULTS[c]["per_robot_median"].values())
        cells = []
        for i in range(n):
            value = mine[i] if i < len(mine) else None
            cells.append(f"{_num(value, 1)} / {_num(theirs[i], 1)} / {_delta(value, theirs[i], 1)}")
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return lines


def tables(summary: Mapping[str, Any]) -> str:
    """The block between the markers, from a `--config all` summary.json document."""
    ours = summary["configurations"]
    models = ", ".join(f"r{i + 1} {m}" for i, m in enumerate(ROBOT_MODELS))
    lines = [
        "Table II, overall performance (completion ticks of successful rounds):",
        "",
        *_metric_table(ours, TABLE_II),
        "",
        "Table III, efficiency and slow tail:",
        "",
        *_metric_table(ours, TABLE_III),
        "",
        f"Table IV, median completion ticks per robot ({models}):",
        "",
        *_per_robot_table(ours),
        "",
        "By median completion ticks (fewer is better) this run orders "
        + order_text({c: ours[c]["median"] for c in CONFIGS if ours[c].get("median") is not None}, True)
        + "; the paper "
        + order_text({c: PAPER_RESULTS[c]["median"] for c in CONFIGS}, True)
        + ".",
    ]
    return "\n".join(lines) + "\n"


def tables_of(run_dir: Path) -> str:
    return tables(json.loads((run_dir / "summary.json").read_text(encoding="utf-8")))


def current(page: str) -> str:
    """What is between the markers now (a marker missing is an error)."""
    i, j = page.find(START), page.find(END)
    if i < 0 or j < i:
        raise ValueError(f"{PAGE} lacks {START} ... {END}")
    return page[i + len(START) + 1 : j]


def with_tables(page: str, body: str) -> str:
    current(page)
    i, j = page.find(START), page.find(END)
    return page[: i + len(START)] + "\n" + body + page[j:]


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(f"usage: {REGENERATE}", file=sys.stderr)
        return 2
    path = REPO / PAGE
    page = path.read_text(encoding="utf-8")
    new = with_tables(page, tables_of(Path(argv[0])))
    if new != page:
        path.write_text(new, encoding="utf-8")
        print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
