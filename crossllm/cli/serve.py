"""`crossllm serve ROLE`: one service alone, what docker compose and Kubernetes run."""

from __future__ import annotations

import os
import sys

import click

from crossllm.cli.options import fail
from crossllm.launch import SERVICE_MODULES, service_command


@click.command(
    "serve",
    context_settings={"ignore_unknown_options": True, "allow_extra_args": True, "help_option_names": []},
)
@click.argument("role", required=False, metavar="ROLE")
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def serve_cmd(role: str | None, args: tuple[str, ...]) -> None:
    """Run one service alone: `crossllm serve ROLE [FLAGS]` is `python -m services.ROLE [FLAGS]`
    (what docker compose and Kubernetes call; `crossllm serve ROLE --help` lists its flags)."""
    if role is None or role in ("-h", "--help"):
        click.echo(click.get_current_context().get_help())
        click.echo(
            "\nRoles:\n" + "\n".join(f"  {r:<10} python -m {mod}" for r, mod in SERVICE_MODULES.items())
        )
        sys.exit(0 if role else 2)  # no role at all is a usage error
    if role not in SERVICE_MODULES:
        fail(f"no service {role!r}: choose one of {', '.join(sorted(SERVICE_MODULES))}")
    argv = service_command(role, *args)
    os.execv(argv[0], argv)  # the service replaces this process: signals and exit code are its own
