"""The Zenoh bus: with services/router.py (a router process, which needs nothing else) the only
module that imports `zenoh`.

zenoh-python is synchronous and runs callbacks on its own threads. A subscriber's callback runs
on Zenoh's network thread itself (`_direct`) and only copies the bytes out and hands them to the
service's event loop with `loop.call_soon_threadsafe`: the hand-overs wait in one list, and one
scheduled drain runs all that arrived before it (one wake-up of the loop for a burst, not one per
sample; arrival order kept); the loop verifies, decodes and queues each sample in a bounded
asyncio queue. Messages the lock-step protocol cannot
lose go out with reliable delivery and BLOCK congestion control (DROP lost up to a third of a
burst in our measurements). Every session is closed on every exit path: an unclosed session
keeps the process alive.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import os
import threading
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any

import zenoh

from contracts.messages import Message
from contracts.registry import (
    InvalidMessage,
    decode,
    decode_reply,
    decode_request,
    encode,
    topic_for,
)
from services.bus.core import (
    BusError,
    BusStats,
    Presence,
    PresenceWatch,
    QueryHandler,
    Sample,
    Subscription,
    count_invalid,
)
from services.bus.credentials import (
    Credentials,
    SecureConfigError,
    check_robot_pin,
    credentials_from_env,
    require_tls,
)
from services.bus.peering import peer_listen, session_mode
from services.bus.signing import (
    OPEN_QUERIES,
    PUT,
    QUERY,
    REPLY,
    Kind,
    ReplayWindow,
    RunAuth,
    Signature,
    key_from_env,
)

log = logging.getLogger("crossllm.bus")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
INFLIGHT_BYTES = 256 * 1024 * 1024  # decoded but not yet on the service's loop


def session_config(
    mode: str, connect: Sequence[str] = (), listen: Sequence[str] = (), secure: Credentials | None = None
) -> zenoh.Config:
    """Explicit endpoints, multicast scouting off: nothing is discovered behind our back. With
    `secure`, TLS with the identity's client certificate (mTLS) and its usrpwd credentials."""
    conf: dict[str, Any] = {"mode": mode, "scouting": {"multicast": {"enabled": False}}}
    if connect:
        conf["connect"] = {"endpoints": list(connect)}
    if listen:
        conf["listen"] = {"endpoints": list(listen)}
    if secure is not None:
        if mode != "client":
            raise SecureConfigError(f"the secure profile runs every service as a Zenoh client, not {mode}")
        require_tls(connect, f"identity {secure.identity}")
        conf["transport"] = secure.transport()
    return zenoh.Config.from_json5(json.dumps(conf))


def open_session(
    mode: str, connect: Sequence[str] = (), listen: Sequence[str] = (), secure: Credentials | None = None,
    *, from_env: bool = True,
) -> zenoh.Session:  # fmt: skip
    """A session; a client takes its identity from the environment (credentials_from_env) unless
    `secure` names one or `from_env` is False."""
    if secure is None and from_env and mode != "router":
        secure = credentials_from_env()
    try:
        return zenoh.open(session_config(mode, connect, listen, secure))
    except zenoh.ZError as exc:
        where = ", ".join(connect or listen) or "(no endpoint)"
        who = f" as {secure.identity}" if secure is not None else ""
        raise BusError(f"cannot open a Zenoh {mode} session at {where}{who}: {exc}") from exc


def _open_as(
    mode: str, connect: Sequence[str], listen: Sequence[str], secure: Credentials | None
) -> zenoh.Session:
    return open_session(mode, connect, listen, secure, from_env=False)


@dataclass
class _Declared:
    entity: Any

    def close(self) -> None:
        entity, self.entity = self.entity, None
        if entity is not None:
            with contextlib.suppress(zenoh.ZError):  # the session may already be closed
                entity.undeclare()


