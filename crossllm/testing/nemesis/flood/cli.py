"""`python -m crossllm.testing.nemesis.flood`: flood one live run over Zenoh and print what was sent."""

from __future__ import annotations

import asyncio
import json
import logging
import sys
from pathlib import Path

import click

from crossllm.testing.nemesis.flood.flooder import Flooder
from crossllm.testing.nemesis.flood.report import FloodReport


# -- the command ----------------------------------------------------------------------------------------
async def _main(run_id: str, connect: list[str], count: int, seed: int, rate: float, robots: int | None,
                wait_s: float, key_file: Path | None = None) -> FloodReport:  # fmt: skip
    from services.bus.signing import load_key
    from services.bus.zenoh_bus import ZenohBus

    key = load_key(key_file) if key_file is not None else None  # an insider, or an anonymous client
    bus = await ZenohBus.connect(
        connect, mode="client", wait_s=10.0, run_key=key, sender="flood", reader=True
    )
    try:
        ids = [f"r{i}" for i in range(1, robots + 1)] if robots else []
        flooder = Flooder(bus, run_id, seed=seed, messages=count, rate=rate, robot_ids=ids)
        await flooder.start(config_timeout_s=max(wait_s, 2.0))
        if wait_s > 0 and not await flooder.wait_running(wait_s):
            click.echo(f"run {run_id} is not running after {wait_s:.0f} s: flooding anyway", err=True)
        try:
            return await flooder.flood()
        finally:
            await flooder.close()
    finally:
        await bus.close()


@click.command()
@click.option("--run-id", required=True, help="The run to flood (its keys crossllm/RUN/...).")
@click.option(
    "--connect", default="tcp/127.0.0.1:7447", show_default=True, help="Zenoh endpoint(s), comma-separated."
)
@click.option("--messages", type=click.IntRange(min=1), default=10_000, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--rate",
    type=click.FloatRange(min=1.0),
    default=2000.0,
    show_default=True,
    help="Messages per second, at most.",
)
@click.option(
    "--robots",
    type=click.IntRange(min=1, max=64),
    default=None,
    help="Roster size (r1..rN) when the world does not answer the configuration query.",
)
@click.option(
    "--wait-running",
    "wait_s",
    type=click.FloatRange(min=0.0),
    default=30.0,
    show_default=True,
    help="Seconds to wait for the run to be in a round before flooding (0: at once).",
)
@click.option(
    "--run-key-file",
    "key_file",
    type=click.Path(path_type=Path, dir_okay=False, exists=True),
    default=None,
    help="Sign as a member of the run (RUN_DIR/run.key): the flood reaches the decoders. Without it"
    " a keyed run drops every message as `unsigned` before decoding it.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the counts as JSON.")
def main(run_id: str, connect: str, messages: int, seed: int, rate: float, robots: int | None, wait_s: float,
         key_file: Path | None, as_json: bool) -> None:  # fmt: skip
    """Flood one run with hostile messages on every key of the topic map; print what was sent."""
    logging.basicConfig(level=logging.ERROR)  # our own subscription drops our garbage: not worth a line each
    endpoints = [e.strip() for e in connect.split(",") if e.strip()]
    try:
        report = asyncio.run(_main(run_id, endpoints, messages, seed, rate, robots, wait_s, key_file))
    except KeyboardInterrupt:
        sys.exit(130)
    click.echo(json.dumps(report.as_dict(), indent=2) if as_json else report.table())
