"""The floors of one lock-step tick: one world and N robot processes, nothing but the messages.

Every tick the world sends each robot a Step and waits for every robot's ActionMsg (a barrier
per tick: the time of one N-robot tick), over one of four transports:

- `bus`: this project's Bus seam as the services use it (ZenohBus in the services' mode and on
  their event loop, every message signed with a run key and verified, pydantic validation at the
  edge; as services/world/ticks.py and services/robot/ticks.py do, the world's subscriptions and
  each robot's taken over by an `Inline` inbox (services/bus/hot.py): an action, and a Step, are
  handled on the Zenoh thread they arrive on, the robot's loop parked meanwhile);
- `zenoh-peer`: raw zenoh, peer to peer (robots connect straight to the world), the low-latency
  transport, a blocking receive; bytes only;
- `zenoh-client`: raw zenoh, every session a client of a router process, a blocking receive;
- `pipe`: os.pipe between the processes, length-prefixed frames.

The payloads are a C4 run's real Step (observation + previous transition) and ActionMsg, so
their sizes are the run's. No learning, no rollout. Warm-up ticks (until every robot answered,
then `WARMUP` more) are not counted. Prints ONE JSON line:

    python -m bench.floors --variant {bus,zenoh-peer,zenoh-client,pipe} --robots 3 --ticks 3000
"""

from __future__ import annotations

import asyncio
import json
import os
import queue
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

import click

RUN = "bench-floors"
VARIANTS = ("bus", "zenoh-peer", "zenoh-client", "pipe")
WARMUP = 50  # ticks after the first complete one, not counted (routes, caches, allocators warm)
CONNECT_S = 30.0  # every robot answered within this (a loaded host starts processes slowly)
TIMEOUT_S = 600.0  # the whole run, whatever happens (the parent kills what is left)
_FRAME = struct.Struct(">I")
T = TypeVar("T")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def real_messages() -> tuple[bytes, bytes]:
    """A C4 Step (mid-round: an observation and the previous transition) and an ActionMsg,
    encoded as the services send them (the run's real sizes)."""
    from contracts import messages as m
    from contracts.registry import encode
    from shared.config import resolve_config
    from shared.policy.schema import DEFAULT_POLICY, Action
    from shared.robot.agent import start_pose
    from shared.wire import action_msg, observation_msg, transition_msg
    from shared.world.geometry import action_motion
    from shared.world.rollout import Rollout

    cfg = resolve_config("C4")
    slot = cfg.robots[0]
    rollout = Rollout(cfg.world_spec, cfg.goal, cfg.max_ticks, 1, [(slot.robot_id, start_pose(cfg, slot))])
    rid = slot.robot_id
    transition = rollout.step(
        rid, Action.TURN_AND_FORWARD, rollout.policy_motion(rid, Action.TURN_AND_FORWARD, DEFAULT_POLICY)
    )
    rollout.advance_robot(rid)
    obs = rollout.observe(rid)
    step = m.Step(round=1, tick=1, observation=observation_msg(obs), previous=transition_msg(transition))
    from shared.control.types import Choice

    choice = Choice(action=Action.FORWARD, llm_action=Action.FORWARD, epsilon=0.1)
    motion = action_motion(Action.FORWARD, DEFAULT_POLICY, obs.angle_error)
    return encode(step), encode(action_msg(1, 1, (choice, motion)))


def _summary(variant: str, robots: int, ticks: list[float], wall_s: float) -> dict[str, Any]:
    us = sorted(t * 1e6 for t in ticks)
    p90 = us[min(len(us) - 1, int(0.9 * len(us)))]
    return {"variant": variant, "robots": robots, "ticks": len(us),
            "per_tick_us_median": round(statistics.median(us), 1), "per_tick_us_p90": round(p90, 1),
            "wall_s": round(wall_s, 3)}  # fmt: skip


# -- raw zenoh -----------------------------------------------------------------------------------
def _raw_config(mode: str, connect: list[str], listen: list[str], lowlatency: bool) -> Any:
    import zenoh

    conf: dict[str, Any] = {"mode": mode, "scouting": {"multicast": {"enabled": False}}}
    if connect:
        conf["connect"] = {"endpoints": connect}
    if listen:
        conf["listen"] = {"endpoints": listen}
    if lowlatency:
        conf["transport"] = {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}
    return zenoh.Config.from_json5(json.dumps(conf))


