"""`crossllm record`: record a run already going into an MCAP file (what `crossllm run --record`
starts beside the run's services: services/recorder.py, docs/recording.md)."""

from __future__ import annotations

import os
from pathlib import Path

import click

from crossllm.cli.options import fail
from crossllm.cli.watch import _connect_to, run_dir_option
from crossllm.launch import service_command
from services.bus.signing import KEY_FILE_ENV, KEY_FILE_NAME
from services.runtime import connect_option

RECORDING_FILE = "recording.mcap"


@click.command("record")
@click.option("--run-id", default=None, help="The run to record (or the run of --run-dir).")
@run_dir_option
@connect_option
@click.option(
    "--out", type=click.Path(path_type=Path, dir_okay=False), default=None,
    help="The MCAP file to write [RUN_DIR/recording.mcap with --run-dir, else ./<run-id>.mcap];"
    " never overwritten.",
)  # fmt: skip
def record_cmd(run_id: str | None, run_dir: Path | None, connect: str, out: Path | None) -> None:
    """Record every message of a run already going into an MCAP file, until the run ends (or
    Ctrl-C: the file is finished either way). Foxglove opens it; `crossllm replay` plays it back."""
    targets, run_id = _connect_to(connect, run_dir, run_id)
    if run_id is None:
        fail("name the run: --run-id ID or --run-dir DIR")
    if out is None:
        out = run_dir / RECORDING_FILE if run_dir is not None else Path(f"{run_id}.mcap")
    if out.exists():
        fail(f"--out {out} exists: a recording is never overwritten; choose another file")
    if not out.parent.is_dir():
        fail(f"--out {out}: no directory {out.parent}")
    env = dict(os.environ)
    if run_dir is not None and (run_dir / KEY_FILE_NAME).is_file():
        env[KEY_FILE_ENV] = str((run_dir / KEY_FILE_NAME).resolve())  # its queries signed as the run's
    argv = service_command("recorder", "--run-id", run_id, "--connect", ",".join(targets), "--out", str(out))
    os.execve(argv[0], argv, env)  # the recorder replaces this process: signals and exit code are its own
