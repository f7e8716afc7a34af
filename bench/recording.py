"""What `crossllm run --record` costs (issue #24): a seeded C4 run distributed with and without
the recorder, in alternating runs (off, on, off, on, ...) so that the machine's load drifts over
both alike; medians of the walls and of the world's tick loop, and the recording's size.

    python -m bench.recording [--runs 3] [--rounds 3]     # about a minute per pair here
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import click

from bench.distributed import _world_log_times
from crossllm.launch import launch_distributed
from shared.config import resolve_config


def compare_runs(runs: int, rounds: int) -> dict[str, list[float]]:
    """Wall seconds, world tick loop (ms per global tick) and recording bytes/messages per run."""
    cfg = resolve_config("C4", overrides=[("rounds", rounds), ("seed", 3)])
    out: dict[str, list[float]] = {
        "off": [],
        "on": [],
        "off tick": [],
        "on tick": [],
        "bytes": [],
        "messages": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(runs):
            for name, record in (("off", False), ("on", True)):
                where = Path(tmp) / f"{name}-{rep}"
                started = time.perf_counter()
                launch_distributed(cfg, f"bench-rec-{name}", where, timeout_s=900, record=record)
                out[name].append(time.perf_counter() - started)
                ticks = len((where / "ticks.csv").read_text().splitlines()) - 1  # a row per robot and tick
                ticks //= len(cfg.robots)
                tick_loop, _, _ = _world_log_times(where / "logs" / "world.log")
                out[f"{name} tick"].append(1000 * tick_loop / max(ticks, 1))
                if record:
                    out["bytes"].append((where / "recording.mcap").stat().st_size)
                    out["messages"].append(float(_recorded(where / "recording.mcap")))
    return out


def _recorded(path: Path) -> int:
    from services.recording import read_recording

    return len(read_recording(path).entries)


def recording_cost(runs: int = 3, rounds: int = 3) -> dict[str, Any]:
    """Prints the section; returns the medians (walls in s, ticks in ms, size in bytes)."""
    started = time.perf_counter()
    med = {k: statistics.median(v) for k, v in compare_runs(runs, rounds).items()}
    print(f"\nRecording cost: seeded C4 run (K = {rounds}, N = 3), medians of {runs} alternating runs:")
    print(f"  {'':<44} {'off':>9} {'--record':>9} {'ratio':>8}")
    a, b = med["off"], med["on"]
    print(f"  {'distributed wall (s)':<44} {a:9.2f} {b:9.2f} {b / a:7.2f}x")
    a, b = med["off tick"], med["on tick"]
    print(f"  {'world tick loop per global tick (ms)':<44} {a:9.3f} {b:9.3f} {b / a:7.2f}x")
    print(f"  recording.mcap: {med['bytes'] / 1e6:.2f} MB, {med['messages']:.0f} messages "
          f"(bench took {time.perf_counter() - started:.0f} s)")  # fmt: skip
    return {**med, "runs": runs, "rounds": rounds}


@click.command()
@click.option("--runs", type=int, default=3, show_default=True, help="Alternating pairs of C4 runs.")
@click.option("--rounds", type=int, default=3, show_default=True, help="K of the C4 run.")
def main(runs: int, rounds: int) -> None:
    """The recorder's cost: a distributed C4 run without and with --record."""
    recording_cost(runs, rounds)


if __name__ == "__main__":
    main()
