"""The bare Zenoh lock-step: the physical limit of the distributed design.

A world-like process and N robot-like processes exchange, through a real Zenoh router and the
project's own bus (ZenohBus: orjson, pydantic validation on Zenoh's thread, the hand-over to the
event loop) and keys, exactly the Step / ActionMsg messages of a seeded C4 run, and nothing
else: no rollout, no learning, no boundary (a round is a barrier, then its RoundEnd). The
messages are the run's own bytes, recorded from the same configuration run over the in-memory bus
(every service on one event loop, services/in_memory.py), so sizes and encoding are the
real ones. As in the world service, every robot's lock-step runs concurrently (one task per
robot), an unanswered Step is re-sent after 2 s, and a round starts once every robot finished the
previous one.

    python -m bench.lockstep [--rounds 30] [--max-ticks 1000] [--reps 1]
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from contracts import keys
from contracts import messages as m
from contracts.registry import decode
from crossllm.launch import Router, spawn, stop_processes
from services.bus import Subscription
from services.bus.memory import MemoryHub
from services.bus.zenoh_bus import ZenohBus

if TYPE_CHECKING:
    from shared.config import ExperimentConfig

RUN = "bench-bare"
RESEND_S = 2.0  # the world's resend_s
STEP_TIMEOUT_S = 60.0


def c4_config(rounds: int, max_ticks: int | None = None) -> ExperimentConfig:
    from shared.config import resolve_config  # not in the bare processes' start-up

    overrides: list[tuple[str, object]] = [("rounds", rounds)]
    if max_ticks is not None:
        overrides.append(("max_ticks", max_ticks))
    return resolve_config("C4", overrides=overrides)


def _b64(payload: bytes) -> str:
    return base64.b64encode(payload).decode("ascii")


def record_trace(cfg: ExperimentConfig, path: Path) -> dict[str, Any]:
    """Run `cfg` over the in-memory bus, keep every Step and ActionMsg payload as sent, in order
    per (round, robot), and every RoundEnd; write them to `path` (JSON). Returns the trace's shape
    and the in-memory run's wall time."""
    from services.in_memory import run_in_memory  # the services (torch): not in bare processes

    recorded: list[tuple[str, bytes]] = []
    original = MemoryHub.deliver

    def deliver(self: MemoryHub, key: str, payload: bytes) -> None:
        recorded.append((key, payload))
        original(self, key, payload)

    MemoryHub.deliver = deliver  # type: ignore[method-assign]
    quiet = logging.getLogger("crossllm")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the in-memory robots' "rejoined ... fresh" warnings
    try:
        with tempfile.TemporaryDirectory() as tmp:
            started = time.perf_counter()
            asyncio.run(run_in_memory(cfg, "bench-trace", Path(tmp)))
            wall = time.perf_counter() - started
    finally:
        MemoryHub.deliver = original  # type: ignore[method-assign]
        quiet.setLevel(level)
    robots = [slot.robot_id for slot in cfg.robots]
    steps: dict[tuple[int, str], dict[int, str]] = {}
    actions: dict[tuple[int, str], dict[int, str]] = {}
    round_ends: dict[int, str] = {}
    step_bytes = action_bytes = 0
    for key, payload in recorded:
        parts = keys.tail_of(key).split("/")
        if len(parts) == 3 and parts[0] == "robot" and parts[2] in ("step", "action"):
            msg = decode(key, payload)
            assert isinstance(msg, m.Step | m.ActionMsg)
            table = steps if parts[2] == "step" else actions
            slot = table.setdefault((msg.round, parts[1]), {})
            if msg.tick not in slot:  # a re-sent Step (or its repeated answer) counts once
                slot[msg.tick] = _b64(payload)
                if parts[2] == "step":
                    step_bytes += len(payload)
                else:
                    action_bytes += len(payload)
        elif key.endswith("/world/round_end"):
            end = decode(key, payload)
            assert isinstance(end, m.RoundEnd)
            round_ends.setdefault(end.round, _b64(payload))
    rounds: dict[str, dict[str, list[list[str]]]] = {}
    n_steps = global_ticks = 0
    for (k, rid), by_tick in sorted(steps.items()):
        ticks = sorted(by_tick)
        assert ticks == list(range(len(ticks))), f"round {k} {rid}: ticks {ticks[:5]}... not 0..n-1"
        pairs = [[by_tick[t], actions[(k, rid)][t]] for t in ticks]
        rounds.setdefault(str(k), {})[rid] = pairs
        n_steps += len(pairs)
    for by_robot in rounds.values():  # a robot's last Step acknowledges its terminal transition
        global_ticks += max(len(pairs) for pairs in by_robot.values()) - 1
    assert sorted(int(k) for k in rounds) == list(range(1, cfg.rounds + 1)), sorted(rounds)
    path.write_text(json.dumps({"robots": robots, "rounds": rounds, "round_end": round_ends}))
    return {
        "in_memory_wall_s": wall,
        "messages_per_direction": n_steps,
        "global_ticks": global_ticks,
        "step_bytes_mean": step_bytes / n_steps,
        "action_bytes_mean": action_bytes / n_steps,
        "rounds": cfg.rounds,
        "robots": len(robots),
    }


