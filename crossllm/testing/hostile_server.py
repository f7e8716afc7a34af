"""A hostile OpenAI-compatible server: the HTTP stub's replies, broken on a seeded schedule.

    python -m crossllm.testing.hostile_server --faults all=0.05 --port 8002 --seed 0

It speaks just enough HTTP/1.1 itself (asyncio streams, one request per connection) to break an
exchange in ways an ASGI app cannot: stall, reset the connection (RST), dribble bytes, send a
10 MB body, lie in Content-Length. A request that draws no fault gets the normal stub reply
(`stub_reply` in the OpenAI shape, as `llm_stub.app` serves it).

The fault plan (`FaultPlan.parse("timeout=0.1,http_429=0.05")`, `all=RATE`) gives each kind a
per-attempt probability; the kinds, their variants and what a correct client makes of each are in
`crossllm.testing.hostile`. Every injected fault is counted by kind and variant (`GET /faults`)
and logged per request (`GET /faults/events`, one FaultEvent each), so a campaign can check every
call. `HostileServer` runs it in a thread of this process (tests); `main` as its own process.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, Literal

import click
import orjson

from contracts.http import ATTEMPT_HEADER
from crossllm.testing.hostile import (
    CHUNK,
    CONTENT_VARIANTS,
    DEPTH,
    HOSTILE_KINDS,
    RETRY_AFTER_503_S,
    STATUS_5XX,
    FaultEvent,
    FaultPlan,
    HostileKind,
    content_fault,
    event_to_dict,
    layer_of,
    request_key,
    retry_after_variant,
)
from services.llm_stub.app import BadRequest, authorized, completion_body, parse_chat_request
from shared.llm.stub import stub_reply

MAX_REQUEST_BYTES = 8 * 1024 * 1024
REQUEST_HEAD_TIMEOUT_S = 30.0


class FaultLog:
    """Thread-safe counts and events of one server."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.events: list[FaultEvent] = []
        self.requests = 0
        self.unauthorized = 0
        self.bad_requests = 0
        self.server_errors: list[str] = []

    def add(self, event: FaultEvent) -> None:
        with self._lock:
            self.events.append(event)
            self.requests += 1

    def count(self, what: Literal["unauthorized", "bad_requests"]) -> None:
        with self._lock:
            setattr(self, what, getattr(self, what) + 1)
            self.requests += 1

    def server_error(self, message: str) -> None:
        with self._lock:
            self.server_errors.append(message)

    def snapshot(self) -> list[FaultEvent]:
        with self._lock:
            return list(self.events)

    def counts(self) -> dict[str, Any]:
        events = self.snapshot()
        kinds = Counter(e.kind for e in events if e.kind is not None)
        variants = Counter(f"{e.kind}/{e.variant}" for e in events if e.kind is not None)
        return {
            "requests": self.requests,
            "faults": sum(kinds.values()),
            "by_kind": {kind: kinds.get(kind, 0) for kind in HOSTILE_KINDS},
            "by_variant": dict(sorted(variants.items())),
            "clean": sum(1 for e in events if e.kind is None),
            "unauthorized": self.unauthorized,
            "bad_requests": self.bad_requests,
            "server_errors": len(self.server_errors),
            "server_error_messages": self.server_errors[:20],
        }


# -- bodies -------------------------------------------------------------------------------------
def _completion_bytes(body: dict[str, Any], content: str) -> bytes:
    doc = {**body, "choices": [{**body["choices"][0], "message": {"role": "assistant", "content": content}}]}
    return orjson.dumps(doc)


def _head(status: int, reason: str, headers: Sequence[tuple[str, str]]) -> bytes:
    lines = [f"HTTP/1.1 {status} {reason}", *(f"{k}: {v}" for k, v in headers), "Connection: close", "", ""]
    return "\r\n".join(lines).encode("latin-1")


def _json_head(status: int, reason: str, length: int, extra: Sequence[tuple[str, str]] = ()) -> bytes:
    return _head(
        status, reason, [("Content-Type", "application/json"), ("Content-Length", str(length)), *extra]
    )


def _error_body(message: str, kind: str) -> bytes:
    return orjson.dumps({"error": {"message": message, "type": kind, "param": None, "code": None}})