def _direct(callback: Callable[[zenoh.Sample], None]) -> Any:
    """Run `callback` on Zenoh's network thread itself (not zenoh-python's default extra Python
    thread: one thread hop and one GIL hand-off less per message). The callback must stay short:
    while it holds the GIL the link is not read (ours copy bytes out and hand over)."""
    return zenoh.handlers.Callback(callback, indirect=False)


def _attachment(carrier: Any) -> bytes | None:
    attachment = carrier.attachment
    return None if attachment is None else bytes(attachment.to_bytes())


class _FromEnv:
    """`ZenohBus.connect(run_key=FROM_ENV)`: the key CROSSLLM_RUN_KEY_FILE points at, if any."""


FROM_ENV = _FromEnv()


async def _as_coroutine(awaitable: Awaitable[Message | None]) -> Message | None:
    return await awaitable


class ZenohBus:
    """A Bus over one Zenoh session (client of a router by default)."""

    network_threads = True  # samples arrive on Zenoh's threads

    def __init__(
        self, session: zenoh.Session, loop: asyncio.AbstractEventLoop, auth: RunAuth | None = None
    ) -> None:
        self.session = session
        self.loop = loop
        self.auth = auth  # None: neither signs nor verifies (no run key)
        self._reply_window = ReplayWindow()
        self.stats = BusStats()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[_Declared] = []
        self._closed = False
        self._inflight = 0  # bytes decoded on Zenoh's threads, not yet queued on the loop
        self._inflight_lock = threading.Lock()
        self._handovers: list[tuple[Callable[..., None], tuple[Any, ...]]] = []  # for the next drain
        self._drain_scheduled = False
        self._handover_lock = threading.RLock()  # re-entered: a drain under it may note a rejection

    @classmethod
    async def connect(
        cls,
        endpoints: Sequence[str] = (DEFAULT_ENDPOINT,),
        mode: str | None = None,
        wait_s: float = 30.0,
        secure: Credentials | None = None,
        run_key: bytes | _FromEnv | None = FROM_ENV,
        sender: str = "",
        reader: bool = False,
    ) -> ZenohBus:
        """Open a session, retrying while the router is not up yet (compose starts in parallel).

        `run_key` (default: the file CROSSLLM_RUN_KEY_FILE names, services.bus.signing) signs
        every message as `sender` and drops what is not signed with it; without a key the bus
        neither signs nor verifies, and says so in one warning line unless it is a `reader`
        (watch, the live view, the launcher's progress: reading needs no key).

        A service (`sender` given, not a `reader`) is a Zenoh peer by default: the world and the
        robots talk over one direct link, the router kept for discovery and for clients; readers,
        the secure profile and everything else are clients (services/bus/peering.py: ZENOH_MODE
        overrides, ZENOH_PEER_LISTEN says where a peer listens).

        `secure` (default: the environment's identity, credentials_from_env) connects over mTLS
        with usrpwd; a settings error (SecureConfigError) is raised at once, not retried, and a
        robot identity must pin its slot (check_robot_pin).
        """
        if secure is None:
            secure = credentials_from_env()
            check_robot_pin(secure)
        try:
            mode = session_mode(
                mode, os.environ, service=bool(sender) and not reader, secure=secure is not None
            )
            listen = peer_listen(endpoints, os.environ) if mode == "peer" else []
        except ValueError as exc:
            raise BusError(str(exc)) from None
        if secure is not None:
            session_config(mode, endpoints, (), secure)  # settings errors now, not after wait_s
        key = key_from_env() if isinstance(run_key, _FromEnv) else run_key  # RunKeyError now, too
        auth = RunAuth.from_key(key, sender or mode) if key is not None else None
        if auth is None and not reader:
            log.warning("no run key (CROSSLLM_RUN_KEY_FILE unset): this process neither signs nor "
                        "verifies messages; anyone who reaches the router can speak for the run")  # fmt: skip
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait_s
        while True:
            try:
                session = await asyncio.to_thread(_open_as, mode, endpoints, listen, secure)
                return cls(session, loop, auth)
            except SecureConfigError:
                raise
            except BusError:
                if loop.time() > deadline:
                    raise
                await asyncio.sleep(0.25)

    # -- the Zenoh -> asyncio hand-over -----------------------------------------------------
    def _hand_over(self, fn: Callable[..., None], *args: Any) -> None:
        """Run `fn(*args)` on the loop (from any thread), after every hand-over queued before it."""
        with self._handover_lock:
            self._handovers.append((fn, args))
            if self._drain_scheduled:
                return  # the drain already scheduled runs this one too
            self._drain_scheduled = True
        try:
            self.loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop closed meanwhile: nobody will read it
            with self._handover_lock:
                self._drain_scheduled = False

    def _drain(self) -> None:
        with self._handover_lock:
            batch, self._handovers = self._handovers, []
            self._drain_scheduled = False
        self._run_handovers(batch)

    def _drain_now(self) -> None:
        """The drain, under the hand-over lock (a subscription switching to a worker thread:
        what came before the switch is queued before anything the network threads route after it)."""
        with self._handover_lock:
            batch, self._handovers = self._handovers, []
            self._run_handovers(batch)

    def _run_handovers(self, batch: list[tuple[Callable[..., None], tuple[Any, ...]]]) -> None:
        for fn, args in batch:
            try:
                fn(*args)
            except Exception as exc:  # as call_soon would: reported, the rest still run
                self.loop.call_exception_handler(
                    {"message": f"bus hand-over {fn!r} failed", "exception": exc}
                )

    # -- pub/sub ----------------------------------------------------------------------------
    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            topic = topic_for(key)
            reliable = topic.reliable if topic else True
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK
                if reliable
                else zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
            )
            self._publishers[key] = pub
        return pub

    def _sign(self, kind: Kind, key: str, payload: bytes) -> bytes | None:
        return None if self.auth is None else self.auth.signer.sign(kind, key, payload)

    async def publish(self, key: str, message: Message) -> None:
        self.publish_now(key, message)

    def publish_now(self, key: str, message: Message) -> None:
        payload = encode(message)
        self._publisher(key).put(payload, attachment=self._sign(PUT, key, payload))

    def _overflowed(self) -> None:
        self.stats.overflow += 1

    def publish_raw(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Put arbitrary bytes on a key (tests of the validation edge), signed by this bus's key
        if it has one, or with exactly `attachment` when given (a forgery, a replay)."""
        self._publisher(key).put(payload, attachment=attachment or self._sign(PUT, key, payload))

    def _verified(
        self, kind: Kind, key: str, payload: bytes, attachment: bytes | None, window: ReplayWindow
    ) -> Signature | bool | None:
        """True without a key (nothing verified), the Signature when it proves the message, or
        None: it did not, and was counted under `unsigned`, `forged` or `replayed`."""
        if self.auth is None:
            return True
        checked = self.auth.verifier.check(kind, key, payload, attachment, window)
        if isinstance(checked, str):
            detail = f"{'an unsigned' if checked == 'unsigned' else 'a ' + checked} message on {key}"
            self._hand_over(self.stats.rejections.note, key, checked, detail)
            return None
        return checked

    def _admit(self, size: int) -> bool:
        """Room for `size` more bytes between Zenoh's threads and the loop (a flood faster than the
        service cannot queue up memory without bound: past INFLIGHT_BYTES samples are dropped)."""
        with self._inflight_lock:
            if self._inflight + size > INFLIGHT_BYTES:
                return False
            self._inflight += size
            return True

    def subscribe(self, *patterns: str) -> Subscription:
        declared = [_Declared(None) for _ in patterns]

        def close() -> None:
            for handle in declared:
                handle.close()

        sub = Subscription(patterns, close, rejections=self.stats.rejections,
                           switch_lock=self._handover_lock, flush=self._drain_now)  # fmt: skip

        def on_sample(sample: zenoh.Sample, window: ReplayWindow) -> None:
            """On Zenoh's network thread (a direct callback): copy the bytes out and hand them
            over, nothing more; the loop verifies and decodes (`receive`), or the worker thread
            that took the subscription over (services/bus/hot.py) does (`checked`)."""
            payload = sample.payload.to_bytes()
            if self.loop.is_closed():
                return
            if not self._admit(len(payload)):
                self._hand_over(self._overflowed)
                return
            args = (str(sample.key_expr), payload, _attachment(sample), window)
            with self._handover_lock:
                if sub.worker is not None:  # straight to the worker: no wake-up of the loop
                    inbox, tag = sub.worker
                    inbox.put((tag, functools.partial(checked, *args, off_loop=True)))
                    return
                self._hand_over(receive, *args)

        def checked(
            key: str, payload: bytes, attachment: bytes | None, window: ReplayWindow, off_loop: bool = False
        ) -> Sample | None:
            with self._inflight_lock:
                self._inflight -= len(payload)
            signed = self._verified(PUT, key, payload, attachment, window)  # before decoding
            if signed is None:
                return None
            try:
                message = decode(key, payload)
            except InvalidMessage as exc:
                if off_loop:  # the counters are the loop's
                    self._hand_over(count_invalid, self.stats, key, exc)
                else:
                    count_invalid(self.stats, key, exc)
                return None
            sender = signed.sender if isinstance(signed, Signature) else ""
            return Sample(key, message, len(payload), sender)

        def receive(key: str, payload: bytes, attachment: bytes | None, window: ReplayWindow) -> None:
            got = checked(key, payload, attachment, window)
            if got is not None and not sub.offer(got):
                self.stats.overflow += 1

        for pattern, handle in zip(patterns, declared, strict=True):
            window = ReplayWindow()  # per Zenoh subscriber: overlapping patterns each get the sample
            callback = functools.partial(on_sample, window=window)
            handle.entity = self.session.declare_subscriber(pattern, _direct(callback))
            self._declared.append(handle)
        return sub

    def capture(self, pattern: str, on_sample: Callable[[str, bytes, bytes | None], None]) -> _Declared:
        """Every sample on `pattern` as it came, undecoded and unverified: (key, payload,
        attachment) on Zenoh's thread (tests of the edge: a genuine sample to replay)."""
        declared = _Declared(
            self.session.declare_subscriber(
                pattern, lambda s: on_sample(str(s.key_expr), s.payload.to_bytes(), _attachment(s))
            )
        )
        self._declared.append(declared)
        return declared

    # -- queries ----------------------------------------------------------------------------
    def serve(self, pattern: str, handler: QueryHandler) -> _Declared:
        """A queryable whose handler runs on the service's loop (single-threaded state)."""

        window = ReplayWindow()

        def on_query(query: zenoh.Query) -> None:
            key = str(query.key_expr)
            try:
                raw = query.payload.to_bytes() if query.payload is not None else None
                payload = b"{}" if raw is None else raw
                attachment = _attachment(query)
                topic = topic_for(key)
                guarded = attachment is not None or topic is None or topic.short not in OPEN_QUERIES
                if guarded and self._verified(QUERY, key, raw or b"", attachment, window) is None:
                    return  # an unauthentic request gets no answer at all (counted)
                request = decode_request(key, payload)
                future = asyncio.run_coroutine_threadsafe(_as_coroutine(handler(key, request)), self.loop)
                reply = future.result(timeout=10.0)
                if reply is not None:
                    body = encode(reply)
                    query.reply(key, body, attachment=self._sign(REPLY, key, body))
            except InvalidMessage as exc:
                self.loop.call_soon_threadsafe(count_invalid, self.stats, key, exc)
                query.reply_err(str(exc).encode())
            except (FutureTimeout, RuntimeError) as exc:
                query.reply_err(f"{key}: handler failed: {exc!r}".encode())
            finally:
                query.drop()

        declared = _Declared(self.session.declare_queryable(pattern, on_query))
        self._declared.append(declared)
        return declared

    async def query(self, key: str, request: Message, timeout: float = 5.0) -> list[Message]:
        topic = topic_for(key)
        if topic is None or topic.reply is None:
            raise BusError(f"{key}: no query is registered for this key")

        def run() -> list[Message]:
            out: list[Message] = []
            for body in self._get(key, encode(request), None, timeout):
                try:
                    out.append(decode_reply(key, body))
                except InvalidMessage as exc:
                    self.loop.call_soon_threadsafe(count_invalid, self.stats, key, exc)
            return out

        return await asyncio.to_thread(run)

    def _get(self, key: str, payload: bytes, attachment: bytes | None, timeout: float) -> list[bytes]:
        """The ok replies' payloads of one query, signed like `publish_raw`; a keyed querier
        keeps only the replies signed with its key (the others are counted)."""
        signature = attachment or self._sign(QUERY, key, payload)
        out: list[bytes] = []
        for reply in self.session.get(key, payload=payload, attachment=signature, timeout=timeout):
            if reply.ok is None:
                continue
            body = reply.ok.payload.to_bytes()
            if self._verified(REPLY, key, body, _attachment(reply.ok), self._reply_window) is not None:
                out.append(body)
        return out

    def query_later(self, key: str, payload: bytes, timeout: float = 5.0) -> Any:
        """Send a query with arbitrary request bytes (signed like `publish_raw`) and return at
        once: Zenoh's reply iterator, complete once `timeout` has passed (the flood's queries)."""
        return self.session.get(
            key, payload=payload, attachment=self._sign(QUERY, key, payload), timeout=timeout
        )

    async def query_raw(
        self, key: str, payload: bytes, timeout: float = 5.0, attachment: bytes | None = None
    ) -> list[bytes]:
        """A query with arbitrary request bytes (tests of the validation edge): the ok replies."""
        return await asyncio.to_thread(self._get, key, payload, attachment, timeout)

    # -- presence ---------------------------------------------------------------------------
    def token(self, key: str) -> _Declared:
        declared = _Declared(self.session.liveliness().declare_token(key))
        self._declared.append(declared)
        return declared

    def watch_presence(self, pattern: str) -> PresenceWatch:
        declared = _Declared(None)
        watch = PresenceWatch(declared.close)

        def on_change(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            if not self.loop.is_closed():
                self.loop.call_soon_threadsafe(watch.queue.put_nowait, Presence(str(sample.key_expr), alive))

        declared.entity = self.session.liveliness().declare_subscriber(pattern, on_change, history=True)
        self._declared.append(declared)
        return watch

    async def alive_now(self, pattern: str, timeout_s: float) -> set[str]:
        def snapshot() -> set[str]:
            try:
                replies = self.session.liveliness().get(pattern, timeout=timeout_s)
                return {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}
            except zenoh.ZError as exc:
                raise BusError(f"no liveliness snapshot of {pattern}: {exc}") from exc

        return await asyncio.to_thread(snapshot)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for declared in self._declared:
            declared.close()
        for pub in self._publishers.values():
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        await asyncio.to_thread(self.session.close)


def router_reachable(endpoint: str, secure: Credentials | None = None) -> bool:
    """True when a router already listens there (a client session opens at once, or fails);
    as `secure` (default: the environment's identity, if any) on a tls/ endpoint."""
    if secure is None and endpoint.startswith("tls/"):
        secure = credentials_from_env()
    try:
        session = open_session("client", [endpoint], secure=secure, from_env=False)
    except BusError:
        return False
    session.close()
    return True


def any_port(endpoint: str) -> bool:
    """`tcp/127.0.0.1:0` (the kernel picks the port) rather than a fixed one."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    return address.rpartition(":")[2] == "0"
