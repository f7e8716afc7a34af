"""A raw Zenoh session for the ROS 2 export (services/ros2_bridge): puts with attachments and
liveliness tokens on keys outside the run's `crossllm/...` space.

This is not a Bus: nothing here is signed, validated or subscribed to. The ROS 2 side reads what
rmw_zenoh would have written (shared/ros2.py builds the keys, tokens and attachments) and cannot
write anything the run reads back. The session is opened with zenoh_bus's helpers (multicast
scouting off, explicit endpoints), in client mode to the run's router, and closed on every exit
path by `close` (an unclosed session keeps the process alive).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from typing import Any

import zenoh

from services.bus.core import BusError
from services.bus.zenoh_bus import open_session


class RosSession:
    """A session the ROS 2 graph sees as one rmw_zenoh context (its zid names its tokens)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.zid = str(session.info.zid())
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._tokens: list[Any] = []
        self._closed = False

    @classmethod
    async def connect(cls, endpoints: Sequence[str], wait_s: float = 30.0) -> RosSession:
        """Open a client session to the router at `endpoints`, retrying for up to `wait_s`."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait_s
        while True:
            try:
                session = await asyncio.to_thread(open_session, "client", endpoints, (), None, from_env=False)
                return cls(session)
            except BusError:
                if loop.time() > deadline:
                    raise
                await asyncio.sleep(0.25)

    def token(self, key: str) -> None:
        """Declare a liveliness token (it goes with the session, or at `close`)."""
        self._tokens.append(self.session.liveliness().declare_token(key))

    def declare(self, key: str) -> None:
        """A publisher on `key`: reliable, BLOCK (a ROS 2 subscriber sees every pose, in order)."""
        if key not in self._publishers:
            self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )

    def put(self, key: str, payload: bytes, attachment: bytes) -> None:
        self._publishers[key].put(payload, attachment=attachment)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for entity in [*self._tokens, *self._publishers.values()]:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        await asyncio.to_thread(self.session.close)
