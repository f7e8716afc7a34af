"""`make bench`: every benchmark side by side in one run, then one table of medians and ratios.

1. the learner step, ours vs the torch reference vs Stable-Baselines3 (bench/learner.py);
2. the wall time of one full in-process C4 run (K = 30, T_max = 1000, N = 3, stub LLM);
3. that run in-process, distributed over Zenoh and as the bare Zenoh lock-step of its own messages
   (no compute: the physical limit, bench/lockstep.py), interleaved; a round boundary at 500 ms
   stub latency; N-scaling (N = 3, 8, 24, 48, and N = 24, 48 with 4 robots per process)
   (bench/distributed.py);
4. the per-tick bus overhead (p50 / p90 of a Step -> ActionMsg round trip);
5. the secure profile's cost: that round trip and a small distributed C4 run, TCP vs mTLS (bench/tls.py);
6. what durability costs: a checkpoint save and a C4 round, fsync on vs off (bench/durability.py);
7. the run key's cost: sign + verify per message, that round trip signing on vs off (bench/signing.py);
7b. the recorder's cost: a distributed C4 run without and with --record (bench/recording.py);
8. the table (bench/table.py): printed as Markdown and written to runs/bench/latest.md + latest.json.

    python -m bench [--quick] [--out runs/bench]     # --quick: fewer reps, K = 10, N = 3, 8
"""

from __future__ import annotations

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
def main(quick: bool, out: Path) -> None:
    """Every benchmark side by side in one run, then one table of medians and ratios."""
    results = table.collect(table.QUICK if quick else table.FULL)
    md, js = table.write(results, out)
    print("\n" + table.render(results))
    print(f"(written to {md} and {js})")


if __name__ == "__main__":
    main()
