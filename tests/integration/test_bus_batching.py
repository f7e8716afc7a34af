"""The Zenoh -> asyncio hand-over: one drain runs every sample that arrived before it, in order;
a burst wakes the loop fewer times than it has samples; invalid samples are counted in place; a
failing hand-over does not lose the ones after it. Real router, real sessions."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable

from contracts import keys
from contracts import messages as m
from services.bus import Sample, Subscription
from services.bus.zenoh_bus import ZenohBus

OBS = m.ObservationMsg(x=1.0, y=2.0, heading=3.0, distance=4.0, angle_error=5.0)


def _step(tick: int) -> m.Step:
    return m.Step(round=1, tick=tick, observation=OBS, previous=None)


async def until_routed(sender: ZenohBus, sub: Subscription, key: str, timeout_s: float = 30.0) -> None:
    """Publish probes (round 99) until one arrives: the subscription has reached the router. No fixed
    sleep, which a loaded machine can outlast."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        await sender.publish(key, m.Step(round=99, tick=0, observation=OBS, previous=None))
        try:
            await sub.get(0.2)
            return
        except TimeoutError:
            if loop.time() > deadline:
                raise AssertionError(
                    f"no probe on {key} came through the router within {timeout_s:g} s"
                ) from None


def test_a_burst_arrives_complete_and_in_order_with_fewer_wakeups(
    zenoh_router: str, unique_run_id: Callable[[str], str]
) -> None:
    run = unique_run_id("batching")
    key = keys.robot_step(run, "r1")
    n = 400

    async def scenario() -> tuple[list[int], int, int]:
        sender = await ZenohBus.connect([zenoh_router])
        receiver = await ZenohBus.connect([zenoh_router])
        drains = 0
        drain = receiver._drain

        def counted() -> None:
            nonlocal drains
            drains += 1
            drain()

        receiver._drain = counted  # type: ignore[method-assign]
        sub = receiver.subscribe(key)
        try:
            await until_routed(sender, sub, key)
            drains = 0
            for tick in range(n):
                await sender.publish(key, _step(tick))
                if tick == n // 2:
                    sender.publish_raw(key, b'{"round": 0}')  # invalid: counted, not queued
            ticks = []
            while len(ticks) < n:
                sample = await sub.get(10.0)
                assert isinstance(sample.message, m.Step)
                if sample.message.round != 99:  # a late probe
                    ticks.append(sample.message.tick)
            await asyncio.sleep(0.2)
            return ticks, drains, receiver.stats.invalid
        finally:
            sub.close()
            await sender.close()
            await receiver.close()

    ticks, drains, invalid = asyncio.run(scenario())
    assert ticks == list(range(400))
    assert invalid == 1
    assert 1 <= drains < 400 + 1  # the sender never awaits the loop between puts: samples pile up


def test_hand_overs_from_threads_run_in_order_and_survive_a_failing_one() -> None:
    async def scenario() -> tuple[list[int], list[str]]:
        loop = asyncio.get_running_loop()
        bus = ZenohBus.__new__(ZenohBus)  # no session: only the hand-over machinery
        ZenohBus.__init__(bus, None, loop)  # type: ignore[arg-type]
        seen: list[int] = []
        errors: list[str] = []
        loop.set_exception_handler(lambda _loop, ctx: errors.append(str(ctx["exception"])))

        def fail(_: int) -> None:
            raise ValueError("boom")

        def producer() -> None:
            for i in range(1000):
                bus._hand_over(fail if i == 500 else seen.append, i)

        thread = threading.Thread(target=producer)
        thread.start()
        await asyncio.to_thread(thread.join, 10)
        await asyncio.sleep(0.05)
        return seen, errors

    seen, errors = asyncio.run(scenario())
    assert seen == [i for i in range(1000) if i != 500]
    assert errors == ["boom"]


def test_get_takes_a_queued_sample_without_waiting() -> None:
    async def scenario() -> int:
        from services.bus import Subscription

        sub = Subscription(("k",), lambda: None)
        assert sub.offer(Sample("k", _step(7), 10))
        sample = await sub.get(0.0)  # a zero timeout still returns what is already queued
        assert sub.queued_bytes == 0
        assert isinstance(sample.message, m.Step)
        return sample.message.tick

    assert asyncio.run(scenario()) == 7
