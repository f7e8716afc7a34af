"""Where a campaign's pending cells run: one after another in this process (`run_serial`), in a
pool of spawned worker processes (`run_pool`), or as Ray tasks (`run_ray`, `executor="ray"`); and
the progress bar naming the cells in flight. Every executor runs the same cells, so the exports are
the same (run.py picks one)."""

from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing
import os
import signal
import statistics
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import replace
from types import FrameType
from typing import IO, Any

from crossllm.campaign.cells import CellOutcome, CellResult, CellRunner, CellTask
from crossllm.campaign.reports import fmt_value
from crossllm.progress import choose_mode, format_duration

THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
}
"""One BLAS/OpenMP thread per worker: `jobs` workers already fill the cores."""

SPAWN_HINT = (
    " (a worker process died; when it happened at start-up, the main script probably lacks the"
    " `if __name__ == '__main__':` guard that spawned workers need, or is not a file)"
)

EXECUTORS: tuple[str, ...] = ("local", "ray")
RAY_INSTALL_HINT = "pip install 'crossllm[ray]'"
RAY_OBJECT_STORE_BYTES = 100 * 1024 * 1024
"""A local Ray instance's object store: cells pass only small configurations and summaries."""


class ExecutorUnavailable(RuntimeError):
    """The executor asked for cannot run here (Ray not installed, or its cluster unreachable)."""


def _import_ray() -> Any:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError as exc:
        raise ExecutorUnavailable(
            f"--executor ray needs Ray, which is not installed ({exc}): {RAY_INSTALL_HINT}"
        ) from None
    return ray


