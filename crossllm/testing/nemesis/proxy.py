"""A small TCP fault proxy between the services and the router (issue #21, item 8).

The services are given `tcp/127.0.0.1:<proxy port>` as their endpoint; every connection they open
is forwarded to the router's. The nemesis then delays, stalls (a partition), heals and resets those
connections through `FaultProxy`'s control methods:

- `delay(ms, jitter_ms)`: every chunk is held `ms` ± `jitter_ms` (uniform, seeded) before it is
  written on, in order (a chunk never overtakes the one read before it);
- `stall(target, seconds)`: no byte moves either way on the target's connections (one process's, or
  all), nor on the connections it opens while stalled; the proxy stops reading once its bounded
  queue is full, so the sender's TCP buffers fill as in a real partition, and an end of stream (the
  router closing after the Zenoh lease) is held in order with the bytes. Every stall has an end time;
  `heal()` ends them all early;
- `reset(conn)`: RST on both sides (SO_LINGER 0, then close): the client's next read is ECONNRESET.

Which connection is whose: the client's (ip, port) as the proxy accepted it is the local address of
one socket in /proc/net/tcp; its inode is held by the pid whose /proc/<pid>/fd links to
`socket:[inode]` (`owner_pids`). The nemesis maps that pid to a service (`observe.service_pids`).

The proxy runs its asyncio loop in a thread of the suite's own process: the control calls are
plain method calls (no control socket, nothing to parse), a run's proxy lives and dies with the
run's poll loop (`stop()` in its `finally`), and `--jobs N` simply runs N proxies on N ports.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import random
import socket
import struct
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

CHUNK = 64 * 1024
QUEUE_CHUNKS = 64  # per direction: at most 4 MiB held before the proxy stops reading
CONTROL_S = 5.0  # a control call that does not come back by then is a broken proxy
T = TypeVar("T")


# -- which process owns a connection ----------------------------------------------------------------
def _hex_addr(host: str, port: int) -> str:
    """/proc/net/tcp's spelling of an IPv4 address: 127.0.0.1:5000 -> 0100007F:1388."""
    packed = struct.unpack("<I", socket.inet_aton(host))[0]
    return f"{packed:08X}:{port:04X}"


def socket_inode(
    local: tuple[str, int], remote: tuple[str, int], table: Path = Path("/proc/net/tcp")
) -> int | None:
    """The inode of the IPv4 TCP socket with that local and remote address, from /proc/net/tcp."""
    want = (_hex_addr(*local), _hex_addr(*remote))
    with contextlib.suppress(OSError):
        for line in table.read_text().splitlines()[1:]:
            cols = line.split()
            if len(cols) > 9 and (cols[1], cols[2]) == want and cols[9] != "0":
                return int(cols[9])
    return None


def pids_holding(inode: int, proc: Path = Path("/proc")) -> list[int]:
    """Every pid with a file descriptor on `socket:[inode]`."""
    link = f"socket:[{inode}]"
    found = []
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            if any(os.readlink(fd) == link for fd in (entry / "fd").iterdir()):
                found.append(int(entry.name))
    return sorted(found)


def owner_pids(client: tuple[str, int], server: tuple[str, int]) -> list[int]:
    """The processes on the client end of a connection the proxy accepted (`client` is its peer
    address, `server` the proxy's listening address)."""
    inode = socket_inode(client, server)
    return pids_holding(inode) if inode is not None else []


# -- the proxy --------------------------------------------------------------------------------------
@dataclass
class Conn:
    """One accepted connection and its upstream twin."""

    id: int
    client: tuple[str, int]
    opened: float
    pids: list[int] | None = None  # resolved on demand (`FaultProxy.connections`)
    closed: bool = False
    reset: bool = False
    bytes_up: int = 0
    bytes_down: int = 0
    flowing: asyncio.Event = field(default_factory=asyncio.Event, repr=False)
    writers: list[asyncio.StreamWriter] = field(default_factory=list, repr=False)


