"""Running the stub server: `serve` (blocking, for the CLI and `python -m services.llm_stub`) and
`background_server` (a thread on a free loopback port, for tests and in-process distributed runs)."""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import uvicorn

from services import health
from services.llm_stub.app import create_app
from services.llm_stub.settings import StubServerSettings
from services.llm_stub.streaming import StreamCut
from services.options import settings_command
from services.ready import READY_FILE_ENV, write_ready_file


class _QuietStreamCuts(logging.Filter):
    """Drop uvicorn's traceback for a stream the stub cut on purpose (a `malformed` fault): the
    connection drop is the fault, not a failure of the server."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.exc_info and isinstance(record.exc_info[1], StreamCut))


def _config(settings: StubServerSettings, graceful_s: int | None) -> uvicorn.Config:
    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level="warning",
        lifespan="off",
        timeout_graceful_shutdown=graceful_s,
    )
    errors = logging.getLogger("uvicorn.error")  # configured by uvicorn.Config just above
    if not any(isinstance(f, _QuietStreamCuts) for f in errors.filters):
        errors.addFilter(_QuietStreamCuts())
    return config


def _listen(settings: StubServerSettings) -> socket.socket:
    """The listening socket on settings.host:settings.port (port 0: a free one, picked here)."""
    family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    try:
        return socket.create_server((settings.host, settings.port), family=family)
    except OSError as exc:
        raise SystemExit(
            f"llm-stub: cannot listen on {settings.host} port {settings.port}: {exc.strerror or exc}"
        ) from exc


def serve(settings: StubServerSettings, ready_file: str | None = None) -> None:
    """Serve the stub on settings.host:settings.port until interrupted (Ctrl-C / SIGTERM). The
    socket is bound (and listening) before the URL is printed and written to `ready_file`
    (CROSSLLM_READY_FILE), so a starter that passed port 0 learns the port the kernel picked."""
    sock = _listen(settings)
    host, port = sock.getsockname()[:2]
    url = f"http://{host}:{port}/v1"
    print(f"stub LLM serving {url}", flush=True)
    write_ready_file(ready_file, url=url)
    health.mark_up()
    try:
        asyncio.run(_serving(uvicorn.Server(_config(settings, graceful_s=5)), sock))
    finally:
        sock.close()


async def _serving(server: uvicorn.Server, sock: socket.socket) -> None:
    """uvicorn's server beside the heartbeat its starter may have asked for (services/health.py):
    the server's event loop touches the file, so a blocked or stopped stub stops beating."""
    beat = asyncio.ensure_future(health.heartbeat(os.environ.get(health.HEARTBEAT_ENV)))
    try:
        await server.serve(sockets=[sock])
    finally:
        beat.cancel()
        await asyncio.gather(beat, return_exceptions=True)


@contextmanager
def background_server(settings: StubServerSettings, *, start_timeout_s: float = 10.0) -> Iterator[str]:
    """Run the stub in a daemon thread and yield its base URL (`http://host:port/v1`).

    With settings.port = 0 a free port is picked. On exit the server stops accepting, in-flight
    requests get at most a second to finish, and the thread is joined.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((settings.host, settings.port))
    host, port = sock.getsockname()[:2]
    server = uvicorn.Server(_config(settings, graceful_s=1))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="llm-stub", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + start_timeout_s
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"stub LLM server on {host}:{port} did not start")
            time.sleep(0.01)
        yield f"http://{host}:{port}/v1"
    finally:
        server.should_exit = True
        thread.join(timeout=start_timeout_s)
        sock.close()


@settings_command(StubServerSettings, env_only=["api_key"], name="llm-stub")
def main(settings: StubServerSettings) -> None:
    """The OpenAI-compatible stub LLM: serves until interrupted. Every option also reads from its
    STUB_* environment variable (compose and Kubernetes set those); a required API key comes from
    STUB_API_KEY or from a file (STUB_API_KEY_FILE), never from the command line."""
    serve(settings, os.environ.get(READY_FILE_ENV))
