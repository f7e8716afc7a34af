"""`crossllm watch`: live per-robot progress from outside, over Zenoh.

Subscribes to the world's status, the round ends, the per-tick progress, each robot's installed
policy with the LLM's advice behind it (crossllm/advice.py), the services' rejection counts and
the metrics' done message of one run (or of every run on the network) and prints them as they come.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence

from contracts import keys
from contracts import messages as m
from crossllm.advice import advice_line, policy_values
from services.bus import Dispatch
from services.bus.zenoh_bus import ZenohBus


def _run(key: str) -> str:
    try:
        return keys.run_of(key)
    except ValueError:  # not one of ours: show it rather than stop watching
        return key


def status_line(key: str, msg: m.RunStatus) -> str:
    return _printable(f"[{_run(key)}] {msg.phase} round {msg.round} {msg.message}".rstrip())


def round_end_line(key: str, msg: m.RoundEnd) -> str:
    parts = [f"{o.robot_id} {'ok' if o.success else 'TO'} {o.finish_tick}" for o in msg.outcomes]
    return f"[{_run(key)}] round {msg.round} done: " + ", ".join(parts)


def exports_line(key: str, msg: m.ExportsWritten) -> str:
    s = msg.summary
    counts = f"{s.get('successes')}/{s.get('records')} successes, median {s.get('median')}"
    return f"[{_run(key)}] exports written to {msg.out_dir}: {counts}"


def progress_line(key: str, msg: m.TickProgress) -> str:
    robots = "  ".join(
        f"{r.robot_id} d={r.distance:6.2f} {'done' if r.done else (r.action or '-'):<22}" for r in msg.robots
    )
    return f"[{_run(key)}] round {msg.round:>3} tick {msg.tick:>4}  {robots}"


def _printable(text: str) -> str:
    """Remote text without control characters (no terminal escapes from the bus)."""
    return "".join(c if c.isprintable() else "?" for c in text)


def rejections_line(key: str, msg: m.RejectionReport) -> str:
    top = sorted(msg.counts, key=lambda c: -c.count)[:4]
    parts = ", ".join(f"{c.key} {c.reason} x{c.count}" for c in top)
    more = f" (+{len(msg.counts) - len(top)} more)" if len(msg.counts) > len(top) else ""
    return _printable(f"[{_run(key)}] {msg.service} rejected {msg.total} message(s): {parts}{more}")


def patterns(run_id: str | None) -> tuple[str, ...]:
    """What `watch` subscribes to: one run's keys, or the same keys of every run."""
    builders = (keys.world_status, keys.world_round_end, keys.telemetry_progress, keys.metrics_done,
                keys.robot_policy_all, keys.telemetry_rejections_any)  # fmt: skip
    if run_id:
        return tuple(build(run_id) for build in builders)
    return tuple(keys.every_run(build) for build in builders)


async def watch(
    endpoints: Sequence[str], run_id: str | None, emit: Callable[[str], None], progress_every_s: float = 0.5,
    until_done: bool = True, advice_width: int = 160,
) -> int:  # fmt: skip
    """Print events until the watched run's exports are written (0), its world failed (1) or it
    was stopped at a round commit (3, resumable)."""
    stop_at_end = until_done and bool(run_id)
    last_progress = 0.0

    async def on_status(key: str, msg: m.RunStatus) -> int | None:
        emit(status_line(key, msg))
        if not stop_at_end:
            return None
        return {"failed": 1, "stopped": 3}.get(msg.phase)

    async def on_round_end(key: str, msg: m.RoundEnd) -> None:
        emit(round_end_line(key, msg))

    async def on_exports(key: str, msg: m.ExportsWritten) -> int | None:
        emit(exports_line(key, msg))
        return 0 if stop_at_end else None

    async def on_progress(key: str, msg: m.TickProgress) -> None:
        nonlocal last_progress
        now = time.monotonic()
        if now - last_progress >= progress_every_s:  # throttled: at most one line per interval
            last_progress = now
            emit(progress_line(key, msg))

    policies: dict[tuple[str, str], tuple[int, dict[str, object] | None]] = {}  # (run, robot) -> last

    async def on_policy(key: str, msg: m.PolicyReady) -> None:
        """A robot's installed policy and the advice behind it, once per policy round (the world's
        repeated BoundaryStart makes a robot announce it again)."""
        who = (_run(key), msg.robot_id)
        seen = policies.get(who)
        if seen is not None and seen[0] >= msg.round:
            return
        previous = seen[1] if seen is not None and seen[0] == msg.round - 1 else None
        policies[who] = (msg.round, policy_values(msg.policy))
        emit(_printable(f"[{who[0]}] {advice_line(msg, previous, advice_width)}"))

    async def on_rejections(key: str, msg: m.RejectionReport) -> None:
        emit(rejections_line(key, msg))  # each service reports at most every 2 s, when it changed

    dispatch = (
        Dispatch[int]("watch")
        .on(m.RejectionReport, on_rejections)
        .on(m.RunStatus, on_status)
        .on(m.RoundEnd, on_round_end)
        .on(m.ExportsWritten, on_exports)
        .on(m.TickProgress, on_progress)
        .on(m.PolicyReady, on_policy)
    )
    bus = await ZenohBus.connect(endpoints, reader=True)
    sub = bus.subscribe(*patterns(run_id))
    try:
        return await dispatch.run(sub)
    finally:
        sub.close()
        await bus.close()


def run_watch(
    endpoints: Sequence[str], run_id: str | None, emit: Callable[[str], None], advice_width: int = 160
) -> int:
    try:
        return asyncio.run(watch(endpoints, run_id, emit, advice_width=advice_width))
    except KeyboardInterrupt:
        return 130