@dataclass
class Stall:
    """A partition: connections of `pids` (None: every connection) hold their bytes until `until`."""

    pids: frozenset[int] | None
    until: float  # monotonic

    def covers(self, conn: Conn) -> bool:
        return self.pids is None or bool(self.pids & set(conn.pids or ()))


class FaultProxy:
    """Forwards 127.0.0.1:`port` to `upstream` and injects faults on command (module doc)."""

    def __init__(self, upstream: tuple[str, int], *, port: int = 0, seed: int = 0) -> None:
        self.upstream, self.port = upstream, port
        self.rng = random.Random(seed)
        self.delay_s, self.jitter_s = 0.0, 0.0
        self.conns: dict[int, Conn] = {}
        self.stalls: list[Stall] = []
        self.accepted = 0
        self._ids = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle (the caller's thread) -------------------------------------------------------------
    def start(self) -> int:
        """Start listening (in a thread of this process); the port."""
        ready = threading.Event()
        self._loop = asyncio.new_event_loop()

        def run() -> None:
            assert self._loop is not None
            asyncio.set_event_loop(self._loop)
            self._server = self._loop.run_until_complete(
                asyncio.start_server(self._accept, "127.0.0.1", self.port)
            )
            self.port = self._server.sockets[0].getsockname()[1]
            ready.set()
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name=f"fault-proxy-{self.upstream[1]}", daemon=True)
        self._thread.start()
        if not ready.wait(CONTROL_S):
            raise RuntimeError("the fault proxy did not start listening")
        return self.port

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def stop(self) -> None:
        """Close the listener and every connection; the thread ends. Safe to call twice."""
        if self._loop is None or self._thread is None:
            return
        with contextlib.suppress(RuntimeError, TimeoutError):
            self._call(self._shutdown())
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(CONTROL_S)
        if not self._thread.is_alive():
            self._loop.close()
        self._loop = self._thread = None

    # -- the control API (the caller's thread) -------------------------------------------------------
    def delay(self, ms: float, jitter_ms: float = 0.0) -> None:
        """Hold every chunk `ms` ± `jitter_ms` from now on (0, 0: no delay); order is preserved."""
        if ms < 0 or jitter_ms < 0 or jitter_ms > ms:
            raise ValueError(f"delay {ms} ms ± {jitter_ms} ms: need 0 <= jitter <= delay")
        self._call_soon(lambda: self._set_delay(ms / 1000, jitter_ms / 1000))

    def stall(self, pids: list[int] | None, seconds: float) -> list[int]:
        """Partition the connections of `pids` (None: all, new ones included) for `seconds`; the ids
        of the connections stalled now."""
        if not 0 < seconds <= 600:
            raise ValueError(f"a stall of {seconds} s: it must end, within 600 s")
        return self._call(self._stall(None if pids is None else frozenset(pids), seconds))

    def heal(self) -> None:
        """End every stall and the delay: held bytes flow on, in order."""
        self._call_soon(self._heal)

    def reset(self, pids: list[int] | None) -> list[int]:
        """RST the connections of `pids` (None: all); the ids reset."""
        return self._call(self._reset(None if pids is None else frozenset(pids)))

    def connections(self, resolve: bool = True) -> list[Conn]:
        """The open connections, with their owner pids when `resolve`."""
        return self._call(self._connections(resolve))

    # -- the loop's side ------------------------------------------------------------------------------
    def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        if self._loop is None:
            coro.close()
            raise RuntimeError("the fault proxy is not running")
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(CONTROL_S)

    def _call_soon(self, fn: Callable[[], None]) -> None:
        if self._loop is None:
            raise RuntimeError("the fault proxy is not running")
        self._loop.call_soon_threadsafe(fn)

    def _set_delay(self, delay_s: float, jitter_s: float) -> None:
        self.delay_s, self.jitter_s = delay_s, jitter_s

    async def _resolve(self, conn: Conn) -> list[int]:
        if conn.pids is None:
            server = ("127.0.0.1", self.port)
            loop = asyncio.get_running_loop()
            conn.pids = await loop.run_in_executor(None, owner_pids, conn.client, server)
        return conn.pids

    async def _connections(self, resolve: bool) -> list[Conn]:
        live = [c for c in self.conns.values() if not c.closed]
        if resolve:
            for conn in live:
                await self._resolve(conn)
        return live

    def _apply_stalls(self) -> None:
        now = time.monotonic()
        self.stalls = [s for s in self.stalls if s.until > now]
        for conn in self.conns.values():
            if any(s.covers(conn) for s in self.stalls):
                conn.flowing.clear()
            else:
                conn.flowing.set()

    async def _stall(self, pids: frozenset[int] | None, seconds: float) -> list[int]:
        if pids is not None:
            for conn in list(self.conns.values()):
                await self._resolve(conn)
        stall = Stall(pids, time.monotonic() + seconds)
        self.stalls.append(stall)
        asyncio.get_running_loop().call_later(seconds, self._apply_stalls)  # the stall's end
        self._apply_stalls()
        return [c.id for c in self.conns.values() if not c.closed and stall.covers(c)]

    def _heal(self) -> None:
        self.stalls.clear()
        self.delay_s = self.jitter_s = 0.0
        self._apply_stalls()

    async def _reset(self, pids: frozenset[int] | None) -> list[int]:
        hit = []
        for conn in [c for c in self.conns.values() if not c.closed]:
            if pids is not None and not pids & set(await self._resolve(conn)):
                continue
            conn.reset = conn.closed = True
            for writer in conn.writers:
                sock = writer.get_extra_info("socket")
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                writer.transport.abort()  # close at once; with linger 0 the kernel sends RST
            conn.flowing.set()
            hit.append(conn.id)
        return hit

    async def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
        for conn in self.conns.values():
            conn.closed = True
            conn.flowing.set()
            for writer in conn.writers:
                writer.transport.abort()
        for task in [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]:
            task.cancel()

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        conn = Conn(next(self._ids), writer.get_extra_info("peername")[:2], time.time())
        self.conns[conn.id] = conn
        if any(s.pids is not None for s in self.stalls):
            await self._resolve(conn)  # a partitioned process's reconnection stays partitioned
        self._apply_stalls()
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.upstream)
        except OSError:
            conn.closed = True
            writer.transport.abort()
            return
        conn.writers = [writer, up_writer]
        await asyncio.gather(
            self._pump(conn, reader, up_writer, up=True), self._pump(conn, up_reader, writer, up=False),
            return_exceptions=True,
        )  # fmt: skip
        conn.closed = True
        for w in conn.writers:
            if conn.reset:
                w.transport.abort()
            else:
                w.close()

    async def _pump(self, conn: Conn, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                    up: bool) -> None:  # fmt: skip
        """One direction: read chunks, hold each for the delay and while stalled, write in order; the
        end of stream is a chunk too (b""), so a close is held like the bytes before it."""
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue(QUEUE_CHUNKS)

        async def read() -> None:
            last = 0.0
            while True:
                try:
                    data = await reader.read(CHUNK)
                except OSError:
                    data = b""
                hold = self.delay_s + self.rng.uniform(-self.jitter_s, self.jitter_s)
                last = max(last, time.monotonic() + max(0.0, hold))  # never before the previous chunk
                await queue.put((last, data))
                if not data:
                    return

        async def write() -> None:
            while True:
                release, data = await queue.get()
                await asyncio.sleep(max(0.0, release - time.monotonic()))
                await conn.flowing.wait()
                if conn.reset:
                    return
                if not data:
                    with contextlib.suppress(OSError):
                        writer.write_eof()
                    return
                writer.write(data)
                if up:
                    conn.bytes_up += len(data)
                else:
                    conn.bytes_down += len(data)
                try:
                    await writer.drain()
                except OSError:
                    return

        reading = asyncio.ensure_future(read())
        try:
            await write()
        finally:
            reading.cancel()