REASONS = {200: "OK", 400: "Bad Request", 401: "Unauthorized", 404: "Not Found", 413: "Payload Too Large",
           429: "Too Many Requests", 500: "Internal Server Error", 502: "Bad Gateway",
           503: "Service Unavailable", 504: "Gateway Timeout"}  # fmt: skip


class HostileServer:
    """The hostile server on its own event loop in a daemon thread (`start`, `stop`, `base_url`)."""

    def __init__(
        self,
        plan: FaultPlan,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        stub_seed: int = 0,
        api_key: str | None = None,
    ) -> None:
        self.plan = plan
        self.host, self.port = host, port
        self.stub_seed = stub_seed
        self._api_key = api_key
        self.log = FaultLog()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._ready = threading.Event()
        self._error: BaseException | None = None

    def __repr__(self) -> str:
        return f"HostileServer({self.host}:{self.port}, rates={dict(self.plan.rates)})"

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}/v1"

    # -- lifecycle --
    def start(self, timeout_s: float = 10.0) -> str:
        self._thread = threading.Thread(target=self._run, name="hostile-llm", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s) or self._error is not None:
            raise RuntimeError(f"hostile LLM server on {self.host}:{self.port} did not start: {self._error}")
        return self.base_url

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._serve, self.host, self.port, reuse_address=True, limit=256 * 1024)
            )
            self.port = self._server.sockets[0].getsockname()[1]
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    def stop(self, timeout_s: float = 10.0) -> None:
        loop, server = self._loop, self._server
        if loop is None or server is None or loop.is_closed():
            return

        async def shutdown() -> None:
            server.close()
            for task in list(self._tasks):
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            loop.stop()

        asyncio.run_coroutine_threadsafe(shutdown(), loop)
        if self._thread is not None:
            self._thread.join(timeout_s)

    def __enter__(self) -> HostileServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- one connection --
    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        try:
            await self._exchange(reader, writer)
        except (
            ConnectionError,
            OSError,
            asyncio.IncompleteReadError,
            asyncio.LimitOverrunError,
            TimeoutError,
        ):
            pass  # the client went away (as it should, from a stall or a dribble)
        except asyncio.CancelledError:
            pass  # stop(): the server is shutting down
        except Exception as exc:  # a bug of this server: counted, never silent
            self.log.server_error(f"{type(exc).__name__}: {exc}")
        finally:
            self._tasks.discard(task)
            with contextlib.suppress(Exception):
                writer.close()

    async def _exchange(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_HEAD_TIMEOUT_S)
        request_line, *lines = head.decode("latin-1").split("\r\n")
        method, target, _ = [*request_line.split(" ", 2), "", ""][:3]
        headers = {}
        for line in lines:
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        try:
            length = int(headers.get("content-length", "0"))
        except ValueError:
            length = -1
        if not 0 <= length <= MAX_REQUEST_BYTES:
            await self._send(
                writer, 413, _error_body("request body too large or unreadable", "invalid_request_error")
            )
            return
        body = await reader.readexactly(length) if length else b""
        path = target.split("?", 1)[0]
        if method == "GET" and path in ("/faults", "/v1/faults"):
            await self._send(writer, 200, orjson.dumps(self.log.counts()))
        elif method == "GET" and path in ("/faults/events", "/v1/faults/events"):
            # stdlib json: a Retry-After of 1e999 is Infinity there (orjson would write null)
            events = [event_to_dict(e) for e in self.log.snapshot()]
            await self._send(writer, 200, json.dumps(events).encode())
        elif method == "GET" and path in ("/health", "/healthz"):
            await self._send(writer, 200, b'{"status":"ok"}')
        elif method == "POST" and path == "/v1/chat/completions":
            await self._chat(writer, headers, body)
        else:
            await self._send(writer, 404, _error_body(f"{method} {path}: not found", "not_found_error"))

    async def _send(
        self, writer: asyncio.StreamWriter, status: int, body: bytes, extra: Sequence[tuple[str, str]] = ()
    ) -> None:
        writer.write(_json_head(status, REASONS.get(status, "Error"), len(body), extra) + body)
        await writer.drain()

    async def _chat(self, writer: asyncio.StreamWriter, headers: Mapping[str, str], raw: bytes) -> None:
        if self._api_key is not None and not authorized(headers.get("authorization"), self._api_key):
            self.log.count("unauthorized")
            await self._send(writer, 401, _error_body("Incorrect API key provided.", "invalid_request_error"))
            return
        try:
            chat = parse_chat_request(raw)
            attempt = int(headers.get(ATTEMPT_HEADER, "0"))
        except (BadRequest, ValueError) as exc:
            self.log.count("bad_requests")
            await self._send(writer, 400, _error_body(str(exc), "invalid_request_error"))
            return
        if chat.stream:  # its faults break whole bodies; a stream would need faults of its own
            self.log.count("bad_requests")
            message = "'stream' must be false: the hostile server answers whole bodies only"
            await self._send(writer, 400, _error_body(message, "invalid_request_error"))
            return
        seed = self.stub_seed if chat.seed is None else chat.seed
        key = request_key(chat.seed, chat.model, chat.messages)
        picked = self.plan.pick(key, attempt)
        kind, variant = picked if picked is not None else (None, 0)
        now = time.time()
        retry_after: float | None = None
        if kind == "http_429":
            retry_after = retry_after_variant(variant, now)[1]
        elif kind == "http_5xx" and STATUS_5XX[variant] == 503:
            retry_after = RETRY_AFTER_503_S
        self.log.add(
            FaultEvent(
                key=key, model=chat.model, attempt=attempt, kind=kind, variant=variant,
                layer=layer_of(kind, variant) if kind else None,
                parsed=CONTENT_VARIANTS.get((kind, variant)) if kind else None,
                retry_after_s=retry_after, at=time.monotonic(),
            )
        )  # fmt: skip
        completion = completion_body(chat, seed, stub_reply(seed, chat.model, chat.messages))
        if kind is None:
            await self._send(writer, 200, orjson.dumps(completion))
        elif layer_of(kind, variant) == "content":
            await self._send(writer, 200, _completion_bytes(completion, content_fault(kind, variant)))
        else:
            await self._transport_fault(writer, kind, variant, completion, now)

    async def _transport_fault(
        self,
        writer: asyncio.StreamWriter,
        kind: HostileKind,
        variant: int,
        completion: dict[str, Any],
        now: float,
    ) -> None:
        plan = self.plan
        good = orjson.dumps(completion)
        if kind == "timeout":
            if variant == 1:  # headers, then nothing
                writer.write(_json_head(200, "OK", len(good)))
                await writer.drain()
            await asyncio.sleep(plan.stall_s)
        elif kind == "reset":
            if variant == 1:
                writer.write(b"HTTP/1.1 200 OK\r\nContent-Ty")
            elif variant == 2:
                writer.write(_json_head(200, "OK", len(good)) + good[: len(good) // 2])
            await writer.drain()
            _reset(writer)
        elif kind == "http_5xx":
            status = STATUS_5XX[variant]
            extra = [("Retry-After", f"{RETRY_AFTER_503_S:g}")] if status == 503 else []
            body = (
                b"<html><body><h1>502 Bad Gateway</h1></body></html>"
                if status == 502
                else _error_body("upstream model crashed (injected)", "server_error")
            )
            await self._send(writer, status, body, extra)
        elif kind == "http_429":
            header = retry_after_variant(variant, now)[0]
            await self._send(
                writer,
                429,
                _error_body("rate limit reached (injected)", "rate_limit_error"),
                list(header.items()),
            )
        elif kind == "truncated":
            cut = good[:-7] if variant == 0 else good[: len(good) // 2]
            await self._send(writer, 200, cut)
        elif kind == "huge_body":
            await self._huge(writer, variant)
        elif kind == "dribble":
            await self._dribble(writer, variant, good)
        elif kind == "non_utf8":
            if variant == 0:
                text = completion["choices"][0]["message"]["content"]
                body = good.replace(orjson.dumps(text)[1:-1], b"caf\xe9 \xff\xfe policy", 1)
            else:
                body = b"\xff\xfe" + good.decode("utf-8").encode("utf-16-le")
            await self._send(writer, 200, body)
        elif kind == "nan":
            usage = (
                b'"usage":{"prompt_tokens":NaN,"completion_tokens":1}'
                if variant == 0
                else (b'"usage":{"prompt_tokens":1,"completion_tokens":1e999}')
            )
            await self._send(writer, 200, _with_usage(good, usage))
        elif kind == "deep":  # variant 0: 10,000-deep nesting in the body itself
            await self._send(writer, 200, _with_usage(good, b'"usage":' + b"[" * DEPTH + b"]" * DEPTH))
        elif kind == "not_policy":  # variant 0: valid JSON, not a chat completion
            await self._send(writer, 200, b'{"object":"list","data":[{"id":"not-a-completion"}]}')
        else:
            raise AssertionError(f"{kind}/{variant} is not a transport fault")

    async def _huge(self, writer: asyncio.StreamWriter, variant: int) -> None:
        prefix = b'{"choices":[{"index":0,"message":{"role":"assistant","content":"'
        suffix = b'"},"finish_reason":"stop"}]}'
        filler = b"A" * CHUNK
        size = self.plan.huge_bytes
        count = max(1, (size - len(prefix) - len(suffix)) // CHUNK)
        total = len(prefix) + count * CHUNK + len(suffix)
        if variant == 0:  # an honest Content-Length of 10 MB
            writer.write(_json_head(200, "OK", total) + prefix)
        elif variant == 1:  # chunked: the size is only known by reading
            writer.write(
                _head(200, "OK", [("Content-Type", "application/json"), ("Transfer-Encoding", "chunked")])
            )
        else:  # neither: the body ends when the connection closes
            writer.write(_head(200, "OK", [("Content-Type", "application/json")]) + prefix)
        parts = [filler] * count + [suffix]
        if variant == 1:
            parts = [prefix, *parts]
        for part in parts:
            writer.write(b"%x\r\n%s\r\n" % (len(part), part) if variant == 1 else part)
            await writer.drain()
        if variant == 1:
            writer.write(b"0\r\n\r\n")
            await writer.drain()

    async def _dribble(self, writer: asyncio.StreamWriter, variant: int, good: bytes) -> None:
        head = _json_head(200, "OK", len(good))
        data = head + good
        start = 0 if variant == 1 else len(head)  # variant 1 dribbles the headers too
        if start:
            writer.write(head)
            await writer.drain()
        deadline = time.monotonic() + self.plan.dribble_max_s
        for i in range(start, len(data)):
            if time.monotonic() > deadline:
                break
            writer.write(data[i : i + 1])
            await writer.drain()
            await asyncio.sleep(self.plan.dribble_gap_s)


def _with_usage(good: bytes, usage: bytes) -> bytes:
    start = good.index(b'"usage":')
    return good[:start] + usage + b"}"


def _reset(writer: asyncio.StreamWriter) -> None:
    """Close with a TCP RST (SO_LINGER 0) instead of a FIN."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


@contextmanager
def hostile_server(plan: FaultPlan, **options: Any) -> Iterator[HostileServer]:
    """A started HostileServer on a free loopback port (stopped afterwards)."""
    server = HostileServer(plan, **options)
    server.start()
    try:
        yield server
    finally:
        server.stop()


@click.command()
@click.option(
    "--faults", default="all=0.05", show_default=True, help="Fault plan: KIND=RATE,... or all=RATE."
)
@click.option("--seed", default=0, show_default=True, help="Plan seed (which attempts break, and how).")
@click.option("--stub-seed", default=0, show_default=True, help="Stub seed for requests without one.")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=8002, show_default=True)
@click.option("--stall-s", default=3.0, show_default=True, help="How long a `timeout` fault stalls.")
@click.option("--dribble-gap-s", default=0.1, show_default=True, help="Gap between dribbled bytes.")
def main(
    faults: str, seed: int, stub_seed: int, host: str, port: int, stall_s: float, dribble_gap_s: float
) -> None:
    """Serve the hostile LLM until SIGINT or SIGTERM; GET /faults reports what it injected. A
    bearer key to require comes from STUB_API_KEY (never from the command line)."""
    plan = FaultPlan.parse(faults, seed=seed, stall_s=stall_s, dribble_gap_s=dribble_gap_s)
    server = HostileServer(
        plan, host=host, port=port, stub_seed=stub_seed, api_key=os.environ.get("STUB_API_KEY") or None
    )
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    click.echo(f"hostile LLM serving {server.start()} ({faults})")
    try:
        done.wait()
    finally:
        server.stop()
        click.echo(json.dumps(server.log.counts()))


if __name__ == "__main__":
    main()