def _raw_open(mode: str, connect: list[str], listen: list[str], lowlatency: bool) -> Any:
    import zenoh

    deadline = time.monotonic() + CONNECT_S
    while True:  # a client needs its router up: retried until CONNECT_S
        try:
            return zenoh.open(_raw_config(mode, connect, listen, lowlatency))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def _raw_robot(variant: str, endpoint: str, rid: str, action: bytes) -> None:
    import zenoh

    mode, low = ("peer", True) if variant == "zenoh-peer" else ("client", False)
    session = _raw_open(mode, [endpoint], [], low)
    try:
        sub = session.declare_subscriber(f"{RUN}/robot/{rid}/step")
        pub = session.declare_publisher(
            f"{RUN}/robot/{rid}/action", congestion_control=zenoh.CongestionControl.BLOCK
        )
        while True:  # until the world's empty Step (the parent bounds the whole run)
            payload = sub.recv().payload.to_bytes()
            if not payload:
                return
            pub.put(action)
    finally:
        session.close()


def _raw_world(variant: str, endpoint: str, robots: list[str], step: bytes, ticks: int) -> list[float]:
    import zenoh

    if variant == "zenoh-peer":  # the robots connect to the world: one hop, no router at all
        session = _raw_open("peer", [], [endpoint], True)
    else:
        session = _raw_open("client", [endpoint], [], False)
    try:
        sub = session.declare_subscriber(f"{RUN}/robot/*/action")
        block = zenoh.CongestionControl.BLOCK
        pubs = [
            session.declare_publisher(f"{RUN}/robot/{rid}/step", congestion_control=block) for rid in robots
        ]
        deadline = time.monotonic() + CONNECT_S
        while True:  # warm-up: every robot answers one tick (its subscription is in place)
            for pub in pubs:
                pub.put(step)
            got, until = 0, time.monotonic() + 0.2
            while got < len(robots) and time.monotonic() < until:
                if sub.try_recv() is not None:
                    got += 1
                else:
                    time.sleep(0.001)
            if got == len(robots):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"the robots did not all answer within {CONNECT_S:.0f} s")
        time.sleep(0.2)
        while sub.try_recv() is not None:  # late answers of the warm-up's repeats
            pass
        out = []
        for _ in range(WARMUP + ticks):
            started = time.perf_counter()
            for pub in pubs:
                pub.put(step)
            for _ in robots:
                sub.recv()
            out.append(time.perf_counter() - started)
        for pub in pubs:
            pub.put(b"")
        time.sleep(0.1)  # the stop Steps leave before the session closes
        return out[WARMUP:]
    finally:
        session.close()


def _raw_router(endpoint: str) -> None:
    session = _raw_open("router", [], [endpoint], False)
    try:
        sys.stdin.read()  # until the parent closes our stdin
    finally:
        session.close()


# -- the project's bus ---------------------------------------------------------------------------
async def _bus_robot(endpoint: str, rid: str, key_file: str, action: bytes) -> None:
    """A robot as services/robot/ticks.py rides a round: its loop parked while every Step is
    answered on the Zenoh thread it arrives on, until the Step of round 2 (the world's stop)."""
    from contracts import keys
    from contracts import messages as m
    from contracts.registry import decode
    from services.bus import Hot, Inline, Sample
    from services.bus.signing import load_key
    from services.bus.zenoh_bus import ZenohBus

    bus = await ZenohBus.connect([endpoint], run_key=load_key(key_file), sender=rid)
    sub = bus.subscribe(keys.robot_step(RUN, rid))
    action_key = keys.robot_action(RUN, rid)
    template = decode(action_key, action)

    def stride(tag: str, sample: Sample) -> bool:
        step = sample.message
        if not isinstance(step, m.Step) or step.round != 1:
            return False  # the stop: the loop's
        reply = template.model_copy(update={"round": step.round, "tick": step.tick})
        bus.publish_now(action_key, reply)
        return True

    try:
        inline = Inline(stride)
        with Hot({"steps": sub}, inline):
            if not inline.queued.wait(TIMEOUT_S):  # the parent bounds the whole run
                raise RuntimeError(f"{rid}: no stop Step within {TIMEOUT_S:.0f} s")
        if inline.error is not None:
            raise inline.error
    finally:
        sub.close()
        await bus.close()


