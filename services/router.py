"""The router service: a Zenoh router for hosts without zenohd (a Python session in router mode is a
real router). `python -m services.router` (what `crossllm serve router` executes) runs it
until SIGTERM or SIGINT and closes the session on the way out.

With `--secure DIR` (CROSSLLM_SECURE_DIR; a profile of `crossllm secure init`, or its router/
directory) it is the secure profile's router: mTLS listener, usrpwd dictionary, access control
(DIR/router/router.json5); `--listen` must then be tls/. RUST_LOG turns on Zenoh's own log, e.g.
`RUST_LOG=zenoh::net::routing::interceptor::access_control=trace` logs every ACL decision.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from services import health, runtime
from services.bus import BusError
from services.bus.zenoh_bus import DEFAULT_ENDPOINT, SECURE_DIR_ENV, run_router
from services.ready import READY_FILE_ENV, write_ready_file


def serve(listen: Sequence[str], secure_dir: Path | None = None, ready_file: Path | None = None) -> int:
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    def listening(bound: list[str]) -> None:
        write_ready_file(ready_file, endpoints=bound)
        health.mark_up()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    health.beat_in_thread(os.environ.get(health.HEARTBEAT_ENV), stop)
    try:
        run_router(listen, stop, secure_dir, listening)
    except BusError as exc:
        runtime.log.error("%s", exc)
        return runtime.EXIT_FAILED
    return runtime.EXIT_DONE


@click.command(context_settings=runtime.CONTEXT)
@click.option("--listen", envvar="ZENOH_LISTEN", default=DEFAULT_ENDPOINT, show_default=True,
              help="Endpoint(s) to listen on, comma-separated [ZENOH_LISTEN].")  # fmt: skip
@click.option("--secure", "secure_dir", envvar=SECURE_DIR_ENV, default=None,
              type=click.Path(path_type=Path, file_okay=False, exists=True),
              help=f"The secure profile's router: TLS, passwords, ACL [{SECURE_DIR_ENV}].")  # fmt: skip
@click.option("--ready-file", envvar=READY_FILE_ENV, default=None,
              type=click.Path(path_type=Path, dir_okay=False),
              help="Once listening, write the endpoints (ports resolved: port 0 = any free one) "
              f"to this JSON file [{READY_FILE_ENV}].")  # fmt: skip
@runtime.log_option
def main(listen: str, secure_dir: Path | None, ready_file: Path | None, log_level: str) -> None:
    """A Zenoh router (a Python session in router mode)."""
    runtime.setup_logging(log_level)
    sys.exit(serve(runtime.endpoints(listen), secure_dir, ready_file))


if __name__ == "__main__":
    main()
