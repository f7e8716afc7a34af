"""Per robot-tick cost of each stage of the distributed lock-step, measured in isolation.

World: observe + ObservationMsg, Step, encode, put; robot: decode + validate (on Zenoh's thread),
the hand-over to the loop, Dispatch, the robot's own learn + act (the in-process loop's cost),
ActionMsg + encode + put; world: decode, execute + TransitionMsg. Medians of 5 repetitions of
`--n` calls each (µs per call); the bare round trip through a router is bench/bus.py.

    python -m bench.tick_stages [--n 5000]
"""

from __future__ import annotations

import asyncio
import statistics
import threading
import time
import timeit
from collections.abc import Callable

import click

from contracts import keys
from contracts import messages as m
from contracts.registry import decode, encode
from services.bus import Dispatch, Sample, Subscription
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from shared.policy.schema import DEFAULT_POLICY, Action
from shared.robot.agent import start_pose
from shared.wire import action_msg, observation_msg, transition_msg
from shared.world.rollout import Rollout

RUN = "bench-stages"


def _us(fn: Callable[[], object], n: int) -> float:
    return statistics.median(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6


def _hand_over_us(n: int, batched: bool) -> float:
    """From a foreign thread's callback to the sample in a Subscription on the loop."""

    async def scenario() -> float:
        loop = asyncio.get_running_loop()
        sub = Subscription(("k",), lambda: None)
        step = m.Step(round=1, tick=0, observation=None, previous=None)
        pending: list[Sample] = []
        lock = threading.Lock()
        scheduled = False

        def drain() -> None:
            nonlocal scheduled
            with lock:
                batch, pending[:] = list(pending), []
                scheduled = False
            for sample in batch:
                sub.offer(sample)

        def produce() -> None:
            nonlocal scheduled
            for _ in range(n):
                sample = Sample("k", step, 100)
                if not batched:
                    loop.call_soon_threadsafe(sub.offer, sample)
                    continue
                with lock:
                    pending.append(sample)
                    if scheduled:
                        continue
                    scheduled = True
                loop.call_soon_threadsafe(drain)

        started = time.perf_counter()
        thread = threading.Thread(target=produce)
        thread.start()
        for _ in range(n):
            await sub.get()
        thread.join()
        return (time.perf_counter() - started) / n * 1e6

    return float(asyncio.run(scenario()))


@click.command()
@click.option("--n", type=int, default=5000, show_default=True, help="Calls per stage and repetition.")
def main(n: int) -> None:
    """Per robot-tick stages in isolation (µs per call)."""
    cfg = resolve_config("C4")
    slot = cfg.robots[0]
    rollout = Rollout(cfg.world_spec, cfg.goal, cfg.max_ticks, 1, [(slot.robot_id, start_pose(cfg, slot))])
    rid = slot.robot_id
    obs = observation_msg(rollout.observe(rid))
    transition = rollout.step(rid, Action.FORWARD, rollout.policy_motion(rid, Action.FORWARD, DEFAULT_POLICY))
    prev = transition_msg(transition)
    step = m.Step(round=1, tick=5, observation=obs, previous=prev)
    action = m.ActionMsg(
        round=1, tick=5, action="FORWARD", turn_deg=0.0, forward=1.5, llm_action="FORWARD", epsilon=0.1
    )
    ks, ka = keys.robot_step(RUN, "r1"), keys.robot_action(RUN, "r1")
    bs, ba = encode(step), encode(action)

    async def handler(key: str, message: m.Step) -> None:
        return None

    dispatch = Dispatch[None]("bench").on(m.Step, handler)
    sample = Sample(ks, step, len(bs))

    async def dispatch_n() -> float:
        started = time.perf_counter()
        for _ in range(n):
            await dispatch(sample)
        return (time.perf_counter() - started) / n * 1e6

    in_cfg = resolve_config("C4", overrides=[("rounds", 10)])
    started = time.perf_counter()
    result = run_experiment(in_cfg, StubPolicyWriter(in_cfg.seed), "bench-stages")
    per_step = (time.perf_counter() - started) / len(result.ticks) * 1e6

    rows = [
        ("world", "observe + ObservationMsg", _us(lambda: observation_msg(rollout.observe(rid)), n)),
        ("world", "Step(...) (validated)", _us(lambda: m.Step(round=1, tick=5, observation=obs,
                                                              previous=prev), n)),
        ("world", "encode Step", _us(lambda: encode(step), n)),
        ("robot", "decode + validate Step", _us(lambda: decode(ks, bs), n)),
        ("robot", "hand-over, one call_soon_threadsafe each", _hand_over_us(n, batched=False)),
        ("robot", "hand-over, batched drain", _hand_over_us(n, batched=True)),
        ("robot", "Dispatch (type -> handler)", asyncio.run(dispatch_n())),
        ("robot", "learn + act (in-process C4, per robot step)", per_step),
        ("robot", "action_msg + encode ActionMsg", _us(lambda: encode(action_msg(1, 5, None)), n)),
        ("world", "decode + validate ActionMsg", _us(lambda: decode(ka, ba), n)),
        ("world", "keys of a tick (step key, alive key)",
         _us(lambda: (keys.robot_step(RUN, "r1"), keys.alive(RUN, "robot", "r1")), n)),
        ("world", "TransitionMsg of a step", _us(lambda: transition_msg(transition), n)),
    ]  # fmt: skip
    print(f"\nPer robot-tick stages in isolation (µs per call, median of 5 x {n}):")
    for side, what, us in rows:
        print(f"  {side:<6} {what:<46} {us:8.1f}")


if __name__ == "__main__":
    main()
