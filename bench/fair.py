"""The fair benchmark: every variant a whole command from a fresh process, interleaved, medians.

An earlier comparison timed the in-process run inside an interpreter that had already imported
everything, while the distributed figure included a router and fresh interpreters. Here every
variant is one command line started from a fresh `python`, rep by rep in turn:

- `crossllm run --config C4 --in-process` (the anchor);
- `crossllm run --config C4` distributed, services forked from the zygote (the default), and the
  same with CROSSLLM_START=spawn (every service a fresh interpreter: the start-up before) and with
  `--robots-per-process N` (every robot in one process);
- the bare lock-step floors (`python -m bench.floors --variant V`: the project's bus, raw Zenoh in
  peer and client mode, a pipe; no compute). Until bench/floors.py exists the `bus` floor is
  bench/lockstep.py's run in a fresh process and the others are "not available".

A distributed run's wall is cut, from the world's log and RUN_DIR/logs/launch.json, into start-up
(command start -> round 1 starts), tick loops (each round's start -> its rollout done), boundaries
(rollout done -> the next round starts, or the last commit -> the world finished) and shutdown
(the world finished -> the command exited); the four add up to the wall. Beside it the start-up
timeline (launch, router up, zygote ready, services started, all robots joined, round 1) and each
robot process's peak PSS and RSS (/proc/<pid>/smaps_rollup, sampled while it runs; PSS splits a
page shared by k processes k ways, so forked robots, sharing the zygote's imports, count what they
really cost).

    python -m bench.fair [--rounds 30] [--reps 3] [--memory 24]
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import click

REPO = Path(__file__).resolve().parent.parent
FLOORS = ("bus", "zenoh-peer", "zenoh-client", "pipe")
DISTRIBUTED = ("distributed", "distributed, spawned", "distributed, robots in one process")
RUN_TIMEOUT_S = 1800.0
_STAMP = "%Y-%m-%d %H:%M:%S,%f"


def _env(**extra: str) -> dict[str, str]:
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path, **extra}


def run_command(argv: Sequence[str], out: Path, env: dict[str, str], sample: bool = False,
                timeout_s: float = RUN_TIMEOUT_S, cwd: Path = REPO) -> dict[str, Any]:  # fmt: skip
    """One whole command from a fresh process (in `cwd`: `python -m` puts it first on sys.path):
    its wall, and (with `sample`) the peak PSS/RSS of every robot process the run's services.json
    names, sampled while it runs."""
    peaks: dict[int, tuple[int, int]] = {}
    stop = threading.Event()

    def sampler() -> None:
        while not stop.wait(0.2):
            for pid in robot_pids(out / "logs" / "services.json"):
                pss, rss = smaps_rollup(pid)
                old = peaks.get(pid, (0, 0))
                peaks[pid] = (max(old[0], pss), max(old[1], rss))

    thread = threading.Thread(target=sampler, daemon=True)
    if sample:
        thread.start()
    started_wall = time.time()
    started = time.perf_counter()
    try:
        proc = subprocess.run(
            list(argv), env=env, cwd=cwd, capture_output=True, timeout=timeout_s, check=False
        )
    finally:
        stop.set()
        if sample:
            thread.join(5)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise RuntimeError(
            f"{' '.join(argv)} exited {proc.returncode}: {proc.stderr.decode(errors='replace')[-1500:]}"
        )
    return {"wall_s": wall, "t0": started_wall, "t_end": started_wall + wall,
            "pss_mib": [p / 1024 for p, _ in peaks.values()],
            "rss_mib": [r / 1024 for _, r in peaks.values()],
            "stdout": proc.stdout.decode(errors="replace")}  # fmt: skip


def robot_pids(status_file: Path) -> list[int]:
    """The pids services.json lists for robot processes (robot-r1, robots-r1-r3, ...)."""
    try:
        doc = json.loads(status_file.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    return [int(v["pid"]) for k, v in doc.items() if k.startswith("robot") and v.get("state") == "running"]


def smaps_rollup(pid: int) -> tuple[int, int]:
    """(PSS, RSS) of a process in KiB, (0, 0) when it is gone or not readable."""
    pss = rss = 0
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                pss = int(line.split()[1])
            elif line.startswith("Rss:"):
                rss = int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return 0, 0
    return pss, rss


def _at(line: str) -> float:
    return datetime.strptime(line[:23], _STAMP).timestamp()


def stages(run_dir: Path, t0: float, t_end: float) -> dict[str, float]:
    """A distributed run's wall cut into start-up, tick loops, boundaries and shutdown (seconds;
    they add up to t_end - t0), and its start-up timeline (seconds after t0)."""
    lines = (run_dir / "logs" / "world.log").read_text(encoding="utf-8").splitlines()
    starts: dict[int, float] = {}
    done: dict[int, float] = {}
    claims: list[float] = []
    finished = None
    for line in lines:
        if match := re.search(r"round (\d+) starts", line):
            starts[int(match.group(1))] = _at(line)
        elif match := re.search(r"round (\d+) rollout done", line):
            done[int(match.group(1))] = _at(line)
        elif " claimed by " in line:
            claims.append(_at(line))
        elif re.search(r"world of run \S+ finished", line):
            finished = _at(line)
    if not starts or finished is None:
        raise RuntimeError(f"{run_dir}/logs/world.log has no round start or no finish line")
    rounds = sorted(starts)
    ticks = sum(done[r] - starts[r] for r in rounds if r in done)
    bounds = sum((starts.get(r + 1, finished) - done[r]) for r in rounds if r in done)
    out = {
        "startup_s": starts[rounds[0]] - t0,
        "tick_loops_s": ticks,
        "boundaries_s": bounds,
        "shutdown_s": t_end - finished,
        "joined_s": (max(claims) if claims else float("nan")) - t0,
        "round1_s": starts[rounds[0]] - t0,
    }
    with contextlib.suppress(OSError, ValueError):
        marks = json.loads((run_dir / "logs" / "launch.json").read_text(encoding="utf-8"))
        for key in ("cli", "launch", "router_up", "zygote_ready", "services_started"):
            if key in marks:
                out[f"{key}_s"] = float(marks[key]) - t0
    return out


def _crossllm(rounds: int, max_ticks: int | None, out: Path, *extra: str) -> list[str]:
    argv = [sys.executable, "-m", "crossllm", "run", "--config", "C4", "--rounds", str(rounds), "--seed", "0",
            "--no-report", "--out", str(out), *extra]  # fmt: skip
    if max_ticks is not None:
        argv += ["--max-ticks", str(max_ticks)]
    return argv


def floors_available() -> bool:
    return importlib.util.find_spec("bench.floors") is not None


def run_floor(variant: str, robots: int, ticks: int) -> dict[str, Any] | None:
    """`python -m bench.floors --variant V` as a fresh process (its one JSON line, and our wall of
    it); without bench/floors.py the `bus` floor is bench/lockstep.py's, the others None."""
    if floors_available():
        argv = [sys.executable, "-m", "bench.floors", "--variant", variant, "--robots", str(robots),
                "--ticks", str(ticks)]  # fmt: skip
    elif variant == "bus":
        argv = [sys.executable, "-m", "bench.fair", "--lockstep-floor", str(robots), str(ticks)]
    else:
        return None
    got = run_command(argv, Path(os.devnull), _env())
    lines = [line for line in got["stdout"].splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"{' '.join(argv)} printed no JSON line")
    doc: dict[str, Any] = json.loads(lines[-1])
    doc["command_wall_s"] = got["wall_s"]
    return doc


