"""Where a round boundary's time goes: a passive Zenoh subscriber on `crossllm/<run>/**` stamps
every sample's arrival while a distributed run goes on, and the boundary is cut into its stages
(RoundEnd -> rows from every robot -> RoundCommitted -> board -> every PolicyReady).

    python -m bench.timeline [--robots 3] [--rounds 6]
"""

from __future__ import annotations

import json
import os
import re
import statistics
import tempfile
import threading
import time
from pathlib import Path

import click
import zenoh

from contracts import keys
from crossllm.launch import free_port, launch_distributed
from services.bus.zenoh_bus import open_session
from shared.config import generated_roster, resolve_config

STAGES = ("rows in (last robot)", "committed", "board out", "first policy", "last policy")


def _robot_pids() -> list[int]:
    """Robot service processes that are descendants of this one."""
    parents: dict[int, int] = {}
    robots = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
        if b"services.robot" in cmd:
            robots.append(int(entry.name))
    me = os.getpid()

    def mine(pid: int) -> bool:
        for _ in range(10):
            pid = parents.get(pid, 1)
            if pid == me:
                return True
            if pid <= 1:
                return False
        return False

    return [pid for pid in robots if mine(pid)]


def _hwm_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def step_rate(events: list[tuple[float, str]]) -> float:
    """Robot steps per second inside rollouts (Steps sent between a round's first Step and its end)."""
    steps, seconds, first = 0, 0.0, None
    for t, kind in events:
        if kind == "robot/step":
            first = t if first is None else first
            steps += 1
        elif kind == "world/round_end" and first is not None:
            seconds += t - first
            first = None
    return steps / seconds if seconds else 0.0


def _kind(key: str) -> str:
    parts = keys.tail_of(key).split("/")
    if parts[0] == "robot":
        return f"robot/{parts[2]}"
    if parts[0] in ("board", "telemetry", "metrics") and len(parts) > 2:
        return f"{parts[0]}/{parts[1]}"
    return "/".join(parts)


def boundary_stages(events: list[tuple[float, str]], n: int) -> list[dict[str, float]]:
    """Per boundary, ms after the RoundEnd of each stage's completion."""
    out = []
    i = 0
    while i < len(events):
        t0, kind = events[i]
        if kind != "world/round_end":
            i += 1
            continue
        rows = summaries = policies = 0
        marks: dict[str, float] = {}
        j = i + 1
        while j < len(events) and events[j][1] != "world/round_end":
            t, k = events[j]
            ms = (t - t0) * 1000
            if k in ("board/summary", "telemetry/ticks", "telemetry/record"):
                rows += 1
                if rows == 3 * n:
                    marks.setdefault(STAGES[0], ms)
                summaries += k == "board/summary"
            elif k == "metrics/committed":
                marks.setdefault(STAGES[1], ms)
            elif k == "board/round":
                marks.setdefault(STAGES[2], ms)
            elif k == "robot/policy":
                policies += 1
                marks.setdefault(STAGES[3], ms)
                if policies == n:
                    marks.setdefault(STAGES[4], ms)
            elif k == "robot/step" and STAGES[4] in marks:
                break
            j += 1
        if len(marks) == len(STAGES):
            out.append(marks)
        i = j
    return out


def run(robots: int, rounds: int, timeout_s: float = 1800, per_process: int = 1) -> dict[str, object]:
    """One distributed C4 run of `robots` robots (`per_process` to a robot process), timed."""
    roster = [slot.model_dump(mode="json") for slot in generated_roster(robots)]
    cfg = resolve_config("C4", overrides=[("rounds", rounds), ("roster", roster)])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    events: list[tuple[float, str]] = []
    lock = threading.Lock()
    stop = threading.Event()

    def spy() -> None:
        for _ in range(200):
            try:
                session = open_session("client", [endpoint], from_env=False)
                break
            except Exception:
                time.sleep(0.1)
        else:
            return

        def on(sample: zenoh.Sample) -> None:
            with lock:
                events.append((time.perf_counter(), _kind(str(sample.key_expr))))

        sub = session.declare_subscriber(keys.everything("bench-timeline"), on)
        stop.wait()
        sub.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]

    hwm: dict[int, int] = {}

    def sample_rss() -> None:
        while not stop.wait(0.5):
            for pid in _robot_pids():
                hwm[pid] = max(hwm.get(pid, 0), _hwm_kib(pid))

    threads = [threading.Thread(target=spy, daemon=True), threading.Thread(target=sample_rss, daemon=True)]
    for thread in threads:
        thread.start()
    started = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            launch_distributed(cfg, "bench-timeline", Path(tmp), endpoint=endpoint, timeout_s=timeout_s,
                               robots_per_process=per_process)  # fmt: skip
            world = (Path(tmp) / "logs" / "world.log").read_text()
        wall = time.perf_counter() - started
    finally:  # a failed run stops its spy and sampler too
        stop.set()
        for thread in threads:
            thread.join(10)
    boundary = [float(x) for x in re.findall(r"took ([\d.]+) ms", world)]
    with lock:
        ordered = sorted(events)
    rate = step_rate(ordered)
    return {
        "n": robots,
        "per_process": per_process,
        "wall_s": wall,
        "boundary_ms": boundary,
        "stages": boundary_stages(ordered, robots),
        "steps_per_s": rate,
        "rss_mib": [v / 1024 for v in hwm.values()],
    }


@click.command()
@click.option("--robots", type=int, default=3, show_default=True)
@click.option("--rounds", type=int, default=6, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="One JSON line instead of the table.")
def main(robots: int, rounds: int, as_json: bool) -> None:
    """Where a round boundary's time goes: its stages, stamped by a passive Zenoh subscriber."""
    result = run(robots, rounds)
    if as_json:
        print(json.dumps(result))
        return
    marks: list[dict[str, float]] = result["stages"]  # type: ignore[assignment]
    print(f"\nBoundary stages, N = {robots}, {len(marks)} boundaries (median ms after RoundEnd):")
    for stage in STAGES:
        print(f"  {stage:<22} {statistics.median(b[stage] for b in marks):8.1f}")


if __name__ == "__main__":
    main()
