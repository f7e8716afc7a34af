"""Distributed vs in-process, side by side, and the cost of a round boundary.

1. A seeded C4 run (K = 30, T_max = 1000, N = 3) as separate processes over Zenoh against the
   same run in one process: wall times and their ratio (start-up included, and the tick loop
   alone, read from the world's log); with --bare also the bare Zenoh lock-step of the run's own
   messages (bench/lockstep.py, no compute: the physical limit), interleaved rep by rep.
2. A round boundary with stub LLM latency 500 ms and N = 3: the N calls run concurrently across
   robot processes, so a boundary should cost ~one call (sequential would be 1,500 ms).
3. N-scaling with a zero-latency stub (bench/timeline.py): per N, the boundary time (RoundEnd ->
   next round, from the world's log) and its stages, the aggregate and per-robot step rates inside
   rollouts, and the peak RSS per robot process.

    python -m bench.distributed [--rounds 30] [--robots 3,8,24] [--reps 1] [--bare]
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

from bench import lockstep, timeline
from crossllm.launch import free_port, launch_distributed
from shared.config import ExperimentConfig, resolve_config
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
    """The in-process C4 run alone (`make bench`'s second section); returns every rep's wall."""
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


def _timed_distributed(cfg: ExperimentConfig, where: Path, robots_per_process: int = 1) -> float:
    """The wall time of one distributed run, on a router of its own (no other run's traffic)."""
    started = time.perf_counter()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    launch_distributed(cfg, "bench-dist", where, endpoint=endpoint, timeout_s=1800,
                       robots_per_process=robots_per_process)  # fmt: skip
    return time.perf_counter() - started


def compare_c4(
    rounds: int, reps: int = 1, max_ticks: int | None = None, bare: bool = False
) -> dict[str, Any]:
    """The seeded C4 run in-process, distributed and (with `bare`) as the bare Zenoh lock-step of
    its own messages (bench/lockstep.py), interleaved rep by rep; prints the section and returns
    every rep's numbers (lists) plus the trace's shape."""
    cfg = lockstep.c4_config(rounds, max_ticks)
    keys_ = ("inproc_s", "dist_s", "dist_joined_s", "dist_tick_loop_s", "dist_one_process_s")
    out: dict[str, Any] = {k: [] for k in keys_}
    out |= {"bare_s": [], "bare_tick_loop_s": [], "bare_resends": 0, "trace": None, "ticks": 0}
    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "trace.json"
        if bare:
            out["trace"] = lockstep.record_trace(cfg, trace)
        for rep in range(reps):
            started = time.perf_counter()
            result = run_experiment(cfg, StubPolicyWriter(cfg.seed), "bench-dist")
            out["inproc_s"].append(time.perf_counter() - started)
            out["ticks"] = len({(r.round, r.tick) for r in result.ticks})
            where = Path(tmp) / f"dist-{rep}"
            out["dist_s"].append(_timed_distributed(cfg, where))
            tick_loop, joined_run, _ = _world_log_times(where / "logs" / "world.log")
            out["dist_joined_s"].append(joined_run)
            out["dist_tick_loop_s"].append(tick_loop)
            grouped = _timed_distributed(cfg, Path(tmp) / f"grouped-{rep}", len(cfg.robots))
            out["dist_one_process_s"].append(grouped)  # every robot in one process
            if bare:
                got = lockstep.run_bare(trace, [slot.robot_id for slot in cfg.robots])
                out["bare_s"].append(got["wall_s"])
                out["bare_tick_loop_s"].append(got["tick_loop_s"])
                out["bare_resends"] += got["resends"]
    med = {k: statistics.median(v) for k, v in out.items() if isinstance(v, list) and v}
    inproc, dist = med["inproc_s"], med["dist_s"]
    per_tick = 1000 * med["dist_tick_loop_s"] / max(out["ticks"], 1)
    shape = f"K = {rounds}, T_max = {cfg.max_ticks}, N = {len(cfg.robots)}"
    what = "distributed vs in-process vs the bare lock-step" if bare else "distributed vs in-process"
    print(f"\nSeeded C4 run ({shape}), {what}, medians of {reps} interleaved reps:")
    print(f"  in-process wall                  {inproc:7.2f} s")
    print(f"  distributed wall (with start-up) {dist:7.2f} s   ratio {dist / inproc:5.2f}x (target <= 1.5x)")
    joined = med["dist_joined_s"]
    print(f"  distributed, robots joined->done {joined:7.2f} s   ratio {joined / inproc:5.2f}x")
    one = med["dist_one_process_s"]
    print(f"  distributed, robots in 1 process {one:7.2f} s   ratio {one / inproc:5.2f}x")
    loop = med["dist_tick_loop_s"]
    print(f"  distributed tick loops only      {loop:7.2f} s   {per_tick:.2f} ms per global tick")
    if bare:
        b, bl = med["bare_s"], med["bare_tick_loop_s"]
        print(f"  bare lock-step wall (start-up)   {b:7.2f} s   distributed / bare {dist / b:5.2f}x, "
              f"bare / in-process {b / inproc:5.2f}x")  # fmt: skip
        bare_tick = 1000 * bl / max(out["ticks"], 1)
        print(f"  bare lock-step tick loops only   {bl:7.2f} s   {bare_tick:.2f} ms per "
              f"global tick; distributed / bare {loop / bl:5.2f}x "
              f"({out['bare_resends']} re-sent Steps)")  # fmt: skip
        shape_ = out["trace"]
        print(f"  (bare: {shape_['messages_per_direction']} Steps + as many ActionMsgs per run, recorded "
              f"from the run over the in-memory bus, {shape_['in_memory_wall_s']:.2f} s)")  # fmt: skip
    return out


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
@click.option("--reps", type=int, default=1, show_default=True, help="Interleaved reps of the C4 comparison.")
@click.option("--bare", is_flag=True, help="And the bare lock-step (bench/lockstep.py).")
def main(rounds: int, robots: str, reps: int, bare: bool) -> None:
    """C4 in-process vs distributed, a round boundary at stub latency, N-scaling."""
    compare_c4(rounds, reps, bare=bare)
    boundary_latency()
    if robots:
        scaling([int(n) for n in robots.split(",")])


if __name__ == "__main__":
    main()
