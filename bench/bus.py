"""Per-tick bus overhead: one Step out, one ActionMsg back, with no learning in between.

A router and an echo "robot" run as separate processes on loopback; the "world" here measures
the round trip of the lock-step messages through the real ZenohBus (asyncio bridge, pydantic
validation, orjson), and through the in-memory bus for comparison.

    python -m bench.bus [--n 2000]
"""

from __future__ import annotations

import asyncio
import statistics
import subprocess
import sys
import time

import click

from contracts import keys
from contracts import messages as m
from crossllm.launch import Router, free_port
from services.bus.memory import MemoryBus, MemoryHub
from services.bus.zenoh_bus import ZenohBus

RUN = "bench-bus"
STOP_ROUND = 2  # the Step that ends the echo
OBS = m.ObservationMsg(x=1.0, y=2.0, heading=3.0, distance=4.0, angle_error=5.0)
PREV = m.TransitionMsg(
    action="FORWARD", turn_deg=0.0, forward=1.5, x_next=1.0, y_next=2.0, heading_next=3.0,
    distance_next=4.0, angle_error_next=5.0, on_goal_next=False, timeout_next=False,
)  # fmt: skip


async def echo(bus: ZenohBus | MemoryBus, n: int) -> None:
    sub = bus.subscribe(keys.robot_step(RUN, "r1"))
    try:
        while True:  # until the stop Step (round STOP_ROUND), at most n + warm-up Steps and a bound
            sample = await sub.get(60.0)
            step = sample.message
            assert isinstance(step, m.Step)
            reply = m.ActionMsg(
                round=step.round, tick=step.tick, action="FORWARD", turn_deg=0.0, forward=1.5,
                llm_action="FORWARD", epsilon=0.1,
            )  # fmt: skip
            await bus.publish(keys.robot_action(RUN, "r1"), reply)
            if step.round == STOP_ROUND:
                return
    finally:
        sub.close()


async def ping(bus: ZenohBus | MemoryBus, n: int) -> list[float]:
    sub = bus.subscribe(keys.robot_action(RUN, "r1"))
    lat = []
    try:
        deadline = time.monotonic() + 60.0
        while True:  # warm-up: Step 1/0 until the echo (a process starting on a loaded host) answers
            await bus.publish(
                keys.robot_step(RUN, "r1"), m.Step(round=1, tick=0, observation=OBS, previous=PREV)
            )
            try:
                await sub.get(0.3)
                break
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise
        await asyncio.sleep(0.5)
        while not sub.queue.empty():  # answers to the warm-up's repeats
            await sub.get()
        for i in range(n):
            t = time.perf_counter()
            await bus.publish(
                keys.robot_step(RUN, "r1"), m.Step(round=1, tick=i, observation=OBS, previous=PREV)
            )
            await sub.get(10.0)
            lat.append((time.perf_counter() - t) * 1e6)
        await bus.publish(
            keys.robot_step(RUN, "r1"), m.Step(round=STOP_ROUND, tick=0, observation=None, previous=None)
        )
        await sub.get(10.0)
    finally:
        sub.close()
    return lat


async def memory_round_trip(n: int) -> list[float]:
    hub = MemoryHub()
    world, robot = MemoryBus(hub), MemoryBus(hub)
    task = asyncio.create_task(echo(robot, n))
    lat = await ping(world, n)
    await task
    return lat


async def _echo_process(endpoint: str, n: int) -> None:
    bus = await ZenohBus.connect([endpoint])
    try:
        await echo(bus, n)
    finally:
        await bus.close()


async def zenoh_round_trip(endpoint: str, n: int) -> list[float]:
    bus = await ZenohBus.connect([endpoint])
    child = subprocess.Popen([sys.executable, "-m", "bench.bus", "--echo", endpoint, "--n", str(n)])
    try:
        return await ping(bus, n)
    finally:
        child.wait(30)
        await bus.close()


def pct(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100)[int(q) - 1]


@click.command()
@click.option("--n", type=int, default=2000, show_default=True, help="Ticks (round trips) per bus.")
@click.option("--echo", default=None, hidden=True, help="Be the echo process on this endpoint.")
def main(n: int, echo: str | None) -> None:
    """The per-tick bus overhead: a Step -> ActionMsg round trip, in memory and over Zenoh."""
    if echo:
        asyncio.run(_echo_process(echo, n))
        return
    round_trips(n)


def round_trips(n: int) -> dict[str, float]:
    """Prints the section; returns the p50 / p90 (µs) of both buses."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Router(endpoint):
        mem = asyncio.run(memory_round_trip(n))
        zen = asyncio.run(zenoh_round_trip(endpoint, n))
    print(f"\nPer-tick bus overhead (Step -> ActionMsg round trip, {n} ticks, no learning):")
    print(f"  {'bus':<28} {'p50 µs':>8} {'p90 µs':>8}")
    print(f"  {'in-memory (same loop)':<28} {pct(mem, 50):8.0f} {pct(mem, 90):8.0f}")
    print(f"  {'Zenoh via router, 2 procs':<28} {pct(zen, 50):8.0f} {pct(zen, 90):8.0f}")
    return {"n": n, "memory_p50_us": pct(mem, 50), "memory_p90_us": pct(mem, 90),
            "zenoh_p50_us": pct(zen, 50), "zenoh_p90_us": pct(zen, 90)}  # fmt: skip


if __name__ == "__main__":
    main()
