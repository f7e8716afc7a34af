"""`crossllm watch` and `crossllm stop`: follow a run, or ask it to stop, from any machine that
reaches its Zenoh router (as the launcher identity under a secure profile)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click

from crossllm.cli.options import fail
from crossllm.launch import LAUNCHER_IDENTITY
from services.bus.credentials import IDENTITY_ENV, SECURE_DIR_ENV
from services.runtime import connect_option

secure_option = click.option(
    "--secure", "secure_dir", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR",
    help=f"Connect as the secure profile's {LAUNCHER_IDENTITY!r} identity (a profile directory, or"
    f" its {LAUNCHER_IDENTITY}/; else {SECURE_DIR_ENV} and {IDENTITY_ENV}, if set); --connect tls/HOST:PORT.",
)  # fmt: skip


run_dir_option = click.option(
    "--run-dir", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR",
    help="The run in DIR: its run.json names the run id and the run's own Zenoh router (--connect wins).",
)  # fmt: skip


def _connect_to(connect: str, run_dir: Path | None, run_id: str | None) -> tuple[list[str], str | None]:
    """The endpoints and run id this command uses (`crossllm.launch.run_connect`): an explicit
    --connect or ZENOH_CONNECT, else the run's own router from its run directory (--run-dir, or
    runs/<run-id>/), else the shared default. Exit 2 on a bad endpoint or run directory."""
    from crossllm.launch import run_connect

    source = click.get_current_context().get_parameter_source("connect")
    explicit = source not in (None, click.core.ParameterSource.DEFAULT)
    try:
        return run_connect(connect, explicit, run_dir, run_id)
    except ValueError as exc:
        fail(str(exc))


def _as_launcher(secure_dir: Path | None) -> None:
    """This process connects as the launcher identity (read-only watcher, world/stop querier)."""
    if secure_dir is not None:
        os.environ[SECURE_DIR_ENV] = str(secure_dir)
        os.environ[IDENTITY_ENV] = LAUNCHER_IDENTITY


@click.command("watch")
@click.option(
    "--run-id", default=None, help="Only this run (default: every run on the network, until Ctrl-C)."
)
@run_dir_option
@connect_option
@secure_option
@click.option(
    "--advice-width", type=click.IntRange(min=20), default=160, show_default=True, metavar="CHARS",
    help="Cut each robot's advice text (the reply's summary and rationale) to this many characters.",
)  # fmt: skip
def watch_cmd(
    run_id: str | None, run_dir: Path | None, connect: str, secure_dir: Path | None, advice_width: int
) -> None:
    """Live per-robot progress of a run, from any machine that reaches the Zenoh router (a run's
    own router: --run-dir DIR, or --run-id of a run in runs/): status, round ends, positions,
    and at each boundary every robot's installed policy with the LLM's advice behind it."""
    from crossllm.watch import run_watch

    targets, run_id = _connect_to(connect, run_dir, run_id)
    _as_launcher(secure_dir)
    sys.exit(run_watch(targets, run_id, lambda line: click.echo(line), advice_width))


@click.command("stop")
@click.option(
    "--run-id", default=None, help="The run to stop (its id, as in `crossllm watch`; or --run-dir)."
)
@run_dir_option
@connect_option
@click.option(
    "--timeout", type=click.FloatRange(min=0.1), default=10.0, show_default=True, metavar="SECONDS",
    help="How long to wait for the world's answer.",
)  # fmt: skip
@click.option("--reason", default="crossllm stop", show_default=True, help="Recorded by the world.")
@secure_option
def stop_cmd(
    run_id: str | None, run_dir: Path | None, connect: str, timeout: float, reason: str,
    secure_dir: Path | None,
) -> None:  # fmt: skip
    """Ask a run's world to stop cleanly at the next round commit (resume it later with
    `crossllm run --resume RUN_DIR`). Exit 0 accepted, 1 refused or no answer, 2 bad run id."""
    from contracts import keys
    from crossllm.launch import request_stop
    from crossllm.launch.stop import stop_key
    from services.bus.signing import RunKeyError
    from services.runtime import instance_name

    targets, run_id = _connect_to(connect, run_dir, run_id)
    if run_id is None:
        fail("give --run-id or --run-dir: which run to stop")
    try:
        key = keys.world_stop(run_id)
    except ValueError as exc:
        fail(str(exc))
    _as_launcher(secure_dir)
    try:
        run_key = stop_key(run_id, run_dir)
    except RunKeyError as exc:
        fail(str(exc))
    connect = ",".join(targets)
    reply = request_stop(targets, run_id, f"crossllm-stop-{instance_name()}", reason, timeout, run_key)
    if reply is None:
        click.echo(f"crossllm: no world answered {key} within {timeout:g} s (via {connect})", err=True)
        sys.exit(1)
    if not reply.accepted:
        click.echo(f"crossllm: the world of run {run_id} refused to stop: {reply.message}", err=True)
        sys.exit(1)
    click.echo(reply.message or f"run {run_id} stops at the next round commit")
