"""What durability costs (issue #21): fsync on vs off, side by side in one invocation.

1. one checkpoint save (`services.checkpoint.save_checkpoint` of a C4 robot's real state after
   its last round: learner, replay buffer, optimiser), durable (fsync of the file and of its
   directory) vs the same write without the fsyncs, interleaved rep by rep;
2. one metrics row commit (`MetricsStore.add_record`), SQLite `synchronous=FULL` vs `NORMAL`;
3. a whole C4 run of every service on one loop over the in-memory bus, with the robots'
   checkpoints and the metrics store on disk: durable (the checkpoints' fsyncs, SQLite
   `synchronous=FULL`, the exports) vs not (`services.durable.SYNC = False`, SQLite `NORMAL`),
   interleaved; per round = wall / K.

The files go under runs/ (the disk the runs use: /tmp may be a RAM disk, where fsync is free).

    python -m bench.durability [--rounds 5] [--reps 3] [--saves 30]
"""

from __future__ import annotations

import asyncio
import logging
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import click

from contracts import messages as m
from services import durable
from services.checkpoint import load_checkpoint, save_checkpoint
from services.in_memory import run_in_memory
from services.metrics import MetricsStore
from shared.config import ExperimentConfig, resolve_config

REPO = Path(__file__).resolve().parent.parent


def _timed_run(cfg: ExperimentConfig, sync: bool, base: Path) -> tuple[float, Path]:
    where = Path(tempfile.mkdtemp(prefix="durability-", dir=base))
    durable.SYNC = sync
    try:
        started = time.perf_counter()
        asyncio.run(run_in_memory(cfg, "durability", where / "out", checkpoint_dir=where / "checkpoints"))
        return time.perf_counter() - started, where
    finally:
        durable.SYNC = True


def _row(k: int) -> m.RecordRow:
    return m.RecordRow(
        run_id="durability", config="C4", seed=0, robot_id="r1", model="stub", round=k, success=True,
        finish_tick=100, start_distance=1.0, lower_bound=10, ucb_arm=None, ucb_credit=None, next_arm=None,
        step_size=0.1, near_step_size=0.05, max_turn_deg=30.0, align_threshold_deg=10.0, near_distance=0.5,
        far_misaligned="TURN_ONLY", far_aligned="FORWARD", near_misaligned="TURN_ONLY",
        near_aligned="FORWARD",
        policy_source="llm", episode_reward=None, epsilon_end=None, mean_loss=None,
    )  # fmt: skip


def commit_cost(base: Path, rows: int) -> tuple[float, float]:
    """Median ms of one metrics row commit (MetricsStore.add_record), SQLite FULL vs NORMAL."""
    out = []
    for sync in (True, False):
        where = Path(tempfile.mkdtemp(prefix="durability-store-", dir=base))
        durable.SYNC = sync
        try:
            store = MetricsStore(where / "metrics.sqlite", "durability")
            times = []
            for k in range(1, rows + 1):
                started = time.perf_counter()
                store.add_record(0, _row(k))
                times.append((time.perf_counter() - started) * 1000)
            store.close()
            out.append(statistics.median(times))
        finally:
            durable.SYNC = True
            shutil.rmtree(where, ignore_errors=True)
    return out[0], out[1]


def cost(rounds: int = 5, reps: int = 3, saves: int = 30, max_ticks: int | None = None) -> dict[str, Any]:
    """The numbers of both sections (lists of reps, seconds and milliseconds)."""
    overrides: list[tuple[str, Any]] = [("rounds", rounds), ("seed", 0)]
    if max_ticks is not None:
        overrides.append(("max_ticks", max_ticks))
    cfg = resolve_config("C4", overrides=overrides)
    base = REPO / "runs" / "bench"
    base.mkdir(parents=True, exist_ok=True)
    lists = ("run_on_s", "run_off_s", "save_on_ms", "save_off_ms")
    res: dict[str, Any] = {"rounds": rounds, **{name: [] for name in lists}}
    kept: Path | None = None
    try:
        for _ in range(reps):
            for sync in (True, False):
                wall, where = _timed_run(cfg, sync, base)
                res["run_on_s" if sync else "run_off_s"].append(wall)
                if kept is None:
                    kept = where
                else:
                    shutil.rmtree(where, ignore_errors=True)
        assert kept is not None
        newest = sorted((kept / "checkpoints" / "durability" / "r1").glob("round-*.ckpt"))[-1]
        state = load_checkpoint(newest)
        res["checkpoint_bytes"] = newest.stat().st_size
        target = kept / "bench.ckpt"
        for _ in range(saves):
            for sync in (True, False):
                durable.SYNC = sync
                try:
                    started = time.perf_counter()
                    save_checkpoint(target, state)
                    took_ms = (time.perf_counter() - started) * 1000
                    res["save_on_ms" if sync else "save_off_ms"].append(took_ms)
                finally:
                    durable.SYNC = True
    finally:
        if kept is not None:
            shutil.rmtree(kept, ignore_errors=True)
    res["commit_on_ms"], res["commit_off_ms"] = commit_cost(base, 4 * saves)
    res["commits"] = 4 * saves
    return res


def summary(res: dict[str, Any]) -> str:
    med = statistics.median
    on, off = med(res["save_on_ms"]), med(res["save_off_ms"])
    k = res["rounds"]
    r_on, r_off = med(res["run_on_s"]) / k * 1000, med(res["run_off_s"]) / k * 1000
    size = res["checkpoint_bytes"] / 1024
    return (f"checkpoint save ({size:.0f} KiB): fsync on {on:.2f} ms, off {off:.2f} ms ({on / off:.2f}x); "
            f"per round of C4 (K = {k}, in-memory bus): on {r_on:.1f} ms, off {r_off:.1f} ms "
            f"({r_on / r_off:.2f}x); one metrics row commit: SQLite FULL {res['commit_on_ms']:.2f} ms, "
            f"NORMAL {res['commit_off_ms']:.2f} ms")  # fmt: skip


@click.command()
@click.option("--rounds", type=int, default=5, show_default=True)
@click.option("--reps", type=int, default=3, show_default=True)
@click.option("--saves", type=int, default=30, show_default=True)
@click.option("--max-ticks", type=int, default=None)
def main(rounds: int, reps: int, saves: int, max_ticks: int | None) -> None:
    """fsync on vs off: one checkpoint save, and a C4 run's rounds."""
    logging.disable(logging.WARNING)  # the services' warnings are not the measurement
    print(summary(cost(rounds, reps, saves, max_ticks)))


if __name__ == "__main__":
    main()
