"""One cell's run: the task a worker gets and its outcome, the complete-run check that lets a
rerun skip a finished cell, `run_cell` (written into `s<seed>.partial/`, renamed to `s<seed>/` only
once complete), `run_cell_index` (a cell by its index, for any executor) and `CampaignResult`."""

from __future__ import annotations

import json
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from crossllm.campaign.spec import CampaignSpec, Cell, write_spec
from crossllm.launch import Router, launch_distributed
from crossllm.launch.processes import PRIVATE_ENDPOINT
from crossllm.launch.run_lock import LOCK_FILE, RunDirBusy, check_free, owning
from services.durable import fsync_dir
from services.llm_writers import roster_writer
from services.run_dir import BOARD_VIEWS_FILE, EXPORT_FILES, resolved_config_dict, write_run
from services.tracking import track_result
from shared.config import ExperimentConfig
from shared.experiment import run_experiment
from shared.metrics.aggregate import SCALAR_METRICS

CellStatus = Literal["done", "skipped (done)", "failed", "interrupted", "not run", "missing"]
FINISHED: tuple[CellStatus, ...] = ("done", "skipped (done)")


@dataclass(frozen=True)
class CellTask:
    """What a worker needs to run one cell (picklable)."""

    cell: Cell
    cfg: ExperimentConfig
    run_id: str
    run_dir: Path
    distributed: bool
    endpoint: str
    timeout_s: float | None  # None: sized from the run (launcher.run_deadline_s)


@dataclass(frozen=True)
class CellOutcome:
    status: CellStatus
    summary: dict[str, Any] | None = None
    error: str | None = None
    wall_s: float = 0.0


@dataclass(frozen=True)
class CellResult:
    cell: Cell
    run_id: str
    run_dir: Path
    outcome: CellOutcome

    @property
    def status(self) -> CellStatus:
        return self.outcome.status

    def to_dict(self, out_dir: Path) -> dict[str, Any]:
        summary = self.outcome.summary
        scalars = None
        if summary is not None:
            keep = ("successes", "records", "iqr", *SCALAR_METRICS)
            scalars = {k: summary.get(k) for k in keep}
        return {
            "key": self.cell.key,
            "label": self.cell.label,
            "config": self.cell.config,
            "variant": self.cell.variant,
            "seed": self.cell.seed,
            "run_id": self.run_id,
            "run_dir": relative_path(self.run_dir, out_dir),
            "status": self.status,
            "error": self.outcome.error,
            "wall_s": round(self.outcome.wall_s, 3),
            "summary": scalars,
        }


def partial_dir(run_dir: Path) -> Path:
    """Where a cell is written before it is complete (renamed to `run_dir` at the end)."""
    return run_dir.with_name(run_dir.name + ".partial")


def _normalized(value: Any) -> Any:
    return json.loads(json.dumps(value))


