"""`run_campaign`: run (or resume) a campaign on an executor and write its reports;
`collect_campaign`: the same reports from whatever cells an out dir already holds."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

from crossllm.campaign.cells import (
    CampaignResult,
    CellOutcome,
    CellResult,
    CellRunner,
    CellStatus,
    CellTask,
    cell_task,
    check_cells_free,
    completed_summary,
    partial_dir,
    run_cell,
)
from crossllm.campaign.executors import (
    ExecutorUnavailable,
    Progress,
    check_executor,
    run_pool,
    run_ray,
    run_serial,
)
from crossllm.campaign.reports import aggregate_cells, write_reports
from crossllm.campaign.spec import CampaignSpec, Cell, load_spec, write_spec
from crossllm.launch import Router
from crossllm.launch.processes import PRIVATE_ENDPOINT


def run_campaign(
    spec: CampaignSpec,
    out_dir: Path,
    jobs: int | None = None,
    distributed: bool = False,
    endpoint: str = PRIVATE_ENDPOINT,
    progress: bool = True,
    *,
    timeout_s: float | None = None,
    cell_runner: CellRunner | None = None,
    executor: str = "local",
) -> CampaignResult:
    """Run (or resume) a campaign and write its reports; see the package docstring.

    `jobs` (default os.cpu_count()) cells run at once in spawned worker processes (spawned, not
    forked: the parent may hold Zenoh or tqdm threads; so a calling script needs the usual
    `if __name__ == "__main__":` guard); `jobs = 1` runs them one after another in this process.
    `distributed` runs each cell as services over Zenoh on `endpoint`: by default a router of the
    campaign's own on a free loopback port; a fixed port joins a router that listens there (one is
    started if none does). `cell_runner` replaces
    `run_cell` (a picklable module-level function; a seam for tests). ConfigError / ValueError for
    a bad spec before anything runs. On KeyboardInterrupt the reports are written for the cells
    that finished (the others `interrupted`) and the KeyboardInterrupt is re-raised.

    `executor` `"ray"` runs the pending cells as Ray tasks instead of the local pool (`run_ray`;
    ExecutorUnavailable before anything runs when Ray is not installed); the cells, and so their
    exports, are the same. OUT/campaign.spec.json is written first (see `collect_campaign`).
    """
    spec.validate()
    check_executor(executor)
    ray_cluster = executor == "ray" and bool(os.environ.get("RAY_ADDRESS"))
    if ray_cluster and distributed:
        raise ExecutorUnavailable(
            "distributed cells on a Ray cluster (RAY_ADDRESS) would all use the driver's loopback Zenoh "
            f"router ({endpoint}), which other nodes cannot reach: add --in-process (one process per cell)"
        )
    asked_jobs = jobs
    jobs = (os.cpu_count() or 1) if jobs is None else jobs
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    started = time.perf_counter()
    out_dir = Path(out_dir)
    runner = cell_runner or run_cell
    tasks = [cell_task(spec, out_dir, cell, distributed, endpoint, timeout_s) for cell in spec.cells()]
    write_spec(spec, out_dir)

    results: dict[Cell, CellResult] = {}
    pending = [task for task in tasks if completed_summary(task.run_dir, task.cfg, task.run_id) is None]
    check_cells_free(pending)
    workers = 1 if jobs == 1 and executor != "ray" else (asked_jobs or jobs)
    bar = Progress(len(tasks), spec.name, progress, workers=min(workers, max(1, len(pending))),
                   labels=[t.cell.label for t in tasks])  # fmt: skip

    def record(task: CellTask, outcome: CellOutcome) -> None:
        results[task.cell] = CellResult(task.cell, task.run_id, task.run_dir, outcome)
        bar.finished(results[task.cell])

    for task in tasks:
        summary = None if task in pending else completed_summary(task.run_dir, task.cfg, task.run_id)
        if summary is not None:
            record(task, CellOutcome("skipped (done)", summary))

    interrupted = False
    try:
        if pending:
            router = Router(endpoint, out_dir / "logs" / "router.log") if distributed else None
            try:
                if router is not None:
                    router.__enter__()
                    if router.endpoint != endpoint:  # port 0: the router picked its own
                        pending = [replace(t, endpoint=router.endpoint) for t in pending]
                        endpoint = router.endpoint  # the reports name the one the cells used
                if executor == "ray":
                    run_ray(pending, runner, asked_jobs if ray_cluster else jobs, record, bar)
                elif jobs == 1:
                    run_serial(pending, runner, record, bar)
                else:
                    run_pool(pending, runner, min(jobs, len(pending)), record, bar)
            finally:
                if router is not None:
                    router.stop()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    for task in tasks:
        if task.cell not in results:
            status: CellStatus = "interrupted" if interrupted else "not run"
            results[task.cell] = CellResult(task.cell, task.run_id, task.run_dir, CellOutcome(status))
    ordered = [results[task.cell] for task in tasks]
    result = CampaignResult(spec, out_dir, ordered, aggregate_cells(ordered), 0.0, interrupted)
    result.wall_s = time.perf_counter() - started
    result.files = write_reports(result, distributed=distributed, jobs=jobs, endpoint=endpoint,
                                 executor=executor)  # fmt: skip
    if interrupted:
        raise KeyboardInterrupt
    return result


def _error_line(run_dir: Path) -> str | None:
    """The last line of a failed cell's traceback (`<run_dir>.partial/error.log`), if it has one."""
    try:
        text = (partial_dir(run_dir) / "error.log").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else "failed (empty error.log)"


def collect_campaign(out_dir: Path, progress: bool = False) -> CampaignResult:
    """The campaign report (campaign.json/md/png) from the cells already in `out_dir`, whatever
    ran them; runs nothing. The spec is OUT/campaign.spec.json. A complete cell is `done`; one
    with a traceback in its partial dir `failed`; any other `missing` (listed in the reports and
    counted, never dropped). ValueError when `out_dir` holds no spec."""
    started = time.perf_counter()
    out_dir = Path(out_dir)
    spec = load_spec(out_dir)
    cells: list[CellResult] = []
    for cell in spec.cells():
        task = cell_task(spec, out_dir, cell)
        summary = completed_summary(task.run_dir, task.cfg, task.run_id)
        error = None if summary is not None else _error_line(task.run_dir)
        if summary is not None:
            outcome = CellOutcome("done", summary)
        elif error is not None:
            outcome = CellOutcome("failed", None, error)
        else:
            outcome = CellOutcome("missing")
        cells.append(CellResult(task.cell, task.run_id, task.run_dir, outcome))
    result = CampaignResult(spec, out_dir, cells, aggregate_cells(cells), 0.0)
    result.wall_s = time.perf_counter() - started
    result.files = write_reports(result, distributed=False, jobs=None, endpoint="", mode="collected")
    return result
