"""zenohd's command line in front of `crossllm serve router` (services/router.py): the stand-in for the
official `eclipse/zenoh` image where no registry is reachable (deploy/compose/e2e.sh builds it under
that name). docker-compose.yml's `zenoh` service runs `--listen tcp/0.0.0.0:7447
--no-multicast-scouting --rest-http-port none`; every other zenohd flag is refused by name.

click, as every entry point: the router image is built FROM the project's image (Dockerfile here),
whose /opt/venv holds crossllm and its dependencies, click among them.
"""

from __future__ import annotations

import os
import sys

import click


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-l", "--listen", multiple=True, metavar="ENDPOINT",
              help="Endpoint to listen on (repeatable or comma-separated).")  # fmt: skip
@click.option("--no-multicast-scouting", is_flag=True, help="Accepted: the crossllm router never scouts.")
@click.option("--rest-http-port", default="none", metavar="PORT",
              help="Only 'none' (the crossllm router has no REST plugin).")  # fmt: skip
def main(listen: tuple[str, ...], no_multicast_scouting: bool, rest_http_port: str) -> None:
    """zenohd (crossllm serve router)."""
    if rest_http_port != "none":
        raise click.UsageError(
            f"--rest-http-port {rest_http_port!r}: this router has no REST plugin, give 'none'"
        )
    endpoints = ",".join(e for item in listen for e in item.split(",") if e) or "tcp/0.0.0.0:7447"
    command = ["crossllm", "serve", "router", "--listen", endpoints]
    print(f"zenohd stand-in: {' '.join(command)}", file=sys.stderr, flush=True)
    os.execvp(command[0], command)  # replaces the process or raises


if __name__ == "__main__":
    main(prog_name="zenohd (crossllm serve router)")
