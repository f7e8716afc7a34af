"""`make bench`: every benchmark side by side in one run, then one table of medians and ratios.

1. the learner step, ours vs the torch reference vs Stable-Baselines3 (bench/learner.py);
2. the wall time of one full in-process C4 run (K = 30, T_max = 1000, N = 3, stub LLM);
3. the fair benchmark (bench/fair.py): that run as whole commands from fresh processes, in-process,
   distributed (services forked, spawned, all robots in one process) and the bare lock-step floors,
   interleaved, its start-up / tick loops / boundaries / shutdown apart, robot PSS at N = 3 and 24;
   a round boundary at 500 ms stub latency; N-scaling (N = 3, 8, 24, 48, and N = 24, 48 with 4
   robots per process) (bench/distributed.py);
4. the per-tick bus overhead (p50 / p90 of a Step -> ActionMsg round trip);
5. the secure profile's cost: that round trip and a small distributed C4 run, TCP vs mTLS (bench/tls.py);
6. what durability costs: a checkpoint save and a C4 round, fsync on vs off (bench/durability.py);
7. the run key's cost: sign + verify per message, that round trip signing on vs off (bench/signing.py);
7b. the recorder's cost: a distributed C4 run without and with --record (bench/recording.py);
8. the table (bench/table.py): printed as Markdown and written to runs/bench/latest.md + latest.json.

    python -m bench [--quick] [--out runs/bench]     # --quick: fewer reps, K = 10, N = 3, 8
    python -m bench --docs docs/benchmarks.md        # and the table into the docs page
    python -m bench --docs docs/benchmarks.md --readme README.md   # and the short one into the README
    python -m bench --from-json runs/bench/latest.json --docs docs/benchmarks.md   # re-render only
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from bench import table
from bench.distributed import c4_wall_time

__all__ = ["c4_wall_time", "main"]


@click.command()
@click.option("--quick", is_flag=True, help="A smoke run: fewer reps, K = 10, N = 3, 8.")
@click.option(
    "--out", type=click.Path(path_type=Path), default=Path("runs/bench"), show_default=True,
    help="Where latest.md/.json go.",
)  # fmt: skip
@click.option(
    "--docs", "docs_page", type=click.Path(path_type=Path, dir_okay=False), default=None,
    help="Also put the table into this page, between its bench-table markers (docs/benchmarks.md).",
)  # fmt: skip
@click.option(
    "--readme", "readme", type=click.Path(path_type=Path, dir_okay=False), default=None,
    help="Also put the short table into this page, between its bench-readme markers (README.md).",
)  # fmt: skip
@click.option(
    "--from-json", "from_json", type=click.Path(path_type=Path, dir_okay=False, exists=True), default=None,
    help="Render the table of an earlier run's latest.json instead of measuring.",
)  # fmt: skip
def main(quick: bool, out: Path, docs_page: Path | None, readme: Path | None, from_json: Path | None) -> None:
    """Every benchmark side by side in one run, then one table of medians and ratios."""
    if from_json is not None:
        results = json.loads(from_json.read_text(encoding="utf-8"))
    else:
        results = table.collect(table.QUICK if quick else table.FULL)
        md, js = table.write(results, out)
        print(f"(written to {md} and {js})")
    print("\n" + table.render(results))
    if docs_page is not None:
        _splice_into(docs_page, table.render(results), table.TABLE_START, table.TABLE_END)
        print(f"(and into {docs_page})")
    if readme is not None:
        _splice_into(readme, table.render_readme(results), table.README_START, table.README_END)
        print(f"(and the short table into {readme})")


def _splice_into(page: Path, text: str, start: str, end: str) -> None:
    """`page` rewritten with `text` between its `start` and `end` markers (table.splice)."""
    spliced = table.splice(page.read_text(encoding="utf-8"), text, str(page), start, end)
    page.write_text(spliced, encoding="utf-8")


if __name__ == "__main__":
    main()