async def _bus_world(
    endpoint: str, robots: list[str], step_bytes: bytes, ticks: int, key_file: str
) -> list[float]:
    """As services/world/ticks.py: the robots' subscriptions taken over by an `Inline` inbox; the
    last action of a tick, on the Zenoh thread it arrives on, sends the next tick's Steps."""
    from contracts import keys
    from contracts import messages as m
    from contracts.registry import decode
    from services.bus import Hot, Inline, Sample, taken
    from services.bus.signing import load_key
    from services.bus.zenoh_bus import ZenohBus

    template = decode(keys.robot_step(RUN, robots[0]), step_bytes)
    assert isinstance(template, m.Step)
    bus = await ZenohBus.connect([endpoint], run_key=load_key(key_file), sender="world")
    inbox = {rid: bus.subscribe(keys.robot_action(RUN, rid)) for rid in robots}
    step_keys = {rid: keys.robot_step(RUN, rid) for rid in robots}
    state: dict[str, Any] = {"tick": 0, "waiting": set(), "started": 0.0, "out": [], "last": 0}
    finished = threading.Event()

    def send(k: int) -> None:
        state["tick"], state["waiting"], state["started"] = k, set(robots), time.perf_counter()
        for rid in robots:
            step = m.Step(round=1, tick=k, observation=template.observation, previous=template.previous)
            bus.publish_now(step_keys[rid], step)

    def acted(tag: str, sample: Sample) -> bool:
        msg = sample.message
        if isinstance(msg, m.ActionMsg) and msg.tick == state["tick"] and tag in state["waiting"]:
            state["waiting"].discard(tag)
            if not state["waiting"]:
                state["out"].append(time.perf_counter() - state["started"])
                if state["tick"] < state["last"]:
                    send(state["tick"] + 1)
                else:
                    finished.set()
        return True  # a late repeat of the warm-up: dropped

    def drive(inline: Inline) -> None:
        """Warm-up ticks 1, 2, ... every 0.2 s until one is answered by every robot (the peers have
        found each other), then the counted ones; what `acted` could not take where it arrived
        (the lock was held here) is handled here, as the world's worker does."""
        deadline = time.monotonic() + CONNECT_S
        while not state["out"]:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the robots did not all answer within {CONNECT_S:.0f} s")
            with inline.lock:
                state["last"] = state["tick"] + 1
                send(state["tick"] + 1)
            until = time.monotonic() + 0.2
            while not state["out"] and time.monotonic() < until:
                take(inline, until - time.monotonic())
        with inline.lock:
            finished.clear()
            state["out"], state["last"] = [], state["tick"] + WARMUP + ticks
            send(state["tick"] + 1)
        until = time.monotonic() + TIMEOUT_S
        while not finished.is_set():
            if time.monotonic() > until:
                raise RuntimeError(f"not every tick was answered within {TIMEOUT_S:.0f} s")
            take(inline, 0.1)

    def take(inline: Inline, wait_s: float) -> None:
        try:
            tag, item = inline.get(timeout=max(0.0, wait_s))
        except queue.Empty:
            return
        with inline.lock:
            if inline.error is not None:
                raise inline.error
            sample = taken(item) if tag else None
            if sample is not None:
                acted(tag, sample)
            inline.done(tag)

    try:
        inline = Inline(acted)
        with Hot(dict(inbox), inline):
            await asyncio.to_thread(drive, inline)
        stop = m.Step(round=2, tick=0, observation=None, previous=None)
        for rid in robots:
            await bus.publish(step_keys[rid], stop)
        await asyncio.sleep(0.1)  # the stop Steps leave before the session closes
        return list(state["out"][WARMUP:])
    finally:
        for sub in inbox.values():
            sub.close()
        await bus.close()


def _bus_router(endpoint: str) -> None:
    import threading

    from services.router import run_router

    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    run_router([endpoint], stop)


def _services_loop(main: Coroutine[Any, Any, T]) -> T:
    """Run `main` on the event loop the services run on (services.runtime.loop_factory)."""
    from services.runtime import loop_factory

    with asyncio.Runner(loop_factory=loop_factory()) as runner:
        return runner.run(main)


# -- pipes ---------------------------------------------------------------------------------------
def _read_frame(fd: int) -> bytes:
    head = _read_exactly(fd, _FRAME.size)
    return _read_exactly(fd, _FRAME.unpack(head)[0])


