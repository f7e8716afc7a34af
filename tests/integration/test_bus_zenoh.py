"""The bus's Subscription behind a real (peer, loopback-only) Zenoh session."""

from __future__ import annotations

import asyncio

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