def check_executor(executor: str) -> None:
    """Raise ValueError for an unknown executor and ExecutorUnavailable when it cannot run here."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor {executor!r}: expected one of {', '.join(EXECUTORS)}")
    if executor == "ray":
        _import_ray()


class Progress:
    """A campaign's progress: a tqdm bar over cells naming the cells in flight on a terminal, one
    plain line per finished cell elsewhere (a log file, CI: no carriage returns), nothing when
    disabled. Both show the elapsed time and an ETA from the measured cell times (`eta_s`)."""

    def __init__(
        self,
        total: int,
        name: str,
        enabled: bool,
        *,
        workers: int = 1,
        labels: Sequence[str] = (),
        stream: IO[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.enabled = enabled
        self.total = total
        self.name = name
        self.workers = max(1, workers)
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.started = clock()
        self.done = 0
        self.remaining: list[str] = list(labels)
        """The labels of the cells not finished yet (one entry per cell)."""
        self.times: dict[str, list[float]] = {}
        """Measured wall times of the cells run here, per label (a skipped cell took none)."""
        self.mode = choose_mode(not enabled, self.stream)
        self.bar: Any = None
        if self.mode == "bar":
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=name, unit="cell", file=self.stream, dynamic_ncols=True,
                            bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} cells "
                            "[{elapsed}{postfix}]")  # fmt: skip

    def eta_s(self) -> float | None:
        """Each remaining cell at the median measured time of its label's cells (of all cells
        measured when its label has none yet), over the workers; None before a cell was measured."""
        every = [t for times in self.times.values() for t in times]
        if not every:
            return None if self.remaining else 0.0
        overall = statistics.median(every)
        work = math.fsum(statistics.median(self.times[label]) if label in self.times else overall
                         for label in self.remaining)  # fmt: skip
        return work / min(self.workers, max(1, len(self.remaining)))

    def _eta_text(self) -> str:
        return f"ETA {format_duration(self.eta_s())}"

    def running(self, keys: Sequence[str]) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(
                f"{self._eta_text()}, running: " + (", ".join(keys) or "-"), refresh=True
            )

    def finished(self, result: CellResult) -> None:
        o = result.outcome
        self.done += 1
        if result.cell.label in self.remaining:
            self.remaining.remove(result.cell.label)
        if o.status in ("done", "failed") and o.wall_s > 0:
            self.times.setdefault(result.cell.label, []).append(o.wall_s)
        if self.mode == "quiet":
            return
        if o.status == "done" and o.summary is not None:
            s = o.summary
            line = (f"{result.cell.key}: done in {o.wall_s:.1f} s, {s['successes']}/{s['records']} "
                    f"successes, median {fmt_value(s.get('median'), 1)}")  # fmt: skip
        elif o.status == "failed":
            line = f"{result.cell.key}: FAILED: {o.error}"
        else:
            line = f"{result.cell.key}: {o.status}"
        if self.bar is not None:
            self.bar.write(line, file=self.stream)
            self.bar.update(1)
            return
        elapsed = format_duration(self.clock() - self.started)
        head = f"  {self.name} {self.done:>3}/{self.total} cells"
        print(f"{head}: {line}  [{elapsed} elapsed, {self._eta_text()}]", file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------ local: this process, or a pool of spawned workers


def _worker_sigint(signum: int, frame: FrameType | None) -> None:
    # The first SIGINT interrupts the cell; later ones (terminal + campaign) must not interrupt the
    # cleanup that stops a distributed run's services.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


def _worker_init() -> None:
    os.environ.update(THREAD_ENV)
    signal.signal(signal.SIGINT, _worker_sigint)


@contextmanager
def _thread_env() -> Iterator[None]:
    """Spawned workers read BLAS/OpenMP thread counts at import, so set them before they start."""
    saved = {key: os.environ.get(key) for key in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def run_serial(
    pending: Sequence[CellTask],
    runner: CellRunner,
    record: Callable[[CellTask, CellOutcome], None],
    bar: Progress,
) -> None:
    """The cells one after another in this process (`jobs = 1`)."""
    for task in pending:
        bar.running([task.cell.key])
        record(task, runner(task))


def run_pool(
    pending: Sequence[CellTask],
    runner: CellRunner,
    workers: int,
    record: Callable[[CellTask, CellOutcome], None],
    bar: Progress,
) -> None:
    """At most `workers` cells submitted at a time, so the bar names exactly the cells in flight."""
    queue = deque(pending)
    running: dict[cf.Future[CellOutcome], CellTask] = {}
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding threads
    with _thread_env():
        pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
    try:
        while queue or running:
            while queue and len(running) < workers:
                task = queue.popleft()
                try:
                    with _thread_env():
                        running[pool.submit(runner, task)] = task
                except BrokenProcessPool as exc:  # a worker died; nothing more can be submitted
                    for lost in (task, *queue):
                        record(lost, CellOutcome("failed", None, f"not started: {exc}{SPAWN_HINT}"))
                    queue.clear()
            if not running:
                break
            bar.running([t.cell.key for t in running.values()])
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                record(running.pop(fut), _outcome_of(fut))
    except KeyboardInterrupt:
        _interrupt_workers(pool)
        pool.shutdown(wait=True, cancel_futures=True)
        for fut, task in running.items():
            if fut.done() and not fut.cancelled():
                outcome = _outcome_of(fut)
                if outcome.status == "done":
                    record(task, outcome)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _outcome_of(fut: cf.Future[CellOutcome]) -> CellOutcome:
    try:
        return fut.result()
    except KeyboardInterrupt:
        return CellOutcome("interrupted")
    except BrokenProcessPool as exc:
        return CellOutcome("failed", None, f"{type(exc).__name__}: {exc}{SPAWN_HINT}")
    except Exception as exc:  # a failing custom runner, an unpicklable result
        return CellOutcome("failed", None, f"{type(exc).__name__}: {exc}")


def _interrupt_workers(pool: cf.ProcessPoolExecutor) -> None:
    """SIGINT each live worker once (they ignore repeats), so distributed runs stop their services."""
    procs: Mapping[int, Any] = getattr(pool, "_processes", None) or {}
    for proc in list(procs.values()):
        try:
            if proc.is_alive():
                os.kill(proc.pid, signal.SIGINT)
        except (OSError, ValueError):
            pass


# ---------------------------------------------------------------------------------------------- Ray


def _ray_cell(runner: CellRunner, task: CellTask) -> CellOutcome:
    """One cell in a Ray worker (module level: Ray pickles it by reference)."""
    os.environ.update(THREAD_ENV)
    return runner(task)


def run_ray(
    pending: Sequence[CellTask],
    runner: CellRunner,
    jobs: int | None,
    record: Callable[[CellTask, CellOutcome], None],
    bar: Progress,
) -> None:
    """The cells as Ray tasks (one CPU each, no retries: a failed cell is reported, and rerunning
    the campaign resumes it). Connects to the cluster in RAY_ADDRESS when set (jobs None: as many
    cells at once as it has CPUs), else starts a small local instance of `jobs` CPUs. Run dirs are
    absolute paths: on a cluster the out dir must be a filesystem shared at the same path."""
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        common: dict[str, Any] = {"runtime_env": {"env_vars": dict(THREAD_ENV)}, "log_to_driver": False}
        try:
            if os.environ.get("RAY_ADDRESS"):
                ray.init(address=os.environ["RAY_ADDRESS"], **common)
            else:
                ray.init(num_cpus=jobs or os.cpu_count() or 1, include_dashboard=False,
                         object_store_memory=RAY_OBJECT_STORE_BYTES, **common)  # fmt: skip
        except Exception as exc:  # an unreachable cluster, a local instance that cannot start
            raise ExecutorUnavailable(f"Ray could not start or connect: {type(exc).__name__}: {exc}") from exc
    try:
        if jobs is None:
            jobs = max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_cell)
        queue = deque(pending)
        running: dict[Any, CellTask] = {}
        try:
            while queue or running:
                while queue and len(running) < jobs:
                    task = queue.popleft()
                    absolute = replace(task, run_dir=task.run_dir.resolve())
                    running[remote.remote(runner, absolute)] = task
                bar.running([t.cell.key for t in running.values()])
                done, _ = ray.wait(list(running), num_returns=1)
                for ref in done:
                    task = running.pop(ref)
                    try:
                        outcome = ray.get(ref)
                    except Exception as exc:  # the worker died, the runner raised
                        outcome = CellOutcome("failed", None, f"{type(exc).__name__}: {exc}")
                    record(task, outcome)
        except KeyboardInterrupt:
            for ref in running:
                ray.cancel(ref)  # a KeyboardInterrupt in the worker: distributed runs stop their services
            raise
    finally:
        if started_here:
            ray.shutdown()
