"""The `view` command (registered in `crossllm.cli` with `main.add_command(view)`)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal as signals
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

import click
from click.core import ParameterSource

from contracts import keys
from services.bus import BusError
from services.bus.credentials import IDENTITY_ENV, SECURE_DIR_ENV, SecureConfigError
from services.options import CONTEXT
from services.ready import READY_FILE_ENV, write_ready_file
from services.runtime import connect_option, setup_logging

log = logging.getLogger("crossllm.view")
LAUNCHER_IDENTITY = "launcher"  # the secure profile's read-only watcher (as `crossllm watch`)


def _run_id(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    if value is None:
        return None
    try:
        return keys.check_chunk(value, "run id")
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from exc


def _server_class() -> type:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn's server, except that SIGINT and SIGTERM only ask it to exit: uvicorn's own
        capture re-raises the signal after its shutdown, which killed the view (143) before the
        bridge closed its Zenoh session. A second signal forces the exit."""

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            loop = asyncio.get_running_loop()
            installed = []
            for sig in (signals.SIGINT, signals.SIGTERM):
                try:
                    loop.add_signal_handler(sig, self._ask_exit)
                    installed.append(sig)
                except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
                    pass
            try:
                yield
            finally:
                for sig in installed:
                    loop.remove_signal_handler(sig)

        def _ask_exit(self) -> None:
            if self.should_exit:
                self.force_exit = True
            self.should_exit = True

    return Server


async def serve_view(run_id: str, connect: list[str], host: str, port: int, log_level: str) -> int:
    """Serve the page and follow the run until SIGINT / SIGTERM (0); 1 when the port cannot be bound,
    2 on a secure-profile settings error."""
    import uvicorn

    from crossllm.view.bridge import Bridge, Signal
    from crossllm.view.server import create_app
    from crossllm.view.state import ViewState

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:  # bound here, so that a port in use is one clear line (and --port 0 picks a free one)
        sock = socket.create_server((host, port), family=family)
    except OSError as exc:
        log.error("view: cannot listen on %s port %d: %s", host, port, exc.strerror or exc)
        return 1
    bound = sock.getsockname()[1]
    url = f"http://{host}:{bound}/"
    click.echo(f"crossllm view: run {run_id} on {url} (Zenoh {', '.join(connect)})", err=True)
    write_ready_file(os.environ.get(READY_FILE_ENV), url=url)  # where a starter that passed port 0 finds it
    state, signal = ViewState(run_id), Signal()
    bridge = Bridge(run_id, connect, state, signal)
    config = uvicorn.Config(create_app(state, signal), host=host, port=port, log_level=log_level.lower(),
                            access_log=False, lifespan="off", timeout_graceful_shutdown=2)  # fmt: skip
    server = _server_class()(config)
    following = asyncio.create_task(bridge.run())
    serving = asyncio.create_task(server.serve(sockets=[sock]))
    done, _ = await asyncio.wait({following, serving}, return_when=asyncio.FIRST_COMPLETED)
    if following in done:  # the bridge only ends on a settings error
        server.should_exit = True
        with contextlib.suppress(BaseException):
            await serving
        failure = following.exception()
        if isinstance(failure, SecureConfigError):
            log.error("%s", failure)
            return 2
        log.error("view: the bridge stopped: %r", failure)
        return 1
    following.cancel()
    with contextlib.suppress(asyncio.CancelledError, BusError):
        await following
    sock.close()
    return 0


@click.command("view", context_settings=CONTEXT)
@click.option("--run-id", envvar="CROSSLLM_RUN_ID", default=None, callback=_run_id,
              help="The run to follow [CROSSLLM_RUN_ID; or --run-dir].")  # fmt: skip
@click.option("--run-dir", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR",
              help="The run in DIR: its run.json names the run id and the run's own Zenoh router"
                   " (--connect wins).")  # fmt: skip
@click.option("--port", type=click.IntRange(0, 65535), default=8080, show_default=True, help="HTTP port.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on (0.0.0.0 in a container).")  # fmt: skip
@connect_option
@click.option("--secure", "secure_dir", type=click.Path(path_type=Path, file_okay=False, exists=True),
              metavar="DIR", help="Connect as the secure profile's read-only 'launcher' identity.",
              )  # fmt: skip
@click.option("--log-level", envvar="CROSSLLM_LOG_LEVEL", default="INFO", show_default=True)
def view(
    run_id: str | None, run_dir: Path | None, port: int, host: str, connect: str, secure_dir: Path | None,
    log_level: str,
) -> None:  # fmt: skip
    """Serve a live page of one run: the world with the goal, every robot's position, heading and
    trail, the round and tick, policies and UCB arms, completion ticks per round, the LLM calls in
    flight and the run's phase. It follows the run id across runs and keeps the final tables after
    a run ends. `GET /health` answers 200 with JSON (a healthcheck), `/state` the whole state,
    `/events` the live stream (Server-Sent Events)."""
    from crossllm.launch import run_connect

    source = click.get_current_context().get_parameter_source("connect")
    try:  # the run's own router from its run directory, unless --connect names one (run_identity)
        targets, found = run_connect(connect, source is not ParameterSource.DEFAULT, run_dir, run_id)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if found is None:
        raise click.UsageError("give --run-id or --run-dir: which run to follow")
    run_id = found
    setup_logging(log_level)
    if secure_dir is not None:
        os.environ[SECURE_DIR_ENV] = str(secure_dir)
        os.environ[IDENTITY_ENV] = LAUNCHER_IDENTITY
    try:
        code = asyncio.run(serve_view(run_id, targets, host, port, log_level))
    except KeyboardInterrupt:
        code = 0
    sys.exit(code)
