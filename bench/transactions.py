"""What rounds-as-transactions cost and what they buy, measured side by side in one invocation.

1. `overhead`: the distributed/in-process wall ratio of the same seeded C4 run, with the code
   before the acknowledgements (a git worktree of `--before`, default the last commit before
   issue #8) and with the current code, interleaved rep by rep so machine noise hits both alike.
2. `loss`: many short distributed runs while two busy loops load the cores and two loops write
   and fsync files (the conditions that lost rows before): each run's exports are compared with
   the in-process reference of its seed; a run that fails, hangs or differs counts as a loss.

    python -m bench.transactions overhead [--rounds 5] [--reps 3] [--before REV]
    python -m bench.transactions loss [--runs 100] [--code current|before]
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import click

from crossllm.launch import Router, free_port, spawn, stop_processes
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter

REPO = Path(__file__).resolve().parent.parent
BEFORE = "49358ef"  # main before issue #8 (no acknowledgements, no commits)

_RUN = """
import json, sys
from pathlib import Path
try:  # the layout since issue #20; BEFORE predates it
    from crossllm.launch import launch_distributed
    from shared.config import resolve_config
except ImportError:
    from crossllm.launcher import launch_distributed
    from crossllm.shared.config import resolve_config
cfg = resolve_config("C4", overrides=[("rounds", int(sys.argv[1])), ("max_ticks", int(sys.argv[2])),
                                      ("seed", int(sys.argv[3]))])
