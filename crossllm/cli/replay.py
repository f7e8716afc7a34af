"""`crossllm replay FILE`: a recording played back onto a bus as a live run (crossllm/bus_replay.py)."""

from __future__ import annotations

from pathlib import Path

import click

from crossllm.bus_replay import ReplayPlan, replay
from crossllm.cli.options import fail
from services.bus.core import BusError
from services.bus.endpoint import check_endpoints
from services.bus.zenoh_tap import WireVersionError
from services.recording import RecordingError, field_table, read_recording


def _endpoint(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    if value is None:
        return None
    try:
        return ",".join(check_endpoints(value, "--connect"))
    except ValueError as exc:
        raise click.BadParameter(str(exc), param=param) from None


@click.command("replay")
@click.argument("file", type=click.Path(path_type=Path, dir_okay=False, exists=True))
@click.option(
    "--speed", type=click.FloatRange(min=0.0, min_open=True, max=10_000.0), default=1.0, show_default=True,
    help="Time scale: 2 plays twice as fast as recorded, 0.5 half as fast.",
)  # fmt: skip
@click.option(
    "--connect", default=None, callback=_endpoint, metavar="ENDPOINT",
    help="Publish through the Zenoh router there [a router of the replay's own on a free loopback port].",
)  # fmt: skip
@click.option("--run-id", default=None, help="The replay's run id [replay-<recorded run id>-<time>].")
@click.option(
    "--out", type=click.Path(path_type=Path, file_okay=False), default=None,
    help="Where the replay's fresh run key goes [runs/<run id>].",
)  # fmt: skip
@click.option(
    "--lead", "lead_s", type=click.FloatRange(min=0.0, max=600.0), default=2.0, show_default=True,
    metavar="SECONDS", help="Wait this long before the first message (time to start a viewer).",
)  # fmt: skip
@click.option(
    "--list", "list_only", is_flag=True,
    help="Print the recording's topics (schema, count, the first message's fields) and exit;"
    " publish nothing.",
)  # fmt: skip
def replay_cmd(file: Path, speed: float, connect: str | None, run_id: str | None, out: Path | None,
               lead_s: float, list_only: bool) -> None:  # fmt: skip
    """Republish a recording (`crossllm run --record`, `crossllm record`) onto a bus under a fresh
    run id, signed with a fresh key, with its original timing scaled by --speed: `crossllm watch`,
    `crossllm view` and any subscriber see it as a live run."""
    plan = ReplayPlan(file, speed, connect, run_id, out, lead_s)
    if list_only:
        try:
            click.echo(field_table(read_recording(file)), nl=False)
        except RecordingError as exc:
            fail(str(exc))
        return
    try:
        replay(plan, lambda line: click.echo(line, err=True))
    except (RecordingError, ValueError) as exc:
        fail(str(exc))
    except WireVersionError as exc:
        click.echo(f"crossllm: {exc}", err=True)
        raise SystemExit(5) from None
    except BusError as exc:
        click.echo(f"crossllm: {exc}", err=True)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
