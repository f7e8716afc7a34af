"""Before/after, side by side in one run: the same measurement from two source trees, alternated.

`--before DIR` is a checkout of the old code (e.g. `git worktree add /tmp/wt HEAD`); each
measurement runs in a fresh interpreter with that tree first on PYTHONPATH, so every service
process it starts runs that tree's code too (the C4 script imports either layout, before and after
issue #20's top-level packages; the scaling table runs each tree's own bench/timeline.py).

    python -m bench.compare --before /tmp/wt [--reps 2] [--robots 3,8,24]
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

import click

HERE = Path(__file__).resolve().parent
C4 = """
import json, resource, sys, time, tempfile
from pathlib import Path
try:  # the layout since issue #20; a --before tree may predate it
    from crossllm.launch import free_port, launch_distributed
    from shared.config import resolve_config
    from shared.experiment import run_experiment
    from shared.llm.writers import StubPolicyWriter
except ImportError:
    from crossllm.launcher import free_port, launch_distributed
    from crossllm.shared.config import resolve_config
    from crossllm.shared.experiment import run_experiment
    from crossllm.shared.llm.writers import StubPolicyWriter
cfg = resolve_config("C4", overrides=[("rounds", int(sys.argv[1]))])
def cpu(who):
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime
with tempfile.TemporaryDirectory() as tmp:
    t, c0, k0 = time.perf_counter(), cpu(resource.RUSAGE_SELF), cpu(resource.RUSAGE_CHILDREN)
    launch_distributed(cfg, "bench-dist", Path(tmp), endpoint=f"tcp/127.0.0.1:{free_port()}", timeout_s=1800)
    dist = time.perf_counter() - t
    dist_cpu = cpu(resource.RUSAGE_SELF) - c0 + cpu(resource.RUSAGE_CHILDREN) - k0
t, c0 = time.perf_counter(), cpu(resource.RUSAGE_SELF)
run_experiment(cfg, StubPolicyWriter(cfg.seed), "bench-dist")
inproc, inproc_cpu = time.perf_counter() - t, cpu(resource.RUSAGE_SELF) - c0
print(json.dumps({"dist_s": dist, "inproc_s": inproc, "dist_cpu_s": dist_cpu, "inproc_cpu_s": inproc_cpu}))
"""


def _run(tree: Path, argv: list[str]) -> dict[str, object]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    # cwd = the tree: `python -m` puts the working directory before PYTHONPATH, in every child
    out = subprocess.run(
        [sys.executable, *argv], env=env, cwd=tree, capture_output=True, text=True, timeout=3600
    )
    if out.returncode:
        raise RuntimeError(f"{argv[:2]} on {tree} failed:\n{out.stderr[-2000:]}")
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def _print_c4(rounds: int, c4: dict[str, list[dict[str, float]]]) -> None:
    reps = min(len(runs) for runs in c4.values())
    print(f"\nC4 (K = {rounds}, N = 3), medians of {reps}, distributed vs in-process:")
    head = f"  {'tree':<8} {'dist s':>8} {'inproc s':>9} {'wall ratio':>11}"
    print(f"{head} {'dist CPU s':>11} {'CPU ratio':>10}")
    for name, runs in c4.items():
        dist = statistics.median(r["dist_s"] for r in runs)
        inproc = statistics.median(r["inproc_s"] for r in runs)
        ratios = statistics.median(r["dist_s"] / r["inproc_s"] for r in runs)
        dist_cpu = statistics.median(r["dist_cpu_s"] for r in runs)
        cpu_ratio = statistics.median(r["dist_cpu_s"] / r["inproc_cpu_s"] for r in runs)
        print(f"  {name:<8} {dist:8.2f} {inproc:9.2f} {ratios:10.2f}x {dist_cpu:11.1f} {cpu_ratio:9.2f}x")


def _scaling(trees: dict[str, Path], robots: list[int], rounds: int) -> None:
    print(f"\nN-scaling ({rounds} rounds, zero-latency stub), boundary = RoundEnd -> next round:")
    head = f"  {'N':>3} {'tree':<7} {'boundary ms':>12} {'agg steps/s':>12} {'per robot':>10}"
    print(f"{head} {'RSS MiB/robot':>14}")
    for n in robots:
        for name, tree in trees.items():
            # each tree's own timeline.py (its imports follow that tree's layout), else this one's
            own = tree / "bench" / "timeline.py"
            timeline = str(own if own.is_file() else HERE / "timeline.py")
            r = _run(tree, [timeline, "--json", "--robots", str(n), "--rounds", str(rounds)])
            bounds: list[float] = r["boundary_ms"]  # type: ignore[assignment]
            rss: list[float] = r["rss_mib"]  # type: ignore[assignment]
            rate = float(r["steps_per_s"])  # type: ignore[arg-type]
            bnd = statistics.median(bounds) if bounds else float("nan")
            peak = max(rss, default=float("nan"))
            print(f"  {n:>3} {name:<7} {bnd:12.0f} {rate:12.0f} {rate / n:10.1f} {peak:14.0f}", flush=True)


@click.command()
@click.option("--before", type=click.Path(path_type=Path), required=True, help="The old source tree.")
@click.option("--after", type=click.Path(path_type=Path), default=HERE.parent, help="The new tree [here].")
@click.option("--reps", type=int, default=2, show_default=True, help="C4 runs per tree (0: none).")
@click.option("--rounds", type=int, default=30, show_default=True)
@click.option("--robots", default="3,8,24", show_default=True, help="N of the scaling table ('': none).")
@click.option("--boundary-rounds", type=int, default=4, show_default=True)
def main(before: Path, after: Path, reps: int, rounds: int, robots: str, boundary_rounds: int) -> None:
    """The C4 comparison and the N-scaling table from two source trees, alternated."""
    trees = {"before": before, "after": after}
    c4: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
    for _ in range(reps):  # alternated: the machine's load hits both alike
        for name, tree in trees.items():
            c4[name].append(_run(tree, ["-c", C4, str(rounds)]))  # type: ignore[arg-type]
    if reps:
        _print_c4(rounds, c4)
    _scaling(trees, [int(x) for x in robots.split(",") if x], boundary_rounds)


if __name__ == "__main__":
    main()