def _lockstep_floor(robots: int, ticks: int) -> dict[str, Any]:
    """bench/floors.py's JSON line from bench/lockstep.py (the fallback): the recorded trace of a
    C4 run of about `ticks` global ticks over the project's bus; no per-tick spread is measured."""
    from bench import lockstep
    from shared.config import generated_roster, resolve_config

    roster = [slot.model_dump(mode="json") for slot in generated_roster(robots)]
    cfg = resolve_config("C4", overrides=[("roster", roster), ("rounds", max(1, round(ticks / 100)))])
    with tempfile.TemporaryDirectory() as tmp:
        shape = lockstep.record_trace(cfg, Path(tmp) / "trace.json")
        got = lockstep.run_bare(Path(tmp) / "trace.json", [s.robot_id for s in cfg.robots])
    per_tick = 1e6 * got["tick_loop_s"] / max(shape["global_ticks"], 1)
    return {"variant": "bus", "robots": robots, "ticks": shape["global_ticks"],
            "per_tick_us_median": per_tick,
            "per_tick_us_p90": float("nan"), "wall_s": got["wall_s"], "source": "bench.lockstep"}  # fmt: skip


def compare(rounds: int = 30, reps: int = 3, max_ticks: int | None = None, floor_ticks: int = 3000,
            floors: Sequence[str] = FLOORS) -> dict[str, Any]:  # fmt: skip
    """Every variant, `reps` interleaved repetitions; prints the section, returns every rep's numbers."""
    out: dict[str, Any] = {"rounds": rounds, "reps": reps, "inproc_s": [], "global_ticks": 0, "floors": {}}
    for name in DISTRIBUTED:
        out[name] = {"wall_s": [], "stages": [], "pss_mib": [], "rss_mib": []}
    for name in floors:
        out["floors"][name] = []
    grouped = ("--robots-per-process", "3")
    with tempfile.TemporaryDirectory(prefix="crossllm-fair-") as tmp:
        for rep in range(reps):
            where = Path(tmp) / f"inproc-{rep}"
            got = run_command(_crossllm(rounds, max_ticks, where, "--in-process"), where, _env())
            out["inproc_s"].append(got["wall_s"])
            variants = (
                ("distributed", (), _env(CROSSLLM_START="fork")),
                ("distributed, spawned", (), _env(CROSSLLM_START="spawn")),
                ("distributed, robots in one process", grouped, _env(CROSSLLM_START="fork")),
            )
            for name, extra, env in variants:
                where = Path(tmp) / f"{name.replace(' ', '_').replace(',', '')}-{rep}"
                got = run_command(_crossllm(rounds, max_ticks, where, *extra), where, env, sample=True)
                row = out[name]
                row["wall_s"].append(got["wall_s"])
                row["stages"].append(stages(where, got["t0"], got["t_end"]))
                row["pss_mib"] += got["pss_mib"]
                row["rss_mib"] += got["rss_mib"]
                if not out["global_ticks"]:
                    out["global_ticks"] = _global_ticks(where)
            for name in floors:
                out["floors"][name].append(run_floor(name, 3, floor_ticks))
    print_section(out)
    return out


