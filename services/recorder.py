"""The recorder service: every message of one run's key space into `recording.mcap`.

`crossllm run --record` starts it first of the run's services (the launcher waits for its ready
file, so nothing the world says is missed); `crossllm record --run-id ID --connect EP` runs the
same process against a run already going. It subscribes raw (services/bus/zenoh_tap.py) to
`crossllm/@v1/<run>/**`, so it keeps the bytes and the signing attachment as they travelled
(services/recording.py writes them), asks the world for its configuration (kept as metadata),
and ends with the run: the world's terminal status confirmed by its token going away (WorldEnd),
a world gone for good, or a signal; every exit path finishes the file (summary and footer). A
recorder killed outright leaves the file readable up to its last chunk.
"""

from __future__ import annotations

import asyncio
import logging
import os
import sys
from pathlib import Path

import click

from contracts import keys
from contracts import messages as m
from services import health, runtime
from services.bus import Bus, Dispatch, query_typed
from services.bus.zenoh_bus import ZenohBus
from services.bus.zenoh_tap import RawSample, Tap
from services.ready import READY_FILE_ENV, write_ready_file
from services.recording import FILE_NAME, FLUSH_S, RecordingWriter

log = logging.getLogger("crossllm.recorder")

RECORD_FILE_ENV = "CROSSLLM_RECORD_FILE"
DRAIN_S = 0.5
"""After the run's end, how long stragglers (a last rejection report) are still recorded."""
CONFIG_EVERY_S = 1.0


async def _config(bus: Bus, run_id: str, writer: RecordingWriter) -> None:
    """Ask the world for its configuration until it answers (a replay serves it to the view)."""
    request = m.ConfigQuery(requester=f"recorder-{os.getpid()}")
    while True:
        replies = await query_typed(bus, keys.world_config(run_id), request, m.ConfigReply, timeout=2.0)
        if replies:
            writer.add_config(replies[0].config)
            return
        await asyncio.sleep(CONFIG_EVERY_S)


async def _ticker(writer: RecordingWriter) -> None:
    while True:
        await asyncio.sleep(FLUSH_S / 4)
        writer.tick()


async def record(bus: ZenohBus, run_id: str, path: Path) -> str:
    """Record until the run ends; returns its final phase."""
    writer = RecordingWriter(path, run_id)
    tap = Tap(bus.session)  # the bus's own session: closed with the bus, not here

    def on_sample(sample: RawSample) -> None:
        writer.add(sample.key, sample.payload, sample.attachment, sample.received_ns, sample.zenoh_ns)

    tap.capture(keys.everything(run_id), on_sample)
    end = runtime.WorldEnd(bus, run_id)
    status = bus.subscribe(keys.world_status(run_id))
    dispatch = Dispatch[str]("recorder", bus.stats.rejections).on(m.RunStatus, end.status)
    helpers = [asyncio.ensure_future(_config(bus, run_id, writer)), asyncio.ensure_future(_ticker(writer))]
    write_ready_file(os.environ.get(READY_FILE_ENV), file=str(path))
    log.info("recording run %s into %s", run_id, path)
    health.mark_up()
    try:
        phase = await runtime.until_world_gone(
            bus, run_id, "recorder", runtime.serve_until_end(dispatch.run(status), end)
        )
        await asyncio.sleep(DRAIN_S)
        return phase
    finally:
        for task in helpers:
            task.cancel()
        await asyncio.gather(*helpers, return_exceptions=True)
        status.close()
        writer.close()
        log.info("recorded %d message(s) of run %s into %s", writer.count, run_id, path)


def serve(run_id: str, connect: list[str], path: Path) -> int:
    async def body(bus: ZenohBus) -> int:
        phase = await record(bus, run_id, path)
        return runtime.finished("recorder", run_id, phase)

    return runtime.run_on_bus(connect, body, run_id, "recorder")


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@click.option(
    "--out", "out", envvar=RECORD_FILE_ENV, type=click.Path(path_type=Path, dir_okay=False),
    default=FILE_NAME, show_default=True, help=f"The MCAP file to write [{RECORD_FILE_ENV}].",
)  # fmt: skip
@runtime.log_option
def main(run_id: str, connect: str, out: Path, log_level: str) -> None:
    """Record every message of one run into an MCAP file, until the run ends."""
    runtime.setup_logging(log_level)
    try:
        keys.check_chunk(run_id, "run id")
    except ValueError as exc:
        runtime.fail_usage(f"--run-id: {exc}")
    if not out.parent.is_dir():
        runtime.fail_usage(f"--out {out}: no directory {out.parent}")
    sys.exit(serve(run_id, runtime.endpoints(connect), out))


if __name__ == "__main__":
    main()
