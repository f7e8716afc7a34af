"""The view's HTTP side: the page, its assets, `/health`, `/state` and the `/events` stream.

A Starlette app served by uvicorn in the same event loop as the bridge. `/events` is Server-Sent
Events: the first event is the whole state, every later one what changed since that browser's last
one (`Cursor.diff`), at most every MIN_INTERVAL_S, with a comment line every KEEPALIVE_S so
proxies keep the connection. A browser's stream awaits its own socket (uvicorn's flow control):
a slow browser slows only its own stream, and what it missed is coalesced into its next event.
At most MAX_CLIENTS streams at once (503 past that). Every asset is a file of this package
(`static/`); the Content-Security-Policy allows nothing from anywhere else.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path

import orjson
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from crossllm.view.bridge import Signal
from crossllm.view.state import Cursor, ViewState

STATIC = Path(__file__).resolve().parent / "static"
MIN_INTERVAL_S = 0.1  # at most 10 events a second per browser
KEEPALIVE_S = 10.0
MAX_CLIENTS = 32
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)


class _Headers:
    """Adds the security headers to every response (no CDN, no inline script, no framing)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                headers += [
                    (b"content-security-policy", CSP.encode()),
                    (b"x-content-type-options", b"nosniff"),
                    (b"referrer-policy", b"no-referrer"),
                ]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


def _json(doc: object, status: int = 200) -> Response:
    return Response(orjson.dumps(doc), status_code=status, media_type="application/json",
                    headers={"cache-control": "no-store"})  # fmt: skip


class Streams:
    """The open `/events` streams (counted, bounded)."""

    def __init__(self, limit: int = MAX_CLIENTS) -> None:
        self.limit = limit
        self.open = 0
        self.served = 0

    async def events(
        self, state: ViewState, signal: Signal, disconnected: Callable[[], Awaitable[bool]],
        clock: Callable[[], float] = time.time, interval_s: float = MIN_INTERVAL_S,
        keepalive_s: float = KEEPALIVE_S,
    ) -> AsyncIterator[bytes]:  # fmt: skip
        """One browser's stream: the whole state, then what changed, as SSE `data:` lines."""
        self.open += 1
        self.served += 1
        cursor = Cursor()
        try:
            yield b"retry: 2000\n\n"
            while True:
                diff = cursor.diff(state, clock())
                if diff is not None:
                    yield b"data: " + orjson.dumps(diff) + b"\n\n"
                    await asyncio.sleep(interval_s)  # coalesce what comes meanwhile
                    if cursor.version != state.version:
                        continue
                if not await signal.wait(keepalive_s):
                    if await disconnected():
                        return
                    yield b": keepalive\n\n"
        finally:
            self.open -= 1


def create_app(state: ViewState, signal: Signal, streams: Streams | None = None) -> Starlette:
    streams = streams or Streams()

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"cache-control": "no-cache"})

    async def health(request: Request) -> Response:
        return JSONResponse({**state.health(), "clients": streams.open})

    async def snapshot(request: Request) -> Response:
        return _json(state.snapshot())

    async def events(request: Request) -> Response:
        if streams.open >= streams.limit:
            return _json({"error": f"{streams.limit} live streams are open already"}, 503)
        body = streams.events(state, signal, request.is_disconnected)
        headers = {"cache-control": "no-store", "x-accel-buffering": "no"}
        return StreamingResponse(body, media_type="text/event-stream", headers=headers)

    app = Starlette(
        routes=[
            Route("/", index),
            Route("/health", health),
            Route("/state", snapshot),
            Route("/events", events),
            Mount("/static", StaticFiles(directory=STATIC), name="static"),
        ]
    )
    app.add_middleware(_Headers)
    return app
