"""The bus's Subscription behind a real (peer, loopback-only) Zenoh session."""

from __future__ import annotations

import asyncio
import itertools
import socket
import time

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


def test_a_worker_taking_a_subscription_over_mid_stream_and_back_loses_and_reorders_nothing() -> None:
    """The world's lock-step worker (services/bus/hot.py Hot) takes its robots' subscriptions over
    while samples stream in, and hands them back while more arrive, again and again: every sample
    reaches exactly one of the loop or the worker, and the stretches joined are the stream in
    order (without the flush of the hand-overs under the switch lock, newer samples overtook
    the ones still on their way to the loop: it failed three runs in three)."""
    from services.bus import Hot, taken
    from services.bus.zenoh_bus import ZenohBus, open_session

    with socket.socket() as probe_socket:
        probe_socket.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{probe_socket.getsockname()[1]}"
    key = keys.robot_action(RUN, "r1")
    count, stretch = 6000, 400

    async def scenario() -> list[list[int]]:
        loop = asyncio.get_running_loop()
        sender = ZenohBus(await asyncio.to_thread(open_session, "peer", (), [endpoint]), loop)
        receiver = ZenohBus(await asyncio.to_thread(open_session, "peer", [endpoint], ()), loop)

        def action(tick: int) -> m.ActionMsg:
            return m.ActionMsg(round=1, tick=tick, action=None, turn_deg=None, forward=None)

        async def on_loop(n: int) -> list[int]:
            return [(await sub.get(timeout=10)).message.tick for _ in range(n)]  # type: ignore[attr-defined]

        async def on_worker(n: int) -> list[int]:
            got = []
            with Hot({"r1": sub}) as hot:
                while len(got) < n:
                    _, item = await asyncio.to_thread(hot.inbox.get, True, 10)
                    sample = taken(item)
                    assert sample is not None
                    got.append(sample.message.tick)  # type: ignore[attr-defined]
            return got

        try:
            sub = receiver.subscribe(key)
            deadline = loop.time() + 10
            while True:  # until the subscription reached the sender
                await sender.publish(key, action(0))
                try:
                    await sub.get(timeout=0.2)
                    break
                except TimeoutError:
                    assert loop.time() < deadline, "the receiver's subscription never reached the sender"
            while True:
                try:
                    await sub.get(timeout=0.3)
                except TimeoutError:
                    break

            def flood() -> None:  # from another thread, paced: it runs on through every switch
                for tick in range(1, count + 1):
                    sender.publish_now(key, action(tick))
                    if tick % 10 == 0:
                        time.sleep(0.0005)

            flooding = asyncio.ensure_future(asyncio.to_thread(flood))
            stretches: list[list[int]] = []
            while sum(map(len, stretches)) < count:
                n = min(stretch, count - sum(map(len, stretches)))
                stretches.append(await (on_worker(n) if len(stretches) % 2 else on_loop(n)))
            await flooding
            return stretches
        finally:
            await receiver.close()
            await sender.close()

    stretches = asyncio.run(scenario())
    assert [tick for part in stretches for tick in part] == list(range(1, count + 1))
    assert len(stretches) == count // stretch
