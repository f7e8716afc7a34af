"""Distributed vs in-process, side by side, and the cost of a round boundary.

1. A seeded C4 run (K = 30, T_max = 1000, N = 3) in-process and distributed: bench/fair.py, every
   variant a whole command from a fresh process (an in-process run timed inside an interpreter
   that already imported everything is not comparable with a distributed command).
2. A round boundary with stub LLM latency 500 ms and N = 3: the N calls run concurrently across
   robot processes, so a boundary should cost ~one call (sequential would be 1,500 ms).
3. N-scaling with a zero-latency stub (bench/timeline.py): per N, the boundary time (RoundEnd ->
   next round, from the world's log) and its stages, the aggregate and per-robot step rates inside
   rollouts, and the peak RSS per robot process.

    python -m bench.distributed [--rounds 30] [--robots 3,8,24] [--reps 3]
"""

from __future__ import annotations

import re
import statistics
import tempfile
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import click

from bench import fair, lockstep, timeline
from crossllm.launch import free_port, launch_distributed
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter

_STAMP = "%Y-%m-%d %H:%M:%S,%f"


def _world_log_times(log: Path) -> tuple[float, float, list[float]]:
    """(tick-loop seconds, claim-to-done seconds, boundary ms) from a world log."""
    lines = log.read_text().splitlines()

    def at(line: str) -> datetime:
        return datetime.strptime(line[:23], _STAMP)

    starts: dict[int, datetime] = {}
    rollout = 0.0
    boundaries = []
    for line in lines:
        if match := re.search(r"round (\d+) starts", line):
            starts[int(match.group(1))] = at(line)
        elif match := re.search(r"round (\d+) rollout done", line):
            rollout += (at(line) - starts[int(match.group(1))]).total_seconds()
        elif match := re.search(r"took ([\d.]+) ms", line):
            boundaries.append(float(match.group(1)))
    claims = [at(line) for line in lines if "claimed" in line]
    return rollout, (at(lines[-1]) - claims[0]).total_seconds(), boundaries


def c4_wall_time(reps: int = 3, rounds: int = 30, max_ticks: int | None = None) -> list[float]:
    """The in-process C4 run alone, inside this (already imported) interpreter: the run's own
    cost (`make bench`'s second section); returns every rep's wall."""
    cfg = lockstep.c4_config(rounds, max_ticks)
    times = []
    steps = 0
    for _ in range(reps):
        started = time.perf_counter()
        result = run_experiment(cfg, StubPolicyWriter(seed=cfg.seed), "bench")
        times.append(time.perf_counter() - started)
        steps = len(result.ticks)
    median = statistics.median(times)
    shape = f"K = {cfg.rounds}, T_max = {cfg.max_ticks}, N = {len(cfg.robots)}"
    print(f"\nFull in-process C4 run ({shape}, stub LLM):")
    print(
        f"  wall time median {median:.2f} s over {reps} runs ({min(times):.2f}-{max(times):.2f} s), "
        f"{steps} robot steps, {steps / median:,.0f} steps/s"
    )
    return times


def boundary_latency(latency_ms: float = 500.0, rounds: int = 4) -> dict[str, Any]:
    cfg = resolve_config("C3", overrides=[("rounds", rounds), ("llm.stub_latency_ms", latency_ms)])
    with tempfile.TemporaryDirectory() as tmp:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        launch_distributed(cfg, "bench-boundary", Path(tmp), endpoint=endpoint, timeout_s=600)
        _, _, boundaries = _world_log_times(Path(tmp) / "logs" / "world.log")
    median = statistics.median(boundaries)
    spread = f"min {min(boundaries):.0f}, max {max(boundaries):.0f}"
    print(f"\nRound boundary, stub latency {latency_ms:.0f} ms, N = 3 (round end -> next policies in):")
    print(f"  median {median:.0f} ms over {len(boundaries)} boundaries ({spread});")
    print(f"  target <= 550 ms; sequential calls would take {3 * latency_ms:.0f} ms")
    return {"latency_ms": latency_ms, "boundary_ms": boundaries}


def scaling(
    robots: list[int], rounds: int = 4, timeout_s: float = 1800, grouped: Sequence[tuple[int, int]] = ()
) -> list[dict[str, Any]]:
    """N-scaling: one robot per process for each N of `robots`, then each (N, K) of `grouped` with
    K robots per process. RSS: the robot processes' peak VmHWM, summed, and that sum over N."""
    print(f"\nN-scaling, zero-latency stub, {rounds} rounds (boundary = RoundEnd -> next round, medians):")
    head = f"  {'N':>3} {'K':>3} {'boundary ms':>12} {'policies in':>12} {'committed':>10}"
    print(f"{head} {'agg steps/s':>12} {'per robot':>10} {'RSS MiB/robot':>14} {'RSS MiB all':>12}")
    rows: list[dict[str, Any]] = []
    for n, k in [*((n, 1) for n in robots), *grouped]:
        try:
            r = timeline.run(n, rounds, timeout_s, per_process=k)
        except Exception as exc:  # e.g. N = 48 out of memory or time on this machine: the others stand
            print(f"  {n:>3} {k:>3} failed: {type(exc).__name__}: {str(exc)[:300]}")
            rows.append({"n": n, "per_process": k, "error": f"{type(exc).__name__}: {str(exc)[:300]}"})
            continue
        marks: list[dict[str, float]] = r["stages"]  # type: ignore[assignment]
        bounds: list[float] = r["boundary_ms"]  # type: ignore[assignment]
        rss: list[float] = r["rss_mib"]  # type: ignore[assignment]
        rate = float(r["steps_per_s"])  # type: ignore[arg-type]
        policies = statistics.median(b["last policy"] for b in marks) if marks else float("nan")
        committed = statistics.median(b["committed"] for b in marks) if marks else float("nan")
        boundary = statistics.median(bounds) if bounds else float("nan")
        total = sum(rss) if rss else float("nan")
        print(
            f"  {n:>3} {k:>3} {boundary:12.0f} {policies:12.0f} {committed:10.0f} {rate:12.0f}"
            f" {rate / n:10.1f} {total / n:14.0f} {total:12.0f}"
        )
        rows.append({"n": n, "per_process": k, "boundary_ms": boundary, "boundaries": bounds,
                     "policies_in_ms": policies, "committed_ms": committed, "agg_steps_per_s": rate,
                     "per_robot_steps_per_s": rate / n, "rss_mib_per_robot": total / n,
                     "rss_mib_total": total, "robot_processes": len(rss),
                     "wall_s": float(r["wall_s"])})  # type: ignore[arg-type]  # fmt: skip
    return rows


@click.command()
@click.option("--rounds", type=int, default=30, show_default=True)
@click.option("--robots", default="3,8,24", show_default=True, help="N of the scaling table ('': none).")
@click.option("--reps", type=int, default=3, show_default=True, help="Interleaved reps of the C4 comparison.")
def main(rounds: int, robots: str, reps: int) -> None:
    """C4 in-process vs distributed, a round boundary at stub latency, N-scaling."""
    fair.compare(rounds, reps)
    boundary_latency()
    if robots:
        scaling([int(n) for n in robots.split(",")])


if __name__ == "__main__":
    main()
