"""Metrics' count of the services still exiting at the end of a run (services/metrics.py Leaving)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import orjson

from contracts import keys
from contracts import messages as m
from services import runtime
from services.bus.core import Presence
from services.bus.memory import MemoryBus, MemoryHub
from services.metrics import Leaving, MetricsService
from shared.config import resolve_config

ME, WORLD, R1 = "alive/metrics", "alive/world", "alive/robot/r1"


def test_the_snapshot_without_its_own_token_is_who_it_waits_for_and_a_delete_takes_one_off() -> None:
    leaving = Leaving(ME, {ME, WORLD, R1})
    assert leaving.alive == {WORLD, R1}
    leaving.note(Presence(R1, False))
    leaving.note(Presence(R1, False))  # the same DELETE from two sources
    assert leaving.alive == {WORLD}
    leaving.note(Presence(WORLD, False))
    assert leaving.alive == set()


def test_a_put_never_counts_a_late_history_put_of_a_token_gone_nor_one_not_in_the_snapshot() -> None:
    leaving = Leaving(ME, {WORLD})
    leaving.note(Presence(R1, True))  # r1 had exited before the snapshot: its history PUT comes late
    leaving.note(Presence(WORLD, False))
    leaving.note(Presence(WORLD, True))  # the world's history PUT after its DELETE: still gone
    assert leaving.alive == set()


# -- the last reports: out before the token goes, and taken by metrics as the run ends ----------
RUN = "lr"


def _metrics(tmp_path: Path, hub: MemoryHub) -> MetricsService:
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("max_ticks", 20), ("seed", 1)])
    return MetricsService(MemoryBus(hub), RUN, cfg, tmp_path)


def test_a_robot_leaving_right_as_the_run_ends_has_its_last_report_in_rejections_json(tmp_path: Path) -> None:
    """r1 rejected three forged boards in the run's last second (no periodic report went out):
    its only report is the one `leave` sends before its token goes. Metrics, already waiting for
    the last reports, writes it and stops waiting at once, not after LATE_REPORTS_S."""

    async def scenario() -> tuple[float, dict[str, object]]:
        hub = MemoryHub()
        metrics = _metrics(tmp_path, hub)
        robot = MemoryBus(hub)
        robot.stats.rejections.where = "robot.r1"  # what run_on_bus and the robot's process name it
        for _ in range(3):
            robot.stats.rejections.note(keys.board_round(RUN), "unsigned")
        token = robot.token(keys.alive(RUN, "robot", "r1"))
        inbox = metrics.bus.subscribe(keys.telemetry_rejections_any(RUN))
        started = time.monotonic()
        waiting = asyncio.create_task(metrics._last_reports(inbox))
        await asyncio.sleep(0.05)  # metrics is waiting for r1, the only other token up
        assert not waiting.done()
        await runtime.leave(robot, RUN, token)
        await asyncio.wait_for(waiting, 2.0)
        return time.monotonic() - started, orjson.loads((tmp_path / "rejections.json").read_bytes())

    took, doc = asyncio.run(scenario())
    assert doc["total"] == 3
    assert doc["services"]["robot.r1"]["counts"] == [
        {"schema_version": 1, "key": "board/round", "reason": "unsigned", "count": 3}  # the key shortened
    ]
    assert took < 1.0  # 0.05 s of waiting, the quiet 0.01 s after r1 left, and the loop's turns


def test_a_bus_no_service_named_or_one_that_rejected_nothing_sends_no_report_but_still_leaves() -> None:
    async def scenario(where: str, rejected: int) -> tuple[int, bool]:
        hub = MemoryHub()
        bus, watcher = MemoryBus(hub), MemoryBus(hub)
        bus.stats.rejections.where = where
        for _ in range(rejected):
            bus.stats.rejections.note(keys.board_round(RUN), "unsigned")
        reports = watcher.subscribe(keys.telemetry_rejections_any(RUN))
        token = bus.token(keys.alive(RUN, "board"))
        at_close: list[int] = []

        class Token:  # notes how many reports had arrived when the token went
            def close(self) -> None:
                at_close.append(reports.queue.qsize())
                token.close()

        await runtime.leave(bus, RUN, Token())
        await asyncio.sleep(0.02)
        gone = keys.alive(RUN, "board") not in await watcher.alive_now(keys.alive_all(RUN), 1.0)
        assert at_close == [reports.queue.qsize()]  # the report (if any) was out before the token went
        sent = reports.queue.qsize()
        await runtime.last_report(bus, RUN)  # as the session closes: nothing new, nothing sent
        await asyncio.sleep(0.02)
        assert reports.queue.qsize() == sent
        return sent, gone

    assert asyncio.run(scenario("bus", 2)) == (0, True)  # an in-memory run's shared bus
    assert asyncio.run(scenario("robot", 2)) == (0, True)  # a robot before it knows its id
    assert asyncio.run(scenario("board", 0)) == (0, True)  # nothing rejected
    assert asyncio.run(scenario("board", 2)) == (1, True)


def test_the_report_at_the_session_close_goes_out_only_with_rejections_after_the_leave() -> None:
    async def scenario() -> list[int]:
        hub = MemoryHub()
        bus, watcher = MemoryBus(hub), MemoryBus(hub)
        bus.stats.rejections.where = "world"
        reports = watcher.subscribe(keys.telemetry_rejections_any(RUN))
        bus.stats.rejections.note(keys.robot_action(RUN, "r1"), "unsigned")
        await runtime.leave(bus, RUN, bus.token(keys.alive(RUN, "world")))
        bus.stats.rejections.note(keys.robot_action(RUN, "r1"), "unsigned")  # after it left
        await runtime.last_report(bus, RUN)
        await runtime.last_report(bus, RUN)  # nothing new since
        await asyncio.sleep(0.02)
        totals = []
        while not reports.queue.empty():
            sample = reports.queue.get_nowait()
            assert sample is not None and isinstance(sample.message, m.RejectionReport)
            totals.append(sample.message.total)
        return totals

    assert asyncio.run(scenario()) == [1, 2]
