"""One service per process: what `crossllm serve <service>`, compose and Kubernetes run.

Each entry point connects to Zenoh, runs its service until the experiment is over, closes the
session on every exit path and returns a process exit code (0 = done, 1 = failed).
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import threading
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any

from services.board import BoardService
from services.bus import BusError
from services.bus.zenoh_bus import ZenohBus, run_router
from services.metrics import MetricsService
from services.robot import (
    RobotService,
    claim_slot,
    fetch_config,
    instance_name,
    make_async_writer,
    make_tick_writer,
)
from services.world import RunFailed, WorldService
from shared.config import ExperimentConfig

log = logging.getLogger("crossllm.serve")


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")


async def _with_bus(endpoints: Sequence[str], body: Callable[[ZenohBus], Awaitable[int]]) -> int:
    bus = await ZenohBus.connect(endpoints)
    try:
        return await body(bus)
    finally:
        await bus.close()


def _run(main: Awaitable[int]) -> int:
    profile_dir = os.environ.get("CROSSLLM_PROFILE_DIR")  # developer aid: one cProfile dump per process
    if profile_dir:
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
        try:
            return _run_plain(main)
        finally:
            profiler.disable()
            Path(profile_dir).mkdir(parents=True, exist_ok=True)
            profiler.dump_stats(str(Path(profile_dir) / f"{os.getpid()}.prof"))
    return _run_plain(main)


def _run_plain(main: Awaitable[int]) -> int:
    try:
        return asyncio.run(main)  # type: ignore[arg-type]
    except BusError as exc:
        log.error("%s", exc)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception:
        log.exception("service crashed")
        return 1


def serve_world(
    cfg: ExperimentConfig, run_id: str, endpoints: Sequence[str], join_timeout_s: float = 120.0
) -> int:
    async def body(bus: ZenohBus) -> int:
        world = WorldService(bus, cfg, run_id)
        world.timeouts.join_s = join_timeout_s
        try:
            await world.run()
        except RunFailed as exc:
            log.error("run %s failed: %s", run_id, exc)
            return 1
        log.info("run %s done", run_id)
        return 0

    return _run(_with_bus(endpoints, body))


def serve_robot(
    run_id: str, endpoints: Sequence[str], slot: int | None, checkpoint_dir: Path | None, stub_url: str | None
) -> int:
    async def body(bus: ZenohBus) -> int:
        me = instance_name()
        cfg, _ = await fetch_config(bus, run_id, me)
        index = await claim_slot(bus, run_id, me, slot)
        writer = make_async_writer(cfg, index, stub_url)
        tick_writer = make_tick_writer(cfg, index, stub_url)
        service = RobotService(bus, run_id, cfg, index, writer, checkpoint_dir, tick_writer=tick_writer)
        log.info(
            "robot %s (slot %d, %s) joined run %s", service.robot_id, index, cfg.robots[index].model, run_id
        )
        try:
            phase = await service.run()
        finally:
            close = getattr(writer, "aclose", None)
            if close is not None:
                await close()
        return _finished(f"robot {service.robot_id}", run_id, phase)

    return _run(_with_bus(endpoints, body))


def _finished(service: str, run_id: str, phase: str) -> int:
    if phase == "done":
        log.info("%s of run %s finished", service, run_id)
        return 0
    log.error("%s of run %s stopped: the run is %s", service, run_id, phase)
    return 1


def serve_board(run_id: str, endpoints: Sequence[str]) -> int:
    async def body(bus: ZenohBus) -> int:
        cfg, _ = await fetch_config(bus, run_id, instance_name())
        log.info("board of run %s up (%d robots)", run_id, len(cfg.robots))
        return _finished("board", run_id, await BoardService(bus, run_id, cfg).run())

    return _run(_with_bus(endpoints, body))


def serve_metrics(run_id: str, endpoints: Sequence[str], out_dir: Path) -> int:
    async def body(bus: ZenohBus) -> int:
        cfg, _ = await fetch_config(bus, run_id, instance_name())
        service = MetricsService(bus, run_id, cfg, out_dir)
        log.info("metrics of run %s up, writing to %s", run_id, out_dir)
        return _finished("metrics", run_id, await service.run())

    return _run(_with_bus(endpoints, body))


def serve_router(listen: Sequence[str]) -> int:
    """Router until SIGTERM/SIGINT; the session is closed on the way out."""
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        run_router(listen, stop)
    except BusError as exc:
        log.error("%s", exc)
        return 1
    return 0
