"""`crossllm watch` against a real router: what it prints and when it stops, per final event."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest

from crossllm.contracts import keys
from crossllm.contracts import messages as m
from crossllm.services.bus.zenoh_bus import ZenohBus
from crossllm.watch import watch

pytestmark = pytest.mark.slow


async def _watch_while_publishing(
    endpoint: str, run_id: str, events: list[tuple[str, m.Message]]
) -> tuple[int, list[str]]:
    lines: list[str] = []
    watcher = asyncio.create_task(watch([endpoint], run_id, lines.append))
    bus = await ZenohBus.connect([endpoint])
    try:
        # the watcher's subscription is declared once a probe comes through (no fixed sleep)
        probe = f"[{run_id}] running round 0"
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 30.0
        while probe not in lines:
            assert loop.time() < deadline, f"the watcher of {run_id} printed no probe within 30 s"
            await bus.publish(keys.world_status(run_id), m.RunStatus(phase="running", round=0))
            await asyncio.sleep(0.2)
        for key, message in events:
            await bus.publish(key, message)
        code = await asyncio.wait_for(watcher, 10.0)
    finally:
        watcher.cancel()
        await bus.close()
    return code, [line for line in lines if line != probe]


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
