"""The run key's cost (services/bus/signing.py): sign + verify of one message, and the per-tick
Step -> ActionMsg round trip through a router with signing on and off, alternated.

    python -m bench.signing [--n 500] [--reps 5] [--ops 20000]

A tick of the lock-step is two messages (a Step out, an ActionMsg back): each is signed by its
sender and verified by its receiver, so a tick costs two signs and two verifies on the critical
path, whatever else the bus does.
"""

from __future__ import annotations

import asyncio
import os
import secrets
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click

from bench.bus import OBS, PREV, pct, ping
from contracts import keys
from contracts import messages as m
from contracts.registry import encode
from crossllm.launch import Router, free_port
from services.bus.signing import KEY_FILE_ENV, PUT, ReplayWindow, Signer, Verifier, create_key_file, load_key
from services.bus.zenoh_bus import ZenohBus

RUN = "bench-bus"  # bench/bus.py's echo answers on this run's keys


def sign_verify_us(ops: int) -> dict[str, float]:
    """Median µs per sign and per verify of a Step's bytes (5 batches of `ops`)."""
    key = secrets.token_bytes(32)
    signer, verifier = Signer(key, "world"), Verifier(key)
    topic = keys.robot_step(RUN, "r1")
    payload = encode(m.Step(round=1, tick=7, observation=OBS, previous=PREV))
    sign, verify = [], []
    for _ in range(5):
        started = time.perf_counter()
        attachments = [signer.sign(PUT, topic, payload) for _ in range(ops)]
        sign.append((time.perf_counter() - started) / ops * 1e6)
        window = ReplayWindow()
        started = time.perf_counter()
        for attachment in attachments:
            verifier.check(PUT, topic, payload, attachment, window)
        verify.append((time.perf_counter() - started) / ops * 1e6)
    return {"sign_us": statistics.median(sign), "verify_us": statistics.median(verify),
            "payload_bytes": len(payload)}  # fmt: skip


async def round_trips(endpoint: str, n: int, key_file: Path | None) -> list[float]:
    """One repetition: bench/bus.py's echo robot in a child process (keyed by its environment)."""
    key = load_key(key_file) if key_file else None
    bus = await ZenohBus.connect([endpoint], run_key=key, sender="world", reader=True)
    env = {k: v for k, v in os.environ.items() if k != KEY_FILE_ENV}
    if key_file:
        env[KEY_FILE_ENV] = str(key_file)
    child = subprocess.Popen([sys.executable, "-m", "bench.bus", "--echo", endpoint, "--n", str(n)], env=env)
    try:
        return await ping(bus, n)
    finally:
        child.wait(60)
        await bus.close()


def signing_cost(n: int = 500, reps: int = 5, ops: int = 20_000) -> dict[str, float]:
    """Prints the section; returns the medians (µs)."""
    ops_us = sign_verify_us(ops)
    out: dict[str, list[float]] = {"off p50": [], "off p90": [], "on p50": [], "on p90": []}
    with tempfile.TemporaryDirectory() as tmp:
        key_file = create_key_file(Path(tmp) / "run.key")
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with Router(endpoint):
            for _ in range(reps):  # alternated: the host's load drifts alike for both
                for name, kf in (("off", None), ("on", key_file)):
                    lat = asyncio.run(round_trips(endpoint, n, kf))
                    out[f"{name} p50"].append(pct(lat, 50))
                    out[f"{name} p90"].append(pct(lat, 90))
    med = {k: statistics.median(v) for k, v in out.items()}
    size = ops_us["payload_bytes"]
    print(f"\nRun key signing cost (HMAC-SHA256, services/bus/signing.py), a {size:.0f}-byte Step:")
    print(f"  sign {ops_us['sign_us']:.1f} µs, verify {ops_us['verify_us']:.1f} µs per message (medians)")
    print(f"Step -> ActionMsg round trip, {n} ticks, medians of {reps} alternating repetitions:")
    print(f"  {'':<20} {'off':>9} {'on':>9} {'on/off':>8}")
    for q in ("p50", "p90"):
        a, b = med[f"off {q}"], med[f"on {q}"]
        print(f"  {q + ' (µs)':<20} {a:9.0f} {b:9.0f} {b / a:7.2f}x")
    return {**ops_us, **med, "n": n, "reps": reps}


@click.command()
@click.option("--n", type=int, default=500, show_default=True, help="Ticks per round-trip repetition.")
@click.option("--reps", type=int, default=5, show_default=True, help="Alternating repetitions.")
@click.option("--ops", type=int, default=20_000, show_default=True, help="Signs (and verifies) per batch.")
def main(n: int, reps: int, ops: int) -> None:
    """The run key's cost: sign + verify per message, the round trip with signing on and off."""
    signing_cost(n, reps, ops)


if __name__ == "__main__":
    main()
