"""The robot process: `python -m services.robot` (what `crossllm serve robot` executes) claims a
roster slot (or, with `--slots`, several) and runs a `RobotService` on it.
"""

from __future__ import annotations

import asyncio
import logging
import sys
from collections.abc import Coroutine, Iterable, Sequence
from pathlib import Path
from typing import Any

import click

from contracts import keys
from contracts import messages as m
from services import health, llm_writers, runtime
from services.bus import Bus, BusError, query_until
from services.llm_journal import JOURNAL_FILE, JournaledAsync, JournaledSync, LlmJournal
from services.llm_writers import AsyncWriter
from services.robot.service import RobotService
from shared.config import ExperimentConfig
from shared.llm.writers import PolicyWriter

log = logging.getLogger("crossllm.robot")


async def claim_slot(
    bus: Bus, run_id: str, instance_id: str, pinned: int | None, timeout_s: float = 60.0
) -> m.SlotAssignment:
    """Claim a roster slot from the world (the pinned one, or any free one); BusError if refused.

    A pinned slot still held by a vanished instance (its liveliness lease not yet expired) is
    claimed again until `timeout_s` passes."""
    claim = m.SlotClaim(instance_id=instance_id, slot=pinned)
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        reply = await query_until(
            bus, keys.world_claim(run_id), claim, m.SlotAssignment, timeout_s, "no slot assignment",
            accept=lambda r: r.instance_id == instance_id,
        )  # fmt: skip
        if reply.granted and reply.slot is not None:
            return reply
        if pinned is None or "taken" not in reply.reason or asyncio.get_running_loop().time() > deadline:
            raise BusError(f"slot claim refused: {reply.reason}")
        await asyncio.sleep(1.0)


def journaled(
    cfg: ExperimentConfig, index: int, stub_url: str | None, where: Path | None
) -> tuple[AsyncWriter, PolicyWriter | None, LlmJournal | None]:
    """The robot's writers, behind its LLM journal when it has a checkpoint directory."""
    writer = llm_writers.async_writer(cfg, index, stub_url)
    tick = llm_writers.tick_writer(cfg, index, stub_url)
    if where is None:
        return writer, tick, None
    journal = LlmJournal(where / JOURNAL_FILE)
    return JournaledAsync(writer, journal), JournaledSync(tick, journal) if tick else None, journal


def serve(
    run_id: str, connect: list[str], slot: int | None, checkpoint_dir: Path | None, stub_url: str | None,
    slots: Sequence[int] = (),
) -> int:  # fmt: skip
    """One robot (the pinned `slot`, or any free one), or with `slots` several pinned robots in
    this process, sharing its Zenoh session and event loop (`crossllm run --robots-per-process`)."""

    async def one(bus: Bus, cfg: ExperimentConfig, me: str, slot: int | None) -> int:
        assignment = await claim_slot(bus, run_id, me, slot)
        assert assignment.slot is not None and assignment.robot_id is not None
        # the liveliness token goes up with the claim, before the restore: if this process dies
        # restoring, the world sees the token go and frees the slot at once (without it, the
        # restarted robot waited out the claim's claim_s, 30 s, at every restart)
        token = bus.token(keys.alive(run_id, "robot", assignment.robot_id))
        index = assignment.slot
        if not slots:
            bus.stats.rejections.where = f"robot.{assignment.robot_id}"
        where = checkpoint_dir / run_id / assignment.robot_id if checkpoint_dir else None
        writer, tick, journal = journaled(cfg, index, stub_url, where)
        service = RobotService(
            bus, run_id, cfg, index, writer, checkpoint_dir, tick_writer=tick, instance_id=me, token=token,
            rides=bus.network_threads and not slots,  # one robot's park would stall the others
        )  # fmt: skip
        try:
            stage, round_index = service.restore(assignment.restore)
            log.info("robot %s (slot %d, %s) joined run %s at %s %d", service.robot_id, index,
                     cfg.robots[index].model, run_id, stage, round_index)  # fmt: skip
            health.mark_up()
            phase = await runtime.until_world_gone(bus, run_id, f"robot {service.robot_id}", service.run())
        finally:
            close = getattr(writer, "aclose", None)
            if close is not None:
                await close()
            if journal is not None:
                journal.close()
            token.close()
        return runtime.finished(f"robot {service.robot_id}", run_id, phase)

    async def body(bus: Bus) -> int:
        me = runtime.instance_name()
        cfg, _ = await runtime.fetch_config(bus, run_id, me)
        if not slots:
            return await one(bus, cfg, me, slot)
        outside = [i for i in slots if i >= len(cfg.robots)]
        if outside:
            raise BusError(f"slots {outside} are not in run {run_id}'s roster of {len(cfg.robots)} robots")
        bus.stats.rejections.where = f"robots.{min(slots)}-{max(slots)}"  # slot numbers: a short key chunk
        return await several(one(bus, cfg, f"{me}-s{i}", i) for i in slots)

    return runtime.run_on_bus(connect, body, run_id, "robot")


