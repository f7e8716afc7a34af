"""Every service of one experiment on one event loop over the in-memory bus.

The same service classes as the distributed run, the same wire format, no network: the
reference for "the bus changes nothing" and a fast integration harness.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.board import BoardService
from services.bus.memory import MemoryBus, MemoryHub
from services.llm_writers import AsyncWriter, ThreadedStub, stub_writer, tick_writer
from services.metrics import MetricsService
from services.robot import RobotService, claim_slot
from services.world import WorldService
from shared.config import ExperimentConfig

WriterFactory = Callable[[ExperimentConfig, int], AsyncWriter]


def threaded_stub(cfg: ExperimentConfig, slot: int) -> AsyncWriter:
    """The pure stub, as the in-process runner uses it (whatever the configured backend)."""
    return ThreadedStub(stub_writer(cfg))


async def run_in_memory(
    cfg: ExperimentConfig, run_id: str, out_dir: Path, writer: WriterFactory = threaded_stub,
    checkpoint_dir: Path | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The run's summary; with `checkpoint_dir` the robots checkpoint there, as their processes do."""
    hub = MemoryHub()
    buses: list[MemoryBus] = []

    def bus() -> MemoryBus:
        buses.append(MemoryBus(hub))
        return buses[-1]

    world = WorldService(bus(), cfg, run_id)
    board = BoardService(bus(), run_id, cfg)
    metrics = MetricsService(bus(), run_id, cfg, out_dir)
    tasks: list[asyncio.Task[str]] = [asyncio.create_task(board.run()), asyncio.create_task(metrics.run())]
    running = asyncio.create_task(world.run())
    try:
        for i in range(len(cfg.robots)):  # as a robot process does: claim the slot, then run
            robot_bus, me = bus(), f"in-memory-robot-{i}"
            assignment = await claim_slot(robot_bus, run_id, me, i)
            robot = RobotService(robot_bus, run_id, cfg, i, writer(cfg, i), checkpoint_dir,
                                 tick_writer=tick_writer(cfg, i), instance_id=me)  # fmt: skip
            robot.restore(assignment.restore)
            tasks.append(asyncio.create_task(robot.run()))
        await running
        await asyncio.wait_for(tasks[1], 60.0)
    finally:
        for task in (*tasks, running):
            task.cancel()
        await asyncio.gather(*tasks, running, return_exceptions=True)
        for b in buses:
            await b.close()
    return metrics.summary
