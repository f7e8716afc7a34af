"""Stopping a run from outside: a StopRequest to its world, which stops at the next round commit
(`crossllm stop`, and the launcher's first Ctrl-C)."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

from contracts import keys
from contracts import messages as m
from services.bus import BusError, query_typed
from services.bus.zenoh_bus import Credentials, ZenohBus

STOP_QUERY_S = 10.0
"""How long Ctrl-C's stop request waits for the world's answer."""


async def ask_world_to_stop(
    endpoints: Sequence[str], run_id: str, requester: str, reason: str, timeout_s: float,
    secure: Credentials | None = None,
) -> m.StopReply | None:  # fmt: skip
    """Send StopRequest on `keys.world_stop(run_id)` until the world answers (an accepting reply
    preferred) or `timeout_s` passes (None: no world answered)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    key = keys.world_stop(run_id)
    request = m.StopRequest(requester=requester, reason=reason)
    try:
        bus = await ZenohBus.connect(endpoints, wait_s=timeout_s, secure=secure)
    except BusError:
        return None
    try:
        while (remaining := deadline - loop.time()) > 0:
            replies = await query_typed(bus, key, request, m.StopReply, timeout=min(2.0, remaining))
            if replies:
                return next((r for r in replies if r.accepted), replies[0])
            await asyncio.sleep(min(0.2, max(0.0, deadline - loop.time())))
        return None
    finally:
        await bus.close()


def request_stop(
    endpoints: Sequence[str], run_id: str, requester: str, reason: str = "", timeout_s: float = 10.0
) -> m.StopReply | None:
    """`crossllm stop`: `ask_world_to_stop` from synchronous code."""
    return asyncio.run(ask_world_to_stop(endpoints, run_id, requester, reason, timeout_s))
