"""`crossllm watch` and `crossllm stop`: follow a run, or ask it to stop, from any machine that
reaches its Zenoh router (as the launcher identity under a secure profile)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click

from crossllm.cli.options import fail
from crossllm.launch import LAUNCHER_IDENTITY
from services.bus.zenoh_bus import IDENTITY_ENV, SECURE_DIR_ENV
from services.runtime import connect_option, endpoints

secure_option = click.option(
    "--secure", "secure_dir", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR",
    help=f"Connect as the secure profile's {LAUNCHER_IDENTITY!r} identity (a profile directory, or"
    f" its {LAUNCHER_IDENTITY}/; else {SECURE_DIR_ENV} and {IDENTITY_ENV}, if set); --connect tls/HOST:PORT.",
)  # fmt: skip


def _as_launcher(secure_dir: Path | None) -> None:
    """This process connects as the launcher identity (read-only watcher, world/stop querier)."""
    if secure_dir is not None:
        os.environ[SECURE_DIR_ENV] = str(secure_dir)
        os.environ[IDENTITY_ENV] = LAUNCHER_IDENTITY


@click.command("watch")
@click.option(
    "--run-id", default=None, help="Only this run (default: every run on the network, until Ctrl-C)."
)
@connect_option
@secure_option
def watch_cmd(run_id: str | None, connect: str, secure_dir: Path | None) -> None:
    """Live per-robot progress of a run, from any machine that reaches the Zenoh router."""
    from crossllm.watch import run_watch

    _as_launcher(secure_dir)
    sys.exit(run_watch(endpoints(connect), run_id, lambda line: click.echo(line)))


@click.command("stop")
@click.option("--run-id", required=True, help="The run to stop (its id, as in `crossllm watch`).")
@connect_option
@click.option(
    "--timeout", type=click.FloatRange(min=0.1), default=10.0, show_default=True, metavar="SECONDS",
    help="How long to wait for the world's answer.",
)  # fmt: skip
@click.option("--reason", default="crossllm stop", show_default=True, help="Recorded by the world.")
@click.option(
    "--run-dir", type=click.Path(path_type=Path, file_okay=False, exists=True), default=None,
    help="The run's directory: its run.key signs the request [else CROSSLLM_RUN_KEY_FILE, else "
    "runs/<run-id>/run.key if present].",
)  # fmt: skip
@secure_option
def stop_cmd(
    run_id: str, connect: str, timeout: float, reason: str, run_dir: Path | None, secure_dir: Path | None
) -> None:
    """Ask a run's world to stop cleanly at the next round commit (resume it later with
    `crossllm run --resume RUN_DIR`). Exit 0 accepted, 1 refused or no answer, 2 bad run id."""
    from contracts import keys
    from crossllm.launch import request_stop
    from crossllm.launch.stop import stop_key
    from services.bus.signing import RunKeyError
    from services.runtime import instance_name

    try:
        key = keys.world_stop(run_id)
    except ValueError as exc:
        fail(str(exc))
    _as_launcher(secure_dir)
    try:
        run_key = stop_key(run_id, run_dir)
    except RunKeyError as exc:
        fail(str(exc))
    requester = f"crossllm-stop-{instance_name()}"
    reply = request_stop(endpoints(connect), run_id, requester, reason, timeout, run_key)
    if reply is None:
        click.echo(f"crossllm: no world answered {key} within {timeout:g} s (via {connect})", err=True)
        sys.exit(1)
    if not reply.accepted:
        click.echo(f"crossllm: the world of run {run_id} refused to stop: {reply.message}", err=True)
        sys.exit(1)
    click.echo(reply.message or f"run {run_id} stops at the next round commit")