def _load(path: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(path.read_text())
    return doc


def _message(key: str, b64: str) -> m.Message:
    return decode(key, base64.b64decode(b64))


# -- the robot-like process -------------------------------------------------------------------
async def _robot(endpoint: str, trace: Path, rid: str) -> None:
    doc = _load(trace)
    action_key, step_key = keys.robot_action(RUN, rid), keys.robot_step(RUN, rid)
    replies: dict[tuple[int, int], m.Message] = {}
    for k, by_robot in doc["rounds"].items():
        for tick, (_, action) in enumerate(by_robot[rid]):
            replies[(int(k), tick)] = _message(action_key, action)
    last = max(int(k) for k in doc["rounds"])
    bus = await ZenohBus.connect([endpoint])
    sub = bus.subscribe(step_key, keys.world_round_end(RUN))
    token = bus.token(keys.alive(RUN, "robot", rid))
    try:
        while True:
            sample = await sub.get(300.0)
            msg = sample.message
            if isinstance(msg, m.RoundEnd):
                if msg.round == last:
                    return
                continue
            assert isinstance(msg, m.Step)
            await bus.publish(action_key, replies[(msg.round, msg.tick)])
    finally:
        token.close()
        sub.close()
        await bus.close()


# -- the world-like process -------------------------------------------------------------------
async def _await(sub: Subscription, want: tuple[int, int], deadline: float) -> bool:
    """True once the ActionMsg at `want` arrived; False after RESEND_S without it."""
    loop = asyncio.get_running_loop()
    until = loop.time() + RESEND_S
    while True:
        try:
            sample = await sub.get(max(0.0, until - loop.time()))
        except TimeoutError:
            if loop.time() > deadline:
                raise RuntimeError(f"no action {want} within {STEP_TIMEOUT_S:.0f} s") from None
            return False
        msg = sample.message
        if isinstance(msg, m.ActionMsg) and (msg.round, msg.tick) == want:
            return True


async def _world(endpoint: str, trace: Path) -> dict[str, Any]:
    doc = _load(trace)
    robots: list[str] = doc["robots"]
    rounds = sorted(int(k) for k in doc["rounds"])
    steps = {
        (k, rid): [_message(keys.robot_step(RUN, rid), s) for s, _ in doc["rounds"][str(k)][rid]]
        for k in rounds
        for rid in robots
    }
    ends = {k: _message(keys.world_round_end(RUN), doc["round_end"][str(k)]) for k in rounds}
    bus = await ZenohBus.connect([endpoint])
    loop = asyncio.get_running_loop()
    inbox = {
        rid: bus.subscribe(
            keys.robot_action(RUN, rid), keys.robot_eval_action(RUN, rid), keys.robot_joined(RUN, rid)
        )
        for rid in robots
    }
    resends = 0
    try:
        watch = bus.watch_presence(keys.alive_all(RUN))  # every robot subscribed (its token is up)
        alive: set[str] = set()
        wanted = {keys.alive(RUN, "robot", rid) for rid in robots}
        while not wanted <= alive:
            change = await watch.get(120.0)
            (alive.add if change.alive else alive.discard)(change.key)
        watch.close()
        for rid in robots:  # warm-up: the first Step until answered (routes in place), then drained
            first = steps[(rounds[0], rid)][0]
            for _ in range(200):
                await bus.publish(keys.robot_step(RUN, rid), first)
                try:
                    await inbox[rid].get(0.3)
                    break
                except TimeoutError:
                    continue
            else:
                raise RuntimeError(f"{rid} does not answer")
        await asyncio.sleep(0.3)
        for sub in inbox.values():
            while not sub.queue.empty():
                await sub.get()

        async def robot_round(k: int, rid: str) -> None:
            nonlocal resends
            key, sub = keys.robot_step(RUN, rid), inbox[rid]
            for step in steps[(k, rid)]:
                assert isinstance(step, m.Step)
                deadline = loop.time() + STEP_TIMEOUT_S
                await bus.publish(key, step)
                while not await _await(sub, (step.round, step.tick), deadline):
                    resends += 1
                    await bus.publish(key, step)

        per_round = []
        for k in rounds:
            started = time.perf_counter()
            async with asyncio.TaskGroup() as group:
                for rid in robots:
                    group.create_task(robot_round(k, rid))
            per_round.append(time.perf_counter() - started)
            await bus.publish(keys.world_round_end(RUN), ends[k])
        await asyncio.sleep(0.2)  # the last RoundEnd reaches the robots before this session closes
    finally:
        for sub in inbox.values():
            sub.close()
        await bus.close()
    n = sum(len(v) for v in steps.values())
    return {"tick_loop_s": sum(per_round), "round_s": per_round, "steps": n, "resends": resends}


def run_bare(trace: Path, robots: list[str], timeout_s: float = 900.0) -> dict[str, Any]:
    """One bare lock-step run: a router of its own, N robot-like processes and the world-like one.
    Wall time from the router's start to the last process's exit (start-up included, like the
    distributed run's wall), and the world's tick loop."""
    here = str(Path(__file__).resolve().parent.parent)  # `-m bench.lockstep` from any directory
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    procs: list[subprocess.Popen[bytes]] = []
    started = time.perf_counter()
    with Router("tcp/127.0.0.1:0") as router, tempfile.TemporaryDirectory() as tmp:
        endpoint = router.endpoint
        out = Path(tmp) / "world.json"
        try:
            me = [sys.executable, "-m", "bench.lockstep"]
            for rid in robots:
                argv = [*me, "--robot", rid, "--endpoint", endpoint, "--trace", str(trace)]
                procs.append(spawn(argv, env, subprocess.DEVNULL))
            argv = [*me, "--world", str(out), "--endpoint", endpoint, "--trace", str(trace)]
            world = spawn(argv, env, None)
            procs.append(world)
            deadline = time.monotonic() + timeout_s
            for proc in procs:
                code = proc.wait(max(1.0, deadline - time.monotonic()))
                if code != 0:
                    raise RuntimeError(f"bare lock-step process {proc.args!r} exited {code}")
            result: dict[str, Any] = json.loads(out.read_text())
        finally:
            stop_processes(procs)
    result["wall_s"] = time.perf_counter() - started
    return result


@click.command()
@click.option("--rounds", type=int, default=30, show_default=True)
@click.option("--max-ticks", type=int, default=None, help="T_max [C4's].")
@click.option("--reps", type=int, default=1, show_default=True)
@click.option("--robot", default=None, hidden=True, help="Be this robot's process.")
@click.option("--world", default=None, hidden=True, help="Be the world's process; its result JSON goes here.")
@click.option("--endpoint", default=None, hidden=True)
@click.option("--trace", default=None, hidden=True)
def main(
    rounds: int,
    max_ticks: int | None,
    reps: int,
    robot: str | None,
    world: str | None,
    endpoint: str | None,
    trace: str | None,
) -> None:
    """The bare Zenoh lock-step of a recorded C4 run's Step/ActionMsg trace (no compute)."""
    if robot or world:  # one of the processes `run_bare` starts
        if not (endpoint and trace):
            raise click.UsageError("--robot and --world need --endpoint and --trace")
        if robot:
            asyncio.run(_robot(endpoint, Path(trace), robot))
        elif world:
            Path(world).write_text(json.dumps(asyncio.run(_world(endpoint, Path(trace)))))
        return
    cfg = c4_config(rounds, max_ticks)
    with tempfile.TemporaryDirectory() as tmp:
        trace_file = Path(tmp) / "trace.json"
        shape = record_trace(cfg, trace_file)
        runs = [run_bare(trace_file, [s.robot_id for s in cfg.robots]) for _ in range(reps)]
    print_section(cfg, shape, runs)


def print_section(cfg: ExperimentConfig, shape: dict[str, Any], runs: list[dict[str, Any]]) -> None:
    wall = statistics.median(r["wall_s"] for r in runs)
    loop = statistics.median(r["tick_loop_s"] for r in runs)
    n = shape["messages_per_direction"]
    print(
        f"\nBare Zenoh lock-step (no compute), the Step/ActionMsg trace of C4 K = {cfg.rounds}, "
        f"N = {len(cfg.robots)}: {n} Steps + {n} ActionMsgs "
        f"({shape['step_bytes_mean']:.0f} / {shape['action_bytes_mean']:.0f} B mean), medians of {len(runs)}:"
    )
    print(f"  wall (router + {len(cfg.robots) + 1} processes start-up included) {wall:7.2f} s")
    per_tick = 1000 * loop / max(shape["global_ticks"], 1)
    print(f"  tick loops only                                      {loop:7.2f} s   "
          f"{per_tick:.2f} ms per global tick")  # fmt: skip
    print(f"  re-sent Steps: {sum(r['resends'] for r in runs)}; "
          f"recording run (all services, in-memory bus) {shape['in_memory_wall_s']:.2f} s")  # fmt: skip


if __name__ == "__main__":
    main()