def _global_ticks(run_dir: Path) -> int:
    text = (run_dir / "logs" / "world.log").read_text(encoding="utf-8")
    return sum(int(n) for n in re.findall(r"rollout done after (\d+) ticks", text))


def med(values: Sequence[float]) -> float:
    values = [v for v in values if v == v]
    return statistics.median(values) if values else float("nan")


def stage_medians(row: dict[str, Any]) -> dict[str, float]:
    keys = sorted({k for s in row["stages"] for k in s})
    return {k: med([s[k] for s in row["stages"] if k in s]) for k in keys}


def print_section(out: dict[str, Any]) -> None:
    inproc = med(out["inproc_s"])
    print(f"\nC4 K = {out['rounds']}, N = 3, whole commands from fresh processes, medians of {out['reps']} "
          f"interleaved reps (ratio: wall / in-process CLI wall; goal distributed <= 1.5x):")  # fmt: skip
    print(f"  {'variant':<36} {'wall s':>7} {'ratio':>6} {'start-up':>8} {'ticks':>6} {'bounds':>6} "
          f"{'shutdown':>8} {'PSS MiB':>8} {'RSS MiB':>8}")  # fmt: skip
    print(f"  {'in-process CLI':<36} {inproc:7.2f} {1.0:6.2f}")
    for name in DISTRIBUTED:
        row = out[name]
        s = stage_medians(row)
        wall = med(row["wall_s"])
        print(f"  {name:<36} {wall:7.2f} {wall / inproc:6.2f} {s['startup_s']:8.2f} {s['tick_loops_s']:6.2f} "
              f"{s['boundaries_s']:6.2f} {s['shutdown_s']:8.2f} {med(row['pss_mib']):8.1f} "
              f"{med(row['rss_mib']):8.1f}")  # fmt: skip
    print(
        "  start-up timeline (s after the command started): "
        "launch / router up / zygote ready / services started / robots joined / round 1"
    )
    for name in DISTRIBUTED:
        s = stage_medians(out[name])
        marks = " / ".join(
            f"{s.get(k, float('nan')):.2f}"
            for k in (
                "launch_s",
                "router_up_s",
                "zygote_ready_s",
                "services_started_s",
                "joined_s",
                "round1_s",
            )
        )
        print(f"  {name:<36} {marks}")
    ticks = max(out["global_ticks"], 1)
    loop = med([s["tick_loops_s"] for s in out["distributed"]["stages"]])
    print(f"  per global tick: distributed {1e6 * loop / ticks:.0f} µs ({ticks} global ticks); floors:")
    for name, runs in out["floors"].items():
        got = [r for r in runs if r]
        if not got:
            print(f"    {name:<14} not available (bench/floors.py is not here yet)")
            continue
        print(f"    {name:<14} {med([r['per_tick_us_median'] for r in got]):8.0f} µs per tick median, "
              f"p90 {med([r['per_tick_us_p90'] for r in got]):.0f}; "
              f"command wall {med([r['command_wall_s'] for r in got]):.2f} s")  # fmt: skip