async def several(robots: Iterable[Coroutine[Any, Any, int]]) -> int:
    """The robots of one process, concurrently; the process's exit code: failed if any failed,
    else stopped if any stopped, else done. The first robot that raises cancels the others and
    its error is the process's (the launcher then restarts them all from their checkpoints)."""
    tasks: list[asyncio.Task[int]] = [asyncio.create_task(robot) for robot in robots]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        for task in tasks:
            error = task.exception() if task in done else None
            if error is not None:
                raise error
        codes = [task.result() for task in tasks]
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    if any(code not in (runtime.EXIT_DONE, runtime.stopped_exit_code()) for code in codes):
        return runtime.EXIT_FAILED
    return runtime.stopped_exit_code() if runtime.stopped_exit_code() in codes else runtime.EXIT_DONE


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@runtime.log_option
@click.option("--slot", envvar="ROBOT_SLOT", type=click.IntRange(min=0), default=None,
              help="Pin a roster slot [ROBOT_SLOT]; default: claim any free slot.")  # fmt: skip
@click.option("--slots", envvar="ROBOT_SLOTS", default=None, metavar="I,J,...",
              help="Run these roster slots in one process, on one Zenoh session [ROBOT_SLOTS].")  # fmt: skip
@click.option("--checkpoint-dir", envvar="CHECKPOINT_DIR", type=click.Path(path_type=Path, file_okay=False),
              default=None, help="Where round-boundary checkpoints go [CHECKPOINT_DIR].")  # fmt: skip
@click.option("--stub-url", envvar="LLM_STUB_URL", default=None,
              help="HTTP stub LLM base URL for the stub backend [LLM_STUB_URL].")  # fmt: skip
def main(run_id: str, connect: str, log_level: str, slot: int | None, slots: str | None,
         checkpoint_dir: Path | None, stub_url: str | None) -> None:  # fmt: skip
    """One robot: UCB1, its controller, its own LLM client (or several, with --slots)."""
    runtime.setup_logging(log_level)
    pinned = parse_slots(slots) if slots is not None else ()
    if pinned and slot is not None:
        raise click.UsageError("give --slot (ROBOT_SLOT) or --slots (ROBOT_SLOTS), not both")
    sys.exit(serve(run_id, runtime.endpoints(connect), slot, checkpoint_dir, stub_url, pinned))


def parse_slots(text: str) -> tuple[int, ...]:
    """`--slots 0,1,2`: distinct roster slots, each a whole number >= 0 (click.BadParameter else)."""
    parts = [part.strip() for part in text.split(",")]
    if not all(part.isascii() and part.isdigit() for part in parts):
        raise click.BadParameter(
            f"{text!r} is not a comma-separated list of slot numbers", param_hint="--slots"
        )
    numbers = tuple(int(part) for part in parts)
    if len(set(numbers)) != len(numbers):
        raise click.BadParameter(f"{text!r} names a slot twice", param_hint="--slots")
    return numbers
