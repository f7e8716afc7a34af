"""`crossllm report`: the paper's tables and figures from run directories (crossllm/report/)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click


@click.command("report")
@click.argument(
    "run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path, file_okay=False, exists=True)
)
@click.option(
    "--out", type=click.Path(path_type=Path, file_okay=False), help="Report directory [RUN_DIR/report]."
)
def report_cmd(run_dirs: tuple[Path, ...], out: Path | None) -> None:
    """The paper's Tables II-IV, Figures 2-3 and an LLM section from one or more run directories."""
    paths = write_report(list(run_dirs), out)
    if paths is None:
        sys.exit(2)


def write_report(run_dirs: list[Path], out: Path | None) -> Any:
    """Build the report (also `crossllm run`'s, after a run); its files and warnings are printed.
    None when it could not be built (the error printed)."""
    from crossllm.report import ReportError, build_report, default_out_dir

    try:
        paths = build_report(run_dirs, out or default_out_dir(run_dirs))
    except ReportError as exc:
        click.echo(f"crossllm: error: {exc}", err=True)
        return None
    for warning in paths.warnings:
        click.echo(f"warning: {warning}", err=True)
    click.echo("Report: " + ", ".join(str(p.resolve()) for p in paths.files))
    return paths