def memory(robots: Sequence[int], rounds: int = 2, max_ticks: int | None = None) -> list[dict[str, Any]]:
    """Per N: one distributed run forked and one spawned (one robot per process), each robot
    process's peak PSS and RSS (MiB, medians over the robots)."""
    rows = []
    print(
        f"\nRobot process memory, C4 with N robots, {rounds} rounds, one robot per process "
        "(median of the robots' peaks):"
    )
    print(f"  {'N':>3} {'start':>6} {'PSS MiB':>8} {'RSS MiB':>8} {'PSS MiB all':>11} {'wall s':>7}")
    with tempfile.TemporaryDirectory(prefix="crossllm-mem-") as tmp:
        for n in robots:
            for start in ("fork", "spawn"):
                where = Path(tmp) / f"{n}-{start}"
                argv = _crossllm(rounds, max_ticks, where, "--robots", str(n))
                try:
                    got = run_command(argv, where, _env(CROSSLLM_START=start), sample=True)
                except (RuntimeError, subprocess.TimeoutExpired) as exc:
                    print(f"  {n:>3} {start:>6} failed: {str(exc)[:300]}")
                    rows.append({"n": n, "start": start, "error": str(exc)[:300]})
                    continue
                row = {"n": n, "start": start, "pss_mib": med(got["pss_mib"]), "rss_mib": med(got["rss_mib"]),
                       "pss_mib_all": sum(got["pss_mib"]), "processes": len(got["pss_mib"]),
                       "wall_s": got["wall_s"]}  # fmt: skip
                rows.append(row)
                print(f"  {n:>3} {start:>6} {row['pss_mib']:8.1f} {row['rss_mib']:8.1f} "
                      f"{row['pss_mib_all']:11.0f} {row['wall_s']:7.2f}")  # fmt: skip
    return rows


@click.command()
@click.option("--rounds", type=int, default=30, show_default=True)
@click.option("--reps", type=int, default=3, show_default=True)
@click.option("--max-ticks", type=int, default=None, help="T_max [C4's].")
@click.option("--memory", "mem", default="24", show_default=True, help="N of the memory runs ('': none).")
@click.option("--lockstep-floor", nargs=2, type=int, default=None, hidden=True)
def main(
    rounds: int, reps: int, max_ticks: int | None, mem: str, lockstep_floor: tuple[int, int] | None
) -> None:
    """Every variant of C4 as a whole command, interleaved; then robot memory at N robots."""
    if lockstep_floor:
        print(json.dumps(_lockstep_floor(*lockstep_floor)))
        return
    compare(rounds, reps, max_ticks)
    if mem:
        memory([int(n) for n in mem.split(",")])


if __name__ == "__main__":
    main()