launch_distributed(cfg, sys.argv[4], Path(sys.argv[5]), sys.argv[6], timeout_s=float(sys.argv[7]))
"""


@contextlib.contextmanager
def worktree(rev: str) -> Iterator[Path]:
    """A checkout of `rev` (its crossllm imports win over the editable install via PYTHONPATH)."""
    where = Path(tempfile.mkdtemp(prefix="crossllm-before-"))
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(where), rev],
                   check=True, capture_output=True)  # fmt: skip
    try:
        yield where
    finally:
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "remove", "--force", str(where)], capture_output=True
        )


def distributed_run(code: Path | None, rounds: int, max_ticks: int, seed: int, run_id: str, out: Path,
                    endpoint: str, timeout_s: float) -> tuple[float, int]:  # fmt: skip
    """Wall seconds and exit code of one distributed run in a fresh process with `code` first on
    the path (None: the current code)."""
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code)
    argv = [sys.executable, "-c", _RUN, str(rounds), str(max_ticks), str(seed), run_id, str(out), endpoint,
            str(timeout_s)]  # fmt: skip
    started = time.perf_counter()
    try:
        # cwd = the checkout: `python -m` children put the working directory before PYTHONPATH
        proc = subprocess.run(argv, env=env, cwd=code, capture_output=True, timeout=timeout_s + 60)
        code_ = proc.returncode
    except subprocess.TimeoutExpired:
        code_ = -1
    return time.perf_counter() - started, code_


def overhead(rounds: int, reps: int, before: str) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", rounds)])
    walls: dict[str, list[float]] = {"before": [], "after": [], "in-process": []}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with worktree(before) as old, Router(endpoint), tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            for name, code in (("before", old), ("after", None)):
                wall, rc = distributed_run(code, rounds, cfg.max_ticks, cfg.seed, f"bench-{name}-{rep}",
                                           Path(tmp) / f"{name}-{rep}", endpoint, 1800)  # fmt: skip
                if rc != 0:
                    raise SystemExit(f"the {name} distributed run failed (exit {rc})")
                walls[name].append(wall)
            started = time.perf_counter()
            run_experiment(cfg, StubPolicyWriter(cfg.seed), "bench")
            walls["in-process"].append(time.perf_counter() - started)
    base = statistics.median(walls["in-process"])
    print(
        f"\nSeeded C4 run (K = {rounds}, T_max = {cfg.max_ticks}, N = 3), medians of {reps} interleaved reps:"
    )
    for name, values in walls.items():
        med = statistics.median(values)
        print(f"  {name:<34} {med:7.2f} s   {med / base:5.2f}x in-process   (runs: "
              + ", ".join(f"{v:.1f}" for v in values) + ")")  # fmt: skip
    after, before_ = statistics.median(walls["after"]), statistics.median(walls["before"])
    print(
        f"  acknowledgements and commits cost {after / before_:5.2f}x the distributed wall time before them"
    )


@contextlib.contextmanager
def load(tmp: Path) -> Iterator[None]:
    """Two busy loops and two loops writing and fsyncing 1 MiB files, until the block ends."""
    busy = "while True: pass"
    disk = (
        "import os, sys\np = sys.argv[1]\nb = os.urandom(1 << 20)\n"
        "while True:\n    f = open(p, 'wb'); f.write(b); f.flush(); os.fsync(f.fileno()); f.close()"
    )
    env = dict(os.environ)
    procs = [spawn([sys.executable, "-c", busy], env, subprocess.DEVNULL) for _ in range(2)]
    procs += [
        spawn([sys.executable, "-c", disk, str(tmp / f"load-{i}.bin")], env, subprocess.DEVNULL)
        for i in range(2)
    ]
    try:
        yield
    finally:
        stop_processes(procs, grace_s=2.0)


def loss(runs: int, code_name: str, before: str, rounds: int = 3, max_ticks: int = 120) -> int:
    seeds = range(5)
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        refs = {}
        for seed in seeds:  # the in-process references, computed before the load starts
            cfg = resolve_config(
                "C4", overrides=[("rounds", rounds), ("max_ticks", max_ticks), ("seed", seed)]
            )
            write_run(tmp / f"ref-{seed}", run_experiment(cfg, StubPolicyWriter(seed), f"loss-{seed}"))
            refs[seed] = {n: (tmp / f"ref-{seed}" / n).read_bytes() for n in ("records.csv", "ticks.csv")}
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        failed, differed, walls = [], [], []
        ctx = worktree(before) if code_name == "before" else contextlib.nullcontext(None)
        with ctx as code, Router(endpoint), load(tmp):
            for i in range(runs):
                seed = i % len(seeds)
                out = tmp / f"run-{i}"
                wall, rc = distributed_run(code, rounds, max_ticks, seed, f"loss-{seed}", out, endpoint, 120)
                walls.append(wall)
                if rc != 0:
                    failed.append((i, rc))
                elif any((out / n).read_bytes() != ref for n, ref in refs[seed].items()):
                    differed.append(i)
                print(f"  run {i + 1}/{runs}: exit {rc}, {wall:.1f} s", flush=True)
        shape = f"K = {rounds}, T_max = {max_ticks}"
        print(f"\n{runs} short distributed C4 runs ({shape}) with {code_name} code, 2 busy + 2 fsync loops:")
        print(f"  failed or hung: {len(failed)} {failed}")
        print(f"  finished with exports differing from the in-process reference: {len(differed)} {differed}")
        print(f"  wall per run: median {statistics.median(walls):.1f} s, max {max(walls):.1f} s")
        print(json.dumps({"runs": runs, "code": code_name, "failed": len(failed), "differed": len(differed)}))
        return len(failed) + len(differed)


@click.group()
def main() -> None:
    """What rounds-as-transactions cost (`overhead`) and what they buy (`loss`)."""


_before_option = click.option(
    "--before", default=BEFORE, show_default=True, help="The git revision of the code before them."
)


@main.command("overhead")
@click.option("--rounds", type=int, default=5, show_default=True)
@click.option("--reps", type=int, default=3, show_default=True)
@_before_option
def overhead_cmd(rounds: int, reps: int, before: str) -> None:
    """The distributed/in-process wall ratio, before and after, interleaved."""
    overhead(rounds, reps, before)


@main.command("loss")
@click.option("--runs", type=int, default=100, show_default=True)
@click.option("--code", type=click.Choice(("current", "before")), default="current", show_default=True)
@_before_option
def loss_cmd(runs: int, code: str, before: str) -> None:
    """Short distributed runs under load; exit 1 if any failed, hung or differed."""
    sys.exit(1 if loss(runs, code, before) else 0)


if __name__ == "__main__":
    main()