def _read_exactly(fd: int, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = os.read(fd, n - len(data))
        if not chunk:
            raise EOFError("the other end closed its pipe")
        data += chunk
    return data


def _write_frame(fd: int, payload: bytes) -> None:
    os.write(fd, _FRAME.pack(len(payload)) + payload)


def _pipe_robot(read_fd: int, write_fd: int, action: bytes) -> None:
    while True:  # until the world's empty frame (or its end of the pipe closes)
        try:
            if not _read_frame(read_fd):
                return
        except EOFError:
            return
        _write_frame(write_fd, action)


# -- the parent: processes, the world, the JSON line -------------------------------------------------
def run(variant: str, robots: int, ticks: int) -> dict[str, Any]:
    """One floor: start the processes, run the world here, return the summary."""
    started = time.perf_counter()
    step, action = real_messages()
    rids = [f"r{i + 1}" for i in range(robots)]
    here = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    me = [sys.executable, "-m", "bench.floors"]
    from services.bus.signing import create_key_file

    procs: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            if variant == "pipe":
                ends = []
                for rid in rids:
                    to_robot, to_world = os.pipe(), os.pipe()
                    argv = [*me, "--role", "robot", "--rid", rid, "--fds", f"{to_robot[0]},{to_world[1]}",
                            "--variant", variant, "--payload", action.hex()]  # fmt: skip
                    procs.append(subprocess.Popen(argv, env=env, pass_fds=(to_robot[0], to_world[1])))
                    os.close(to_robot[0])
                    os.close(to_world[1])
                    ends.append((to_robot[1], to_world[0]))
                out = []
                for i in range(WARMUP + ticks):
                    t0 = time.perf_counter()
                    for w, _ in ends:
                        _write_frame(w, step)
                    for _, r in ends:
                        _read_frame(r)
                    if i >= WARMUP:
                        out.append(time.perf_counter() - t0)
                for w, r in ends:
                    _write_frame(w, b"")
                    os.close(w)
                    os.close(r)
            else:
                endpoint = f"tcp/127.0.0.1:{_free_port()}"
                key_file = create_key_file(Path(tmp) / "run.key")  # the run key, as a run's launcher makes it
                if variant in ("bus", "zenoh-client"):
                    argv = [*me, "--role", "router", "--variant", variant, "--endpoint", endpoint]
                    procs.append(subprocess.Popen(argv, env=env, stdin=subprocess.PIPE))
                for rid in rids:
                    argv = [*me, "--role", "robot", "--rid", rid, "--variant", variant,
                            "--endpoint", endpoint, "--key-file", str(key_file),
                            "--payload", action.hex()]  # fmt: skip
                    procs.append(subprocess.Popen(argv, env=env))
                if variant == "bus":
                    out = _services_loop(_bus_world(endpoint, rids, step, ticks, str(key_file)))
                else:
                    out = _raw_world(variant, endpoint, rids, step, ticks)
            for proc in procs:
                if proc.stdin is not None:
                    proc.stdin.close()  # the router's signal to stop
            for proc in procs:
                code = proc.wait(30.0)
                if code != 0:
                    raise RuntimeError(f"floor process {proc.args!r} exited {code}")
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(10.0)
    return _summary(variant, robots, out, time.perf_counter() - started)


def every_floor(robots: int, ticks: int) -> dict[str, dict[str, Any]]:
    """Every variant as a whole command of its own (a fresh process each), by variant."""
    here = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    out = {}
    for variant in VARIANTS:
        argv = [sys.executable, "-m", "bench.floors", "--variant", variant, "--robots", str(robots),
                "--ticks", str(ticks)]  # fmt: skip
        done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=TIMEOUT_S, check=True)
        out[variant] = json.loads(done.stdout.strip().splitlines()[-1])
        print(done.stdout.strip(), flush=True)
    return out


@click.command()
@click.option("--variant", type=click.Choice(VARIANTS), required=True)
@click.option("--robots", type=click.IntRange(1, 64), default=3, show_default=True)
@click.option("--ticks", type=click.IntRange(1, 10**7), default=3000, show_default=True)
@click.option("--role", type=click.Choice(["robot", "router"]), default=None, hidden=True)
@click.option("--rid", default="r1", hidden=True)
@click.option("--endpoint", default="", hidden=True)
@click.option("--key-file", default="", hidden=True)
@click.option("--payload", default="", hidden=True)
@click.option("--fds", default="", hidden=True)
def main(variant: str, robots: int, ticks: int, role: str | None, rid: str, endpoint: str, key_file: str,
         payload: str, fds: str) -> None:  # fmt: skip
    """The bare lock-step of one world and N robot processes over one transport (one JSON line)."""
    if role == "router":
        (_bus_router if variant == "bus" else _raw_router)(endpoint)
    elif role == "robot":
        if variant == "pipe":
            read_fd, write_fd = (int(x) for x in fds.split(","))
            _pipe_robot(read_fd, write_fd, bytes.fromhex(payload))
        elif variant == "bus":
            _services_loop(_bus_robot(endpoint, rid, key_file, bytes.fromhex(payload)))
        else:
            _raw_robot(variant, endpoint, rid, bytes.fromhex(payload))
    else:
        print(json.dumps(run(variant, robots, ticks)), flush=True)


if __name__ == "__main__":
    main()
