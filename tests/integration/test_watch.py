"""`crossllm watch` against a real router: what it prints and when it stops, per final event."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest

from contracts import keys
from contracts import messages as m
from crossllm.watch import watch
from services.bus.zenoh_bus import ZenohBus


async def _watch_while_publishing(
    endpoint: str, run_id: str, events: list[tuple[str, m.Message]], printed_before_last: int = 0
) -> tuple[int, list[str]]:
    """Publish `events` while `watch` follows the run; with `printed_before_last`, the last event
    (the one that ends the watch) goes out only once that many event lines were printed, so a line
    still on its way when the end arrives is not what the test measures."""
    lines: list[str] = []
    watcher = asyncio.create_task(watch([endpoint], run_id, lines.append))
    bus = await ZenohBus.connect([endpoint])
    try:
        # the watcher's subscriptions are declared once a probe on the first (world status) and one
        # on the last (rejection reports) come through; they go to the router in order (no sleep).
        # A wildcard one (robot/*/policy) may reach this publisher later: it is probed too
        status = m.RunStatus(phase="running", round=0)
        report = m.RejectionReport(service="probe", total=0, counts=[])
        probe_policy = m.PolicyReady(robot_id="probe", round=1, source="default")
        probes = {
            f"[{run_id}] running round 0": (keys.world_status(run_id), status),
            f"[{run_id}] probe rejected 0 message(s): ": (keys.telemetry_rejections(run_id, "probe"), report),
            f"[{run_id}] probe policy 1: ": (keys.robot_policy(run_id, "probe"), probe_policy),
        }
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 30.0
        while not all(any(line.startswith(p) for line in lines) for p in probes):
            assert loop.time() < deadline, f"the watcher of {run_id} printed no probes within 30 s: {lines}"
            for key, message in probes.values():
                await bus.publish(key, message)
            await asyncio.sleep(0.2)
        for key, message in events[:-1]:
            await bus.publish(key, message)
        printed = 0
        deadline = loop.time() + 10.0
        while printed < printed_before_last:
            printed = sum(1 for line in lines if not any(line.startswith(p) for p in probes))
            assert loop.time() < deadline, f"{printed} of {printed_before_last} lines within 10 s: {lines}"
            await asyncio.sleep(0.05)
        await bus.publish(*events[-1])
        code = await asyncio.wait_for(watcher, 10.0)
    finally:
        watcher.cancel()
        await bus.close()
    return code, [line for line in lines if not any(line.startswith(p) for p in probes)]


@pytest.mark.parametrize(
    ("final", "code", "line"),
    [
        (m.RunStatus(phase="failed", round=2, message="r2 disappeared"), 1, "failed round 2 r2 disappeared"),
        (m.RunStatus(phase="stopped", round=2, message="stopped after round 2"), 3, "stopped round 2"),
    ],
    ids=["failed", "stopped"],
)
def test_watch_ends_with_the_runs_final_phase(
    zenoh_router: str, unique_run_id: Callable[[str], str], final: m.RunStatus, code: int, line: str
) -> None:
    run_id = unique_run_id("watch")
    events: list[tuple[str, m.Message]] = [
        (keys.world_status(run_id), m.RunStatus(phase="running", round=2)),
        (keys.world_status(run_id), final),
    ]
    got, lines = asyncio.run(_watch_while_publishing(zenoh_router, run_id, events))
    assert got == code
    assert lines[0] == f"[{run_id}] running round 2" and lines[-1].startswith(f"[{run_id}] {line}")


def test_watch_ends_when_the_exports_are_written(
    zenoh_router: str, unique_run_id: Callable[[str], str]
) -> None:
    run_id, other = unique_run_id("watch"), unique_run_id("other")
    done = m.ExportsWritten(out_dir="/runs/x", records=12, ticks=300, llm_calls=12, summary={})
    events: list[tuple[str, m.Message]] = [
        (keys.world_status(other), m.RunStatus(phase="failed")),  # another run's end is not ours
        (keys.metrics_done(run_id), done),
    ]
    got, lines = asyncio.run(_watch_while_publishing(zenoh_router, run_id, events))
    assert got == 0
    assert len(lines) == 1 and lines[0].startswith(f"[{run_id}]") and "/runs/x" in lines[0]


def _ready(k: int, step: float, summary: str, source: str = "llm", mode: str = "") -> m.PolicyReady:
    policy = m.PolicyFields(
        step_size=step, near_step_size=0.5, max_turn_deg=30.0, align_threshold_deg=10.0, near_distance=3.0,
        far_misaligned="TURN_ONLY", far_aligned="FORWARD", near_misaligned="TURN_ONLY",
        near_aligned="FORWARD",
    )  # fmt: skip
    return m.PolicyReady(robot_id="r1", round=k, source=source, policy=policy, mode=mode, summary=summary,
                         rationale="closer\x1b[31m faster")  # fmt: skip


def test_watch_prints_each_robots_advice_once_per_policy(
    zenoh_router: str, unique_run_id: Callable[[str], str]
) -> None:
    run_id = unique_run_id("watch")
    key = keys.robot_policy(run_id, "r1")
    done = m.ExportsWritten(out_dir="/runs/x", records=3, ticks=30, llm_calls=3, summary={})
    events: list[tuple[str, m.Message]] = [
        (key, _ready(1, 1.0, "start slow")),
        (key, _ready(1, 1.0, "start slow")),  # a repeat (the world re-sent BoundaryStart): printed once
        (key, _ready(2, 1.5, "x" * 400, mode="SMALL_MUTATION")),
        (key, _ready(3, 1.5, "", source="fallback_previous", mode="EXPLORE_NEW")),
        (keys.metrics_done(run_id), done),
    ]
    got, lines = asyncio.run(_watch_while_publishing(zenoh_router, run_id, events, printed_before_last=3))
    assert got == 0
    assert lines[:3] == [
        f"[{run_id}] r1 policy 1: parsed | summary: start slow | rationale: closer [31m faster",
        f"[{run_id}] r1 policy 2 (SMALL_MUTATION): parsed | summary: {'x' * 159}… | rationale: closer [31m"
        " faster | changes: step_size 1 → 1.5",
        f"[{run_id}] r1 policy 3 (EXPLORE_NEW): not usable: previous policy kept | rationale: closer [31m"
        " faster | changes: none",
    ]