def completed_summary(run_dir: Path, cfg: ExperimentConfig, run_id: str) -> dict[str, Any] | None:
    """The run's summary when `run_dir` holds a complete run of exactly this configuration, else None.

    Complete: every export present, summary.json with N*K records for the label, config.json equal
    to the resolved configuration (so a changed factor, K or T_max reruns the cell; its
    `provenance` block, code commit and package versions, is not compared).
    """
    try:
        if not all((run_dir / name).is_file() for name in EXPORT_FILES):
            return None
        lossy = cfg.board and not cfg.board_delivery.perfect and cfg.rounds > 1
        if lossy and not (run_dir / BOARD_VIEWS_FILE).is_file():  # a lossy / late board's views
            return None
        doc = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        summary = doc["configurations"][cfg.config]
        stored_cfg = json.loads((run_dir / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(summary, dict) or summary.get("records") != len(cfg.robots) * cfg.rounds:
        return None
    if not isinstance(stored_cfg, dict):
        return None
    stored_cfg.pop("provenance", None)  # code and package versions: not part of the configuration
    if stored_cfg != _normalized(resolved_config_dict(cfg, run_id)) and not _same_but_older(
        stored_cfg, cfg, run_id
    ):
        return None
    return summary


ADDED_KEYS_AT_NEUTRAL_DEFAULTS: frozenset[str] = frozenset(
    {
        "eval_every",  # issue #11: evaluation rollouts, off by default
        "eval_episodes",
        "board_delivery",  # issue #11: a perfect board by default
        "world.obstacles",  # issue #11: an open world by default
        "roster[].platform",  # issue #11: the paper's platform by default
        "learner_backend",  # issue #12: the numpy learner, the only one before
        "llm.prompt_history",  # issue #12: the full history, the only form before
    }
)
"""Configuration keys added since the first campaigns whose default does exactly what a version
without them did. A config.json that lacks one of these (and no other) is the same configuration."""


def _missing_paths(stored: Any, current: Any, path: str = "") -> set[str]:
    """Key paths of `current` absent from `stored` ("world.obstacles", "roster[].platform")."""
    if isinstance(current, dict) and isinstance(stored, dict):
        out: set[str] = set()
        for key, value in current.items():
            sub = f"{path}.{key}" if path else key
            out |= {sub} if key not in stored else _missing_paths(stored[key], value, sub)
        return out
    if isinstance(current, list) and isinstance(stored, list):
        return set().union(
            *(_missing_paths(a, b, f"{path}[]") for a, b in zip(stored, current, strict=False))
        )
    return set()


def _same_but_older(stored: dict[str, Any], cfg: ExperimentConfig, run_id: str) -> bool:
    """Whether `stored` is `cfg` as an older version wrote it: without some of the keys added since
    whose defaults do what that version did (ADDED_KEYS_AT_NEUTRAL_DEFAULTS). Read through the
    configuration model, the missing keys take those defaults; any other missing key (its default
    may not be what that version did, e.g. an HTTP endpoint's newer retry caps), a key it no longer
    knows, or any value that differs means another configuration."""
    doc = dict(stored)
    if doc.pop("run_id", None) != run_id:
        return False
    if not _missing_paths(doc, _normalized(resolved_config_dict(cfg))) <= ADDED_KEYS_AT_NEUTRAL_DEFAULTS:
        return False
    try:
        older = ExperimentConfig.model_validate(doc)
    except Exception:  # any unreadable stored configuration (an overflow, say): the cell is rerun
        return False
    return bool(
        _normalized(resolved_config_dict(older, run_id)) == _normalized(resolved_config_dict(cfg, run_id))
    )


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def run_cell(task: CellTask) -> CellOutcome:
    """Run one cell from scratch into its partial directory, then rename it into place. The cell's
    process owns the partial directory (`run_lock`) from before anything in it is removed to the
    end; a live run in either directory fails the cell untouched.

    An error is caught and reported (traceback in `<run_dir>.partial/error.log`); KeyboardInterrupt
    propagates (an interrupted cell leaves only its partial directory, removed on the next run).
    """
    started = time.perf_counter()
    final, partial = task.run_dir, partial_dir(task.run_dir)
    try:
        with owning(partial):  # a live run in either directory is refused before anything is removed
            check_free(final)
            _clear(partial)
            _remove(final)
            return _run_owned(task, partial, final, started)
    except RunDirBusy as exc:  # another live run's directory: nothing of it is touched, not even error.log
        return CellOutcome("failed", None, str(exc), time.perf_counter() - started)
    except Exception as exc:
        try:
            partial.mkdir(parents=True, exist_ok=True)
            (partial / "error.log").write_text(traceback.format_exc(), encoding="utf-8")
        except OSError:
            pass
        return CellOutcome("failed", None, f"{type(exc).__name__}: {exc}", time.perf_counter() - started)


def _clear(run_dir: Path) -> None:
    """Everything in `run_dir` but its lock file (held by this process: removing it would free
    the path for a second owner)."""
    for path in run_dir.iterdir():
        if path.name != LOCK_FILE:
            _remove(path)


def _run_owned(task: CellTask, partial: Path, final: Path, started: float) -> CellOutcome:
    """The cell's run in `partial` (held), renamed to `final` once complete (the lock file moves
    with it, still held, until the caller lets go)."""
    if task.distributed:
        summary = launch_distributed(task.cfg, task.run_id, partial, task.endpoint, task.timeout_s)
    else:
        if task.cfg.learner_backend in ("reference", "torch"):
            import torch

            torch.set_num_threads(1)
        result = run_experiment(task.cfg, roster_writer(task.cfg), task.run_id)
        summary = write_run(partial, result)
        track_result(result, partial)
    if completed_summary(partial, task.cfg, task.run_id) is None:
        raise RuntimeError(f"the run finished but {partial} does not hold a complete run")
    partial.rename(final)
    fsync_dir(final.parent)  # a cell found done is never run again: the rename must survive a power loss
    return CellOutcome("done", summary, None, time.perf_counter() - started)


def check_cells_free(tasks: Sequence[CellTask]) -> None:
    """RunDirBusy (exit 2) when a live run owns a cell's directory or its partial one: refused
    before any cell starts (each cell also holds its own while it runs: `run_cell`)."""
    for task in tasks:
        check_free(task.run_dir)
        check_free(partial_dir(task.run_dir))


CellRunner = Callable[[CellTask], CellOutcome]


# ----------------------------------------------------------------------------------- cells by index
#
# [decision] A cell is a pure function of (spec, index): `spec.cells()[index]` fixes its
# configuration, seed, run id and run directory, and `run_cell_index` is a no-op when that
# directory already holds a complete run of it. Any executor (the local pool, Ray, a Kubernetes
# Indexed Job, a shell loop) can therefore run any subset of the indices in any order, any number
# of times, into one shared out dir; `collect_campaign` (run.py) then builds the reports from what
# is there. The spec travels as OUT/campaign.spec.json (spec.py), so `--collect` needs nothing but
# the directory.


def cell_task(
    spec: CampaignSpec,
    out_dir: Path,
    cell: Cell,
    distributed: bool = False,
    endpoint: str = PRIVATE_ENDPOINT,
    timeout_s: float | None = None,
) -> CellTask:
    """Everything that defines one cell's run (its configuration, run id and directory)."""
    cfg = spec.resolve(cell)
    return CellTask(cell, cfg, cell.run_id(spec.name), Path(out_dir) / cell.rel_dir(), distributed, endpoint,
                    timeout_s)  # fmt: skip


def run_cell_index(
    spec: CampaignSpec,
    out_dir: Path,
    index: int,
    *,
    distributed: bool = False,
    endpoint: str = PRIVATE_ENDPOINT,
    timeout_s: float | None = None,
    cell_runner: CellRunner | None = None,
) -> CellResult:
    """Run cell `spec.cells()[index]` into `out_dir` (no reports), in this process; a no-op
    (`skipped (done)`) when its run directory already holds a complete run of it. Writes
    OUT/campaign.spec.json. ValueError for an index outside 0..len(cells)-1 or a bad spec."""
    spec.validate()
    cells = spec.cells()
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(cells):
        raise ValueError(
            f"cell index {index!r} is out of range: campaign {spec.name!r} has {len(cells)} cells "
            f"(indices 0-{len(cells) - 1})"
        )
    out_dir = Path(out_dir)
    task = cell_task(spec, out_dir, cells[index], distributed, endpoint, timeout_s)
    write_spec(spec, out_dir)
    summary = completed_summary(task.run_dir, task.cfg, task.run_id)
    if summary is not None:
        return CellResult(task.cell, task.run_id, task.run_dir, CellOutcome("skipped (done)", summary))
    check_cells_free([task])
    runner = cell_runner or run_cell
    if not distributed:
        return CellResult(task.cell, task.run_id, task.run_dir, runner(task))
    with Router(endpoint, out_dir / "logs" / f"router-cell{index}.log") as router:
        task = replace(task, endpoint=router.endpoint)
        return CellResult(task.cell, task.run_id, task.run_dir, runner(task))


# ---------------------------------------------------------------------------------- campaign result


@dataclass
class CampaignResult:
    """A campaign's cells in report order, their aggregate per label (reports.aggregate_cells) and
    the report files once written."""

    spec: CampaignSpec
    out_dir: Path
    cells: list[CellResult]
    aggregate: dict[str, dict[str, Any]]
    wall_s: float
    interrupted: bool = False
    files: dict[str, Path] = field(default_factory=dict)

    def count(self, status: CellStatus) -> int:
        return sum(1 for c in self.cells if c.status == status)

    @property
    def failed(self) -> list[CellResult]:
        return [c for c in self.cells if c.status not in FINISHED]

    @property
    def ok(self) -> bool:
        return not self.failed and not self.interrupted


def relative_path(path: Path, base: Path) -> str:
    """`path` relative to the out dir `base` (as the reports name run dirs), or as given outside it."""
    try:
        return str(path.relative_to(base))
    except ValueError:
        return str(path)
