"""`crossllm watch`: live per-robot progress from outside, over Zenoh.

Subscribes to the world's status, the round ends, the per-tick progress and the metrics' done
message of one run (or of every run on the network) and prints them as they come.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence

from crossllm.contracts import keys
from crossllm.contracts import messages as m
from crossllm.services.bus.zenoh_bus import ZenohBus


def _run_of(key: str) -> str:
    return key.split("/")[1]


def describe(key: str, msg: m.Message) -> str | None:
    """One line per event worth a line (progress is rendered separately, throttled)."""
    run = _run_of(key)
    if isinstance(msg, m.RunStatus):
        return f"[{run}] {msg.phase} round {msg.round} {msg.message}".rstrip()
    if isinstance(msg, m.RoundEnd):
        parts = [f"{o.robot_id} {'ok' if o.success else 'TO'} {o.finish_tick}" for o in msg.outcomes]
        return f"[{run}] round {msg.round} done: " + ", ".join(parts)
    if isinstance(msg, m.ExportsWritten):
        s = msg.summary
        counts = f"{s.get('successes')}/{s.get('records')} successes, median {s.get('median')}"
        return f"[{run}] exports written to {msg.out_dir}: {counts}"
    if isinstance(msg, m.TickProgress):
        robots = "  ".join(
            f"{r.robot_id} d={r.distance:6.2f} {'done' if r.done else (r.action or '-'):<22}"
            for r in msg.robots
        )
        return f"[{run}] round {msg.round:>3} tick {msg.tick:>4}  {robots}"
    return None


async def watch(
    endpoints: Sequence[str], run_id: str | None, emit: Callable[[str], None], progress_every_s: float = 0.5,
    until_done: bool = True,
) -> int:  # fmt: skip
    """Print events until the watched run's exports are written (or its world failed)."""
    scope = keys.prefix(run_id) if run_id else f"{keys.ROOT}/*"
    bus = await ZenohBus.connect(endpoints)
    sub = bus.subscribe(
        f"{scope}/world/status",
        f"{scope}/world/round_end",
        f"{scope}/telemetry/progress",
        f"{scope}/metrics/done",
    )
    last_progress = 0.0
    try:
        async for sample in sub:
            msg = sample.message
            if isinstance(msg, m.TickProgress):
                now = time.monotonic()
                if now - last_progress < progress_every_s:
                    continue
                last_progress = now
            line = describe(sample.key, msg)
            if line:
                emit(line)
            if until_done and run_id and isinstance(msg, m.ExportsWritten):
                return 0
            if until_done and run_id and isinstance(msg, m.RunStatus) and msg.phase == "failed":
                return 1
        return 0
    finally:
        sub.close()
        await bus.close()


def run_watch(endpoints: Sequence[str], run_id: str | None, emit: Callable[[str], None]) -> int:
    try:
        return asyncio.run(watch(endpoints, run_id, emit))
    except KeyboardInterrupt:
        return 130
