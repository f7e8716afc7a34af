"""The bus's Subscription behind a real (peer, loopback-only) Zenoh session."""

from __future__ import annotations

import asyncio
import itertools
import socket

import pytest

from contracts import keys
from contracts import messages as m
from tests.helpers import Lost, run_status

RUN = "bus"


def test_fail_on_the_zenoh_bus() -> None:
    """The same Subscription class behind a real (peer, loopback-only) Zenoh session."""
    from services.bus.zenoh_bus import ZenohBus, open_session

    async def scenario() -> None:
        session = await asyncio.to_thread(open_session, "peer", (), ["tcp/127.0.0.1:0"])
        bus = ZenohBus(session, asyncio.get_running_loop())
        try:
            sub = bus.subscribe(keys.world_status(RUN))
            await bus.publish(keys.world_status(RUN), run_status())
            assert isinstance((await sub.get(timeout=5)).message, m.RunStatus)
            waiting = asyncio.create_task(sub.get())
            await asyncio.sleep(0.01)
            sub.fail(Lost("gone"))
            with pytest.raises(Lost):
                await asyncio.wait_for(waiting, 1)
            await bus.publish(keys.world_status(RUN), run_status())
            await asyncio.sleep(0.05)
            with pytest.raises(Lost):
                await sub.get(timeout=1)
        finally:
            await bus.close()

    asyncio.run(scenario())


def test_one_subscription_keeps_the_order_of_its_patterns_across_keys() -> None:
    """One publisher, two keys, one Subscription over both patterns: the samples arrive in the
    order they were put (Zenoh keeps a link's order; the bus must not reorder across the
    subscription's patterns on the way to the loop). zenoh-python's default callbacks each ran on
    their own Python thread per subscriber and reordered ~1 % of such a stream."""
    from services.bus.zenoh_bus import ZenohBus, open_session

    with socket.socket() as probe_socket:  # a free loopback port for the sender to listen on
        probe_socket.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{probe_socket.getsockname()[1]}"
    first, second = keys.robot_step(RUN, "r1"), keys.robot_step(RUN, "r2")
    count = 3000

    async def scenario() -> list[int]:
        loop = asyncio.get_running_loop()
        sender = ZenohBus(await asyncio.to_thread(open_session, "peer", (), [endpoint]), loop)
        receiver = ZenohBus(await asyncio.to_thread(open_session, "peer", [endpoint], ()), loop)
        try:
            sub = receiver.subscribe(first, second)
            probe = m.Step(round=1, tick=0, observation=None, previous=None)
            deadline = loop.time() + 10
            while True:  # until the receiver's subscriptions reached the sender (both keys)
                await sender.publish(first, probe)
                await sender.publish(second, probe)
                try:
                    seen = {(await sub.get(timeout=0.2)).key for _ in range(2)}
                except TimeoutError:
                    seen = set()
                if seen == {first, second}:
                    break
                assert loop.time() < deadline, "the receiver's subscriptions never reached the sender"
            while True:  # drain the probes
                try:
                    await sub.get(timeout=0.3)
                except TimeoutError:
                    break
            for tick in range(1, count + 1):
                key = second if tick % 3 == 0 else first
                await sender.publish(key, m.Step(round=1, tick=tick, observation=None, previous=None))
            got = []
            for _ in range(count):
                sample = (await sub.get(timeout=10)).message
                assert isinstance(sample, m.Step)
                got.append(sample.tick)
            return got
        finally:
            await receiver.close()
            await sender.close()

    got = asyncio.run(scenario())
    backwards = sum(b < a for a, b in itertools.pairwise(got))
    assert got == list(range(1, count + 1)), f"{backwards} steps backwards"
