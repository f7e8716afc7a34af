"""Round boundaries at N = 3, 24 and 48 (issue #22: <= 15 ms at N = 3, <= 50 ms + 5 ms a robot at
N = 24 and 48), zero-latency stub, whole `crossllm run` commands from fresh processes.

Each boundary is cut from the world's log (bench/fair.py's `stages` cuts the wall the same way):
the **commit** (round k's rollout done -> "round k committed, board k published") and the
**policies** (-> "round k+1 starts": every PolicyReady in), the last round's from its commit to
"world of run ... finished". With `--before DIR` (a checkout of the old code) every run is
repeated with that tree first on PYTHONPATH, rep by rep in turn, so both see the same machine.

    python -m bench.boundaries [--quick] [--robots 3,24,48] [--reps 3] [--before DIR]
"""

from __future__ import annotations

import os
import re
import statistics
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from bench import fair

# per N: (rounds, T_max); the large rosters with short rounds (their boundaries are what is timed)
SHAPES = {3: (30, None), 24: (4, 100), 48: (3, 60)}
QUICK_SHAPES = {3: (10, None), 24: (3, 60), 48: (3, 40)}


def cut(world_log: str) -> dict[str, list[float]]:
    """Per boundary (ms, in round order): `commit` (rollout done -> committed), `policies`
    (committed -> the next round starts) and `boundary` (their sum; for the last round, its
    commit -> the world finished)."""
    at: dict[tuple[str, int], float] = {}
    finished = None
    for line in world_log.splitlines():
        if match := re.search(r"round (\d+) (starts|rollout done|committed)", line):
            at.setdefault((match.group(2), int(match.group(1))), fair._at(line))
        elif re.search(r"world of run \S+ finished", line):
            finished = fair._at(line)
    out: dict[str, list[float]] = {"commit": [], "policies": [], "boundary": []}
    for kind, k in sorted(at, key=lambda key: key[1]):
        if kind != "rollout done" or ("committed", k) not in at:
            continue
        done, committed = at[kind, k], at["committed", k]
        end = at.get(("starts", k + 1), finished)
        if end is None:
            continue
        out["commit"].append(1000 * (committed - done))
        out["policies"].append(1000 * (end - committed))
        out["boundary"].append(1000 * (end - done))
    return out


def goal_ms(n: int) -> float:
    """Issue #22's bound for a boundary at N robots."""
    return 15.0 if n <= 3 else 50.0 + 5.0 * n


def one_run(
    n: int, rounds: int, max_ticks: int | None, tree: Path | None, where: Path
) -> dict[str, list[float]]:
    argv = fair._crossllm(rounds, max_ticks, where, "--robots", str(n))
    env = fair._env()
    if tree is not None:  # the other tree's code first, in this process and every service it starts
        env["PYTHONPATH"] = os.pathsep.join([str(tree), env["PYTHONPATH"]])
    fair.run_command(argv, where, env, cwd=tree or fair.REPO)
    return cut((where / "logs" / "world.log").read_text(encoding="utf-8"))


def measure(robots: Sequence[int], reps: int, quick: bool, before: Path | None) -> dict[str, Any]:
    """Every (N, tree) `reps` times, interleaved; prints the medians, returns every boundary."""
    shapes = QUICK_SHAPES if quick else SHAPES
    trees: list[tuple[str, Path | None]] = [("after", None)]
    if before is not None:
        trees.insert(0, ("before", before))
    got: dict[str, Any] = {f"{name} {n}": {"commit": [], "policies": [], "boundary": []}
                           for n in robots for name, _ in trees}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="crossllm-bounds-") as tmp:
        for rep in range(reps):
            for n in robots:
                rounds, max_ticks = shapes.get(n, (3, 60))
                for name, tree in trees:
                    cuts = one_run(n, rounds, max_ticks, tree, Path(tmp) / f"{name}-{n}-{rep}")
                    for key, values in cuts.items():
                        got[f"{name} {n}"][key] += values
    print(f"\nRound boundaries, C4, zero-latency stub, {reps} interleaved reps, medians in ms "
          "(commit: rollout done -> committed; policies: -> next round starts):")  # fmt: skip
    print(f"  {'N':>3} {'tree':<7} {'bounds':>6} {'boundary':>9} {'commit':>7} {'policies':>8} {'goal':>6}")
    for n in robots:
        for name, _ in trees:
            row = got[f"{name} {n}"]
            line = f"{fair.med(row['commit']):7.1f} {fair.med(row['policies']):8.1f} {goal_ms(n):6.0f}"
            print(f"  {n:>3} {name:<7} {len(row['boundary']):>6} {fair.med(row['boundary']):9.1f} {line}")
    return {"robots": list(robots), "reps": reps, "quick": quick, "runs": got,
            "medians": {k: {m: statistics.median(v) if v else float("nan") for m, v in row.items()}
                        for k, row in got.items()}}  # fmt: skip


@click.command()
@click.option("--robots", default="3,24,48", show_default=True, help="The N to measure, comma-separated.")
@click.option("--reps", type=int, default=3, show_default=True)
@click.option("--quick", is_flag=True, help="Shorter runs (K = 10 at N = 3, T_max 40-60 beyond).")
@click.option("--before", type=click.Path(path_type=Path, file_okay=False, exists=True), default=None,
              help="A checkout of the old code, measured alternately with this one.")  # fmt: skip
def main(robots: str, reps: int, quick: bool, before: Path | None) -> None:
    """Round boundaries at N robots, their commit and policy stages, medians."""
    measure([int(n) for n in robots.split(",")], reps, quick, before)


if __name__ == "__main__":
    sys.exit(main())
