"""The cost of the secure profile (issue #9): TCP vs mutual TLS + usrpwd + ACL, side by side.

1. The per-tick round trip: a Step out, an ActionMsg back through a router (bench/bus.py's echo
   "robot" as its own process), over a plain TCP router and over the secure profile's router,
   in alternating repetitions (TCP, TLS, TCP, TLS, ...) so that the machine's load drifts
   over both alike; medians of the per-repetition p50 / p90.
2. A small seeded C4 run distributed over each router against the same run in one process:
   wall ratios, and the world's tick loop per global tick.

    python -m bench.tls [--n 500] [--reps 5] [--runs 2]     # about 2 minutes here
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import click

from bench.bus import pct, ping
from bench.distributed import _world_log_times
from crossllm.launch import Router, free_port, launch_distributed, service_command, spawn, stop_processes
from crossllm.secure import Profile, init_profile
from services.bus.credentials import IDENTITY_ENV, SECURE_DIR_ENV, Credentials
from services.bus.zenoh_bus import ZenohBus, router_reachable
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter


@contextlib.contextmanager
def secure_router(profile: Profile) -> Iterator[str]:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    argv = service_command("router", "--listen", endpoint, "--secure", str(profile.directory))
    proc = spawn(argv, {k: v for k, v in os.environ.items() if k != IDENTITY_ENV}, subprocess.DEVNULL)
    try:
        creds = Credentials.load(profile.directory, "launcher")
        deadline = time.monotonic() + 30
        while not router_reachable(endpoint, creds):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the secure router did not come up")
            time.sleep(0.1)
        yield endpoint
    finally:
        stop_processes([proc])


def _identity_env(profile: Profile | None, identity: str) -> dict[str, str]:
    if profile is None:
        return {}
    env = {SECURE_DIR_ENV: str(profile.directory), IDENTITY_ENV: identity}
    return {**env, "ROBOT_SLOT": "0"} if identity == "r1" else env


async def round_trips(endpoint: str, n: int, profile: Profile | None) -> list[float]:
    """One repetition: the echo robot (identity r1) in a child process, the world here."""
    creds = Credentials.load(profile.directory, "world") if profile else None
    bus = await ZenohBus.connect([endpoint], secure=creds) if creds else await ZenohBus.connect([endpoint])
    env = {**os.environ, **_identity_env(profile, "r1")}
    # bench/bus.py's echo robot; its bus takes the identity from the environment
    argv = [sys.executable, "-m", "bench.bus", "--echo", endpoint, "--n", str(n)]
    child = subprocess.Popen(argv, env=env)
    try:
        await asyncio.sleep(1.0)
        return await ping(bus, n)
    finally:
        child.wait(60)
        await bus.close()


def compare_round_trips(plain: str, tls: str, profile: Profile, n: int, reps: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"tcp p50": [], "tcp p90": [], "tls p50": [], "tls p90": []}
    for _ in range(reps):
        for name, endpoint, prof in (("tcp", plain, None), ("tls", tls, profile)):
            lat = asyncio.run(round_trips(endpoint, n, prof))
            out[f"{name} p50"].append(pct(lat, 50))
            out[f"{name} p90"].append(pct(lat, 90))
    return out


def compare_runs(plain: str, tls: str, profile: Profile, runs: int, rounds: int) -> dict[str, list[float]]:
    cfg = resolve_config("C4", overrides=[("rounds", rounds), ("seed", 3)])
    out: dict[str, list[float]] = {k: [] for k in ("inproc", "tcp", "tls", "tcp tick", "tls tick")}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(runs):
            started = time.perf_counter()
            result = run_experiment(cfg, StubPolicyWriter(cfg.seed), "bench-tls")
            out["inproc"].append(time.perf_counter() - started)
            ticks = len({(r.round, r.tick) for r in result.ticks})
            for name, endpoint, secure_dir in (("tcp", plain, None), ("tls", tls, profile.directory)):
                where = Path(tmp) / f"{name}-{rep}"
                started = time.perf_counter()
                launch_distributed(cfg, "bench-tls", where, endpoint, timeout_s=600, secure_dir=secure_dir)
                out[name].append(time.perf_counter() - started)
                tick_loop, _, _ = _world_log_times(where / "logs" / "world.log")
                out[f"{name} tick"].append(1000 * tick_loop / max(ticks, 1))
    return out


@click.command()
@click.option("--n", type=int, default=500, show_default=True, help="Ticks per round-trip repetition.")
@click.option("--reps", type=int, default=5, show_default=True, help="Alternating round-trip repetitions.")
@click.option("--runs", type=int, default=2, show_default=True, help="Alternating C4 runs.")
@click.option("--rounds", type=int, default=3, show_default=True, help="K of the C4 run.")
def main(n: int, reps: int, runs: int, rounds: int) -> None:
    """The secure profile's cost: TCP vs mTLS + usrpwd + ACL."""
    secure_cost(n, reps, runs, rounds)


def secure_cost(n: int = 500, reps: int = 5, runs: int = 2, rounds: int = 3) -> dict[str, float]:
    """Prints the section; returns the medians (round trips in µs, walls in s, ticks in ms)."""
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        profile = init_profile(Path(tmp) / "profile", robots=3)  # any run: bench-bus and bench-tls
        plain = f"tcp/127.0.0.1:{free_port()}"
        with Router(plain), secure_router(profile) as tls:
            rt = compare_round_trips(plain, tls, profile, n, reps)
            c4_runs = compare_runs(plain, tls, profile, runs, rounds)
    med = {k: statistics.median(v) for k, v in {**rt, **c4_runs}.items()}
    print(f"\nSecure profile cost: TCP vs mTLS + usrpwd + ACL (medians of {reps} alternating repetitions):")
    print(f"  {'':<44} {'tcp':>9} {'tls':>9} {'tls/tcp':>8}")
    for q in ("p50", "p90"):
        a, b = med[f"tcp {q}"], med[f"tls {q}"]
        print(f"  {f'Step -> ActionMsg round trip {q} (µs)':<44} {a:9.0f} {b:9.0f} {b / a:7.2f}x")
    print(f"\nSeeded C4 run (K = {rounds}, T_max = 1000, N = 3), medians of {runs} alternating runs:")
    print(f"  {'':<44} {'tcp':>9} {'tls':>9} {'tls/tcp':>8}")
    a, b = med["tcp"], med["tls"]
    print(f"  {'distributed wall (s)':<44} {a:9.2f} {b:9.2f} {b / a:7.2f}x")
    inproc = med["inproc"]
    print(f"  {'distributed / in-process wall':<44} {a / inproc:8.1f}x {b / inproc:8.1f}x")
    a, b = med["tcp tick"], med["tls tick"]
    print(f"  {'world tick loop per global tick (ms)':<44} {a:9.2f} {b:9.2f} {b / a:7.2f}x")
    print(f"  (in-process wall {inproc:.2f} s; bench took {time.perf_counter() - started:.0f} s)")
    return {**med, "reps": reps, "runs": runs, "n": n, "rounds": rounds}


if __name__ == "__main__":
    main()
