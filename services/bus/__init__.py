"""The transport seam: one small `Bus` interface, an in-memory and a Zenoh implementation.

Services talk only through a Bus. Bytes become validated contract models once, in the adapter
(`contracts.registry.decode`); a sample that fails validation is dropped and counted in the bus's
`Rejections` (per key pattern and reason, with one summary log line at most every 10 s), where
the services count what they reject on protocol grounds too (a stale tick, a duplicate).
Services route the models by type through `Dispatch` (streams), `Subscription.receive` (one
awaited type), `query_handler` (queryables) and `query_typed` (replies), never with isinstance
chains of their own. `Subscription.fail` ends a stream with an error (a participant vanished).

The modules:

    core.py       the interface and what both implementations share (this package's names)
    hot.py        the lock-step's hot path: `Hot` (a worker takes subscriptions over), `Inline`
    memory.py     `MemoryBus` on a `MemoryHub`: one process, for tests and in-process runs
    zenoh_bus.py  `ZenohBus`: with the raw sessions beside it, the only modules that import zenoh
    credentials.py  the secure profile's identity of a process (mTLS files, usrpwd; no zenoh import)
    zenoh_ros.py  `RosSession`: unsigned puts and tokens on rmw_zenoh's keys (the ROS 2 export)
    zenoh_tap.py  raw samples for the recorder and replay; the wire-version check of a joining service
"""

from services.bus.core import (
    Bus,
    BusError,
    Dispatch,
    Handler,
    PresenceWatch,
    Rejections,
    Sample,
    Subscription,
    query_handler,
    query_typed,
    query_until,
    taken,
)
from services.bus.hot import Hot, Inline

__all__ = [
    "Bus",
    "BusError",
    "Dispatch",
    "Handler",
    "Hot",
    "Inline",
    "PresenceWatch",
    "Rejections",
    "Sample",
    "Subscription",
    "query_handler",
    "query_typed",
    "query_until",
    "taken",
]
