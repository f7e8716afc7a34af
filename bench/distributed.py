"""Distributed vs in-process, side by side, and the cost of a round boundary.

1. A seeded C4 run (K = 30, T_max = 1000, N = 3) as separate processes over Zenoh against the
   same run in one process: wall times and their ratio (start-up included, and the tick loop
   alone, read from the world's log).
2. A round boundary with stub LLM latency 500 ms and N = 3: the N calls run concurrently across
   robot processes, so a boundary should cost ~one call (sequential would be 1,500 ms).
3. N-scaling with a zero-latency stub (bench/timeline.py): per N, the boundary time (RoundEnd ->
   next round, from the world's log) and its stages, the aggregate and per-robot step rates inside
   rollouts, and the peak RSS per robot process.

    python -m bench.distributed [--rounds 30] [--robots 3,8,24]
"""

from __future__ import annotations

import argparse
import re
import statistics
import tempfile
import time
from datetime import datetime
from pathlib import Path

from bench import timeline
from crossllm.launcher import free_port, launch_distributed
from crossllm.shared.config import resolve_config
from crossllm.shared.experiment import run_experiment
from crossllm.shared.llm.writers import StubPolicyWriter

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


def compare_c4(rounds: int) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", rounds)])
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        endpoint = f"tcp/127.0.0.1:{free_port()}"  # a router of its own: no other run's traffic
        launch_distributed(cfg, "bench-dist", Path(tmp) / "dist", endpoint=endpoint, timeout_s=1800)
        dist_wall = time.perf_counter() - started
        tick_loop, joined_run, _ = _world_log_times(Path(tmp) / "dist" / "logs" / "world.log")
    started = time.perf_counter()
    result = run_experiment(cfg, StubPolicyWriter(cfg.seed), "bench-dist")
    inproc_wall = time.perf_counter() - started
    ticks = len({(r["round"], r["tick"]) for r in result.ticks})
    ratio, joined_ratio = dist_wall / inproc_wall, joined_run / inproc_wall
    per_tick = 1000 * tick_loop / max(ticks, 1)
    print(f"\nSeeded C4 run (K = {rounds}, T_max = 1000, N = 3), distributed vs in-process:")
    print(f"  in-process wall                  {inproc_wall:7.2f} s")
    print(f"  distributed wall (with start-up) {dist_wall:7.2f} s   ratio {ratio:5.2f}x (target <= 1.5x)")
    print(f"  distributed, robots joined->done {joined_run:7.2f} s   ratio {joined_ratio:5.2f}x")
    print(f"  distributed tick loops only      {tick_loop:7.2f} s   {per_tick:.2f} ms per global tick")


def boundary_latency(latency_ms: float = 500.0, rounds: int = 4) -> None:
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


def scaling(robots: list[int], rounds: int = 4) -> None:
    print(f"\nN-scaling, zero-latency stub, {rounds} rounds (boundary = RoundEnd -> next round, medians):")
    head = f"  {'N':>3} {'boundary ms':>12} {'policies in':>12} {'committed':>10} {'agg steps/s':>12}"
    print(f"{head} {'per robot':>10} {'RSS MiB/robot':>14}")
    for n in robots:
        r = timeline.run(n, rounds)
        marks: list[dict[str, float]] = r["stages"]  # type: ignore[assignment]
        bounds: list[float] = r["boundary_ms"]  # type: ignore[assignment]
        rss: list[float] = r["rss_mib"]  # type: ignore[assignment]
        rate = float(r["steps_per_s"])  # type: ignore[arg-type]
        policies = statistics.median(b["last policy"] for b in marks) if marks else float("nan")
        committed = statistics.median(b["committed"] for b in marks) if marks else float("nan")
        boundary = statistics.median(bounds) if bounds else float("nan")
        peak = max(rss, default=float("nan"))
        print(
            f"  {n:>3} {boundary:12.0f} {policies:12.0f} {committed:10.0f} {rate:12.0f} {rate / n:10.1f}"
            f" {peak:14.0f}"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--robots", default="3,8,24", help="N values of the scaling table ('' = none)")
    args = parser.parse_args(argv)
    compare_c4(args.rounds)
    boundary_latency()
    if args.robots:
        scaling([int(n) for n in args.robots.split(",")])


if __name__ == "__main__":
    main()
