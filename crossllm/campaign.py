"""Campaigns: configurations x seeds (x factor variants), each cell an independent experiment.

Every cell has its own run id (`<campaign>-<label>-s<seed>`, `<label>` = `<config>[-<variant>]`)
and its own run directory `OUT/<label>/s<seed>/` with the usual exports (SPEC section 9). Cells run
`jobs` at a time in worker processes: in-process experiments, or distributed ones (each worker
drives `launch_distributed`, all sharing one Zenoh router that the campaign starts if none listens).

A cell is written into `s<seed>.partial/` and renamed to `s<seed>/` only once complete, so an
interrupted or failed campaign never leaves a half-written directory that looks finished. Rerunning
the same campaign skips every cell whose directory holds a complete run of the same resolved
configuration (summary.json with N*K records, the same config.json, keys added by a later version
counted at their defaults) and reruns the others from scratch. The campaign ends with
`OUT/campaign.json`, `OUT/campaign.md` and `OUT/campaign_ci.png`: per-seed results and the
across-seed mean with a 95 % bootstrap interval (`shared.aggregate`).

With `assignments` (`--assignments all|K`, issue #11 item 5) every configuration also runs one cell
per LLM-to-start assignment (label `<config>-a<perm>`, e.g. `C4-a102`), and the reports add a model x
start table (mean completion ticks and success rate per model on each start, with bootstrap CIs).

Past one machine (issue #12 item 4): a cell is a pure, idempotent function of its index
(`run_cell_index`), so cells can run on Ray (`executor="ray"`, `_run_ray`), as a Kubernetes Indexed
Job (crossllm/campaign_k8s.py) or one by one anywhere; every run writes OUT/campaign.spec.json and
`collect_campaign` builds the reports from whatever cells OUT holds, listing the missing ones.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import itertools
import json
import math
import multiprocessing
import os
import re
import shutil
import signal
import sys
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any, Literal, get_args

import numpy as np

from crossllm.launch import Router, launch_distributed
from services.bus.zenoh_bus import DEFAULT_ENDPOINT
from services.llm_writers import roster_writer
from services.run_dir import BOARD_VIEWS_FILE, EXPORT_FILES, resolved_config_dict, write_run
from shared.config import PRESETS, ConfigError, ExperimentConfig, resolve_config
from shared.experiment import run_experiment
from shared.exports import render_json
from shared.metrics.aggregate import (
    BOOTSTRAP_RESAMPLES,
    CONFIDENCE_LEVEL,
    SCALAR_METRICS,
    aggregate_groups,
)

SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Campaign and variant names: safe in a Zenoh key chunk, a run id and a directory name."""

CellStatus = Literal["done", "skipped (done)", "failed", "interrupted", "not run", "missing"]
FINISHED: tuple[CellStatus, ...] = ("done", "skipped (done)")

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


# --------------------------------------------------------------------------------------------- spec


def _check_name(kind: str, name: str) -> None:
    if not SAFE_NAME.match(name):
        raise ValueError(
            f"{kind} name {name!r} is not run-id safe: use 1-64 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit"
        )


@dataclass(frozen=True)
class Cell:
    """One grid cell: a preset, an optional factor variant, an optional LLM-to-start assignment
    and a seed."""

    config: str
    variant: str | None
    seed: int
    assignment: tuple[int, ...] | None = None  # slot i runs the model of roster slot assignment[i]

    @property
    def label(self) -> str:
        """The configuration label: `C4`, `C4-c2.8` for a variant, `C4-a102` for an assignment
        (the `config` in exports)."""
        label = self.config if self.variant is None else f"{self.config}-{self.variant}"
        if self.assignment is not None:
            label += f"-a{assignment_text(self.assignment)}"
        return label

    @property
    def key(self) -> str:
        """`C4-c2.8/s3`: the cell's name in progress lines and reports (its relative run dir)."""
        return f"{self.label}/s{self.seed}"

    def run_id(self, campaign: str) -> str:
        return f"{campaign}-{self.label}-s{self.seed}"

    def rel_dir(self) -> Path:
        return Path(self.label) / f"s{self.seed}"


@dataclass(frozen=True)
class CampaignSpec:
    """configurations x seeds x variants, plus overrides shared by every cell.

    `variants` maps a variant name to its factor overrides, e.g. `{"c2.8": [("ucb_c", 2.8)]}`;
    empty = one plain cell per configuration and seed. With variants, `include_baseline` also runs
    the plain configuration. `overrides` (e.g. `[("rounds", 5)]`) and `file_values` (a config
    file's values) apply to every cell, under the variant's overrides; the seed and the label last.
    """

    name: str
    configs: Sequence[str]
    seeds: Sequence[int]
    variants: Mapping[str, Sequence[tuple[str, Any]]] = field(default_factory=dict)
    include_baseline: bool = False
    overrides: Sequence[tuple[str, Any]] = ()
    file_values: Mapping[str, Any] = field(default_factory=dict)
    assignments: str | int | None = None
    """None: the roster as configured; `"all"`: one cell per permutation of the roster's models
    over its starts; K: the identity plus a seeded sample of K-1 other distinct permutations."""

    def validate(self) -> None:
        _check_name("campaign", self.name)
        if not self.configs:
            raise ValueError("a campaign needs at least one configuration")
        unknown = [c for c in self.configs if c not in PRESETS]
        if unknown:
            raise ValueError(f"unknown configuration(s) {unknown}; presets are {', '.join(PRESETS)}")
        if len(set(self.configs)) != len(self.configs):
            raise ValueError(f"configurations listed twice: {list(self.configs)}")
        if not self.seeds:
            raise ValueError("a campaign needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds listed twice: {list(self.seeds)}")
        for config in self.configs:
            _check_name("configuration", config)
        for variant in self.variants:
            _check_name("variant", variant)
        labels = [cell.label for cell in self.cells() if cell.seed == self.seeds[0]]
        if len(set(labels)) != len(labels):
            raise ValueError(f"configuration labels collide: {labels}")

    def cells(self) -> list[Cell]:
        """The grid in report order: configuration, then variant, then seed."""
        names: list[str | None] = list(self.variants) or [None]
        if self.variants and self.include_baseline:
            names.insert(0, None)
        cells = []
        for c in self.configs:
            for v in names:
                perms: list[tuple[int, ...] | None] = [None]
                if self.assignments is not None:
                    n = len(self._resolve(Cell(c, v, self.seeds[0])).robots)
                    perms = list(assignment_list(n, self.assignments))
                cells += [Cell(c, v, s, a) for a in perms for s in self.seeds]
        return cells

    def _resolve(self, cell: Cell) -> ExperimentConfig:
        layers = [*self.overrides, *(self.variants.get(cell.variant, ()) if cell.variant else ())]
        layers += [("seed", cell.seed), ("config", cell.label)]
        return resolve_config(cell.config, self.file_values, layers, where=f"campaign cell {cell.key}")

    def resolve(self, cell: Cell) -> ExperimentConfig:
        """The cell's full configuration: preset <- file <- overrides <- variant <- seed, label;
        then its assignment moves the models (with their endpoints) over the fixed starts."""
        cfg = self._resolve(cell)
        if cell.assignment is None:
            return cfg
        try:
            return assign_models(cfg, cell.assignment)
        except ValueError as exc:
            raise ConfigError(f"campaign cell {cell.key}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "configs": list(self.configs),
            "seeds": list(self.seeds),
            "variants": {name: [list(kv) for kv in ovr] for name, ovr in self.variants.items()},
            "include_baseline": self.include_baseline,
            "overrides": [list(kv) for kv in self.overrides],
            "file_values": dict(self.file_values),
            "assignments": self.assignments,
        }

    @classmethod
    def from_dict(cls, doc: Any, where: str = "campaign spec") -> CampaignSpec:
        """The inverse of `to_dict` (e.g. a `campaign.spec.json`), checked field by field; the
        grid itself is then checked by `validate`. ValueError names the field and `where`."""

        def bad(key: str, expected: str) -> ValueError:
            got = doc.get(key) if isinstance(doc, dict) else doc
            return ValueError(f"{where}: {key!r} must be {expected}, got {got!r}")

        def pairs(value: Any, key: str) -> list[tuple[str, Any]]:
            if not isinstance(value, list) or not all(
                isinstance(kv, list) and len(kv) == 2 and isinstance(kv[0], str) for kv in value
            ):
                raise bad(key, "a list of [KEY, VALUE] pairs")
            return [(kv[0], kv[1]) for kv in value]

        if not isinstance(doc, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(doc).__name__}")
        unknown = sorted(set(doc) - SPEC_KEYS)
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; a spec has {sorted(SPEC_KEYS)}")
        missing = sorted({"name", "configs", "seeds"} - set(doc))
        if missing:
            raise ValueError(f"{where}: missing field(s) {missing}")
        if not isinstance(doc["name"], str):
            raise bad("name", "a string")
        configs, seeds = doc["configs"], doc["seeds"]
        if not isinstance(configs, list) or not all(isinstance(c, str) for c in configs):
            raise bad("configs", "a list of preset names")
        if not isinstance(seeds, list) or not all(type(s) is int and s >= 0 for s in seeds):
            raise bad("seeds", "a list of non-negative integers")
        variants = doc.get("variants", {})
        if not isinstance(variants, dict):
            raise bad("variants", "an object NAME: [[KEY, VALUE], ...]")
        baseline = doc.get("include_baseline", False)
        if not isinstance(baseline, bool):
            raise bad("include_baseline", "true or false")
        file_values = doc.get("file_values", {})
        if not isinstance(file_values, dict):
            raise bad("file_values", "an object")
        assignments = doc.get("assignments")
        if not (
            assignments is None or assignments == "all" or (type(assignments) is int and assignments >= 1)
        ):
            raise bad("assignments", "null, 'all' or a positive count")
        return cls(
            doc["name"],
            configs,
            seeds,
            variants={str(k): pairs(v, f"variants.{k}") for k, v in variants.items()},
            include_baseline=baseline,
            overrides=pairs(doc.get("overrides", []), "overrides"),
            file_values=file_values,
            assignments=assignments,
        )


SPEC_KEYS = frozenset(
    ("name", "configs", "seeds", "variants", "include_baseline", "overrides", "file_values", "assignments")
)


# -------------------------------------------------------------------------------------- assignments
#
# [decision] An assignment is a permutation a of the roster's slots: slot i keeps its robot id,
# start, heading and platform (the robot's body) and runs the model of slot a[i], together with
# that slot's own LLM endpoint if it has one (the endpoint serves the model). `all` lists the N!
# permutations in lexicographic order (identity first); a count K lists the identity and then the
# first K-1 distinct non-identity permutations drawn by
# default_rng([ASSIGNMENTS_STREAM, N]).permutation(N), so the sample of K is a prefix of the sample
# of K+1 and does not depend on the seeds or configurations of the campaign.

ASSIGNMENTS_STREAM = 1201


def parse_assignments(text: str) -> str | int:
    """`--assignments`: `all`, or a positive count K."""
    value = text.strip().lower()
    if value == "all":
        return "all"
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"--assignments {text!r}: expected 'all' or a positive count K (e.g. 5)")
    return int(value)


def assignment_text(perm: Sequence[int]) -> str:
    """`(1, 0, 2)` -> `102` (N <= 10), else dot-separated (`10.0.1...`)."""
    return "".join(map(str, perm)) if len(perm) <= 10 else ".".join(map(str, perm))


def assignment_list(n: int, how: str | int) -> list[tuple[int, ...]]:
    """The permutations a campaign runs for a roster of N: every one (`all`), or K of them."""
    if n < 1:
        raise ValueError(f"a roster of {n} robots has no assignments")
    identity = tuple(range(n))
    if how == "all":
        if n > 8:
            raise ValueError(f"--assignments all for N = {n} is {math.factorial(n):,} cells: give a count K")
        return list(itertools.permutations(identity))
    if isinstance(how, bool) or not isinstance(how, int) or how < 1:
        raise ValueError(f"assignments must be 'all' or a positive count, got {how!r}")
    total = math.factorial(n)
    if how > total:
        raise ValueError(f"{how} assignments asked for, but a roster of {n} has only {total}")
    rng = np.random.default_rng([ASSIGNMENTS_STREAM, n])
    out, seen = [identity], {identity}
    while len(out) < how:
        perm = tuple(int(i) for i in rng.permutation(n))
        if perm not in seen:
            seen.add(perm)
            out.append(perm)
    return out


def assign_models(cfg: ExperimentConfig, perm: Sequence[int]) -> ExperimentConfig:
    """`cfg` with slot i running the model (and per-slot endpoint) of slot perm[i]."""
    robots = cfg.robots
    if sorted(perm) != list(range(len(robots))):
        raise ValueError(f"assignment {list(perm)} is not a permutation of the {len(robots)} roster slots")
    roster = []
    for slot, j in zip(robots, perm, strict=True):
        endpoint = robots[j].llm
        moved = {"model": robots[j].model, "llm": endpoint.model_dump(mode="json") if endpoint else None}
        roster.append({**slot.model_dump(mode="json"), **moved})
    return ExperimentConfig.model_validate({**cfg.model_dump(mode="json"), "roster": roster})


def parse_seeds(text: str) -> list[int]:
    """`"0-4"` -> [0, 1, 2, 3, 4]; `"0,2,5"`; `"3"`; mixed `"0-2,7"`. Non-negative, no repeats."""
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise ValueError(f"seeds {text!r}: expected e.g. '0-4', '0,2,5' or '3' (an empty item)")
    seeds: list[int] = []
    for item in items:
        lo_text, dash, hi_text = item.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
        except ValueError:
            raise ValueError(
                f"seeds {text!r}: {item!r} is not a seed or a range like '0-4' (non-negative integers)"
            ) from None
        if lo < 0 or hi < 0:
            raise ValueError(f"seeds {text!r}: seeds are non-negative, got {item!r}")
        if hi < lo:
            raise ValueError(f"seeds {text!r}: range {item!r} runs backwards (write '{hi}-{lo}')")
        seeds.extend(range(lo, hi + 1))
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise ValueError(f"seeds {text!r}: seed(s) {repeated} listed more than once")
    return seeds


def _split_top_level(text: str) -> list[str]:
    parts, depth, current = [], 0, ""
    for ch in text:
        depth += ch in "[{"
        depth -= ch in "]}"
        if ch == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    parts.append(current)
    return parts


def parse_variant(text: str) -> tuple[str, list[tuple[str, Any]]]:
    """`"c2.8:ucb_c=2.8"` or `"wide:ucb_c=2.8,beta=0.1"` -> (name, overrides); values as in `--set`."""
    from shared.config import parse_override

    name, sep, body = text.partition(":")
    name = name.strip()
    if not sep or not body.strip():
        raise ValueError(f"variant {text!r}: expected NAME:KEY=VALUE[,KEY=VALUE...] (e.g. c2.8:ucb_c=2.8)")
    _check_name("variant", name)
    try:
        overrides = [parse_override(part.strip()) for part in _split_top_level(body)]
    except ConfigError as exc:
        raise ValueError(f"variant {text!r}: {exc}") from None
    return name, overrides


# -------------------------------------------------------------------------------------------- cells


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
            "run_dir": _relative(self.run_dir, out_dir),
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
    """Run one cell from scratch into its partial directory, then rename it into place.

    An error is caught and reported (traceback in `<run_dir>.partial/error.log`); KeyboardInterrupt
    propagates (an interrupted cell leaves only its partial directory, removed on the next run).
    """
    started = time.perf_counter()
    final, partial = task.run_dir, partial_dir(task.run_dir)
    try:
        _remove(partial)
        _remove(final)
        if task.distributed:
            summary = launch_distributed(task.cfg, task.run_id, partial, task.endpoint, task.timeout_s)
        else:
            if task.cfg.learner_backend in ("reference", "torch"):
                import torch

                torch.set_num_threads(1)
            result = run_experiment(task.cfg, roster_writer(task.cfg), task.run_id)
            summary = write_run(partial, result)
        if completed_summary(partial, task.cfg, task.run_id) is None:
            raise RuntimeError(f"the run finished but {partial} does not hold a complete run")
        partial.rename(final)
        return CellOutcome("done", summary, None, time.perf_counter() - started)
    except Exception as exc:
        try:
            partial.mkdir(parents=True, exist_ok=True)
            (partial / "error.log").write_text(traceback.format_exc(), encoding="utf-8")
        except OSError:
            pass
        return CellOutcome("failed", None, f"{type(exc).__name__}: {exc}", time.perf_counter() - started)


CellRunner = Callable[[CellTask], CellOutcome]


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


# ------------------------------------------------------------------------------ cells by index
#
# [decision] A cell is a pure function of (spec, index): `spec.cells()[index]` fixes its
# configuration, seed, run id and run directory, and `run_cell_index` is a no-op when that
# directory already holds a complete run of it. Any executor (the local pool, Ray, a Kubernetes
# Indexed Job, a shell loop) can therefore run any subset of the indices in any order, any number
# of times, into one shared out dir; `collect_campaign` then builds the reports from what is there.
# The spec travels as OUT/campaign.spec.json (written by every campaign run, every `--cell-index`
# run and `--emit`), so `--collect` needs nothing but the directory.

SPEC_FILE = "campaign.spec.json"
SPEC_FORMAT = 1


def spec_document(spec: CampaignSpec) -> bytes:
    """campaign.spec.json: the spec and, for a reader's convenience, its cells by index."""
    doc = {
        "format": SPEC_FORMAT,
        "spec": spec.to_dict(),
        "cells": [{"index": i, "key": c.key} for i, c in enumerate(spec.cells())],
    }
    return render_json(doc)


def write_spec(spec: CampaignSpec, out_dir: Path) -> Path:
    """Write OUT/campaign.spec.json atomically (concurrent cells write the same bytes)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / SPEC_FILE
    data = spec_document(spec)
    try:
        if path.read_bytes() == data:
            return path
    except OSError:
        pass
    # a unique scratch name: pods on a shared volume all run as pid 1
    fd, scratch = tempfile.mkstemp(prefix=f".{SPEC_FILE}.", suffix=".tmp", dir=out_dir)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(scratch, path)
    except BaseException:
        Path(scratch).unlink(missing_ok=True)
        raise
    return path


def load_spec(path: Path) -> CampaignSpec:
    """A campaign spec from campaign.spec.json (or a directory holding one); ValueError otherwise."""
    path = Path(path)
    file = path / SPEC_FILE if path.is_dir() else path
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(
            f"{file} does not exist: every `crossllm campaign` run, `--cell-index` run and `--emit` "
            f"writes {SPEC_FILE} into its out dir"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{file}: not a readable campaign spec ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != SPEC_FORMAT or "spec" not in doc:
        raise ValueError(f"{file}: not a campaign spec (expected format {SPEC_FORMAT} with a 'spec' object)")
    spec = CampaignSpec.from_dict(doc["spec"], where=str(file))
    try:
        spec.validate()
    except (ConfigError, ValueError) as exc:
        raise ValueError(f"{file}: {exc}") from None
    return spec


def cell_task(
    spec: CampaignSpec,
    out_dir: Path,
    cell: Cell,
    distributed: bool = False,
    endpoint: str = DEFAULT_ENDPOINT,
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
    endpoint: str = DEFAULT_ENDPOINT,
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
    runner = cell_runner or run_cell
    if not distributed:
        return CellResult(task.cell, task.run_id, task.run_dir, runner(task))
    with Router(endpoint, out_dir / "logs" / f"router-cell{index}.log") as router:
        task = replace(task, endpoint=router.endpoint)
        return CellResult(task.cell, task.run_id, task.run_dir, runner(task))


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


# ------------------------------------------------------------------------------------- executors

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


def _ray_cell(runner: CellRunner, task: CellTask) -> CellOutcome:
    """One cell in a Ray worker (module level: Ray pickles it by reference)."""
    os.environ.update(THREAD_ENV)
    return runner(task)


def _run_ray(
    pending: Sequence[CellTask],
    runner: CellRunner,
    jobs: int | None,
    record: Callable[[CellTask, CellOutcome], None],
    bar: _Progress,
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


# ------------------------------------------------------------------------------------------- router


@dataclass
class CampaignResult:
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


class _Progress:
    """A tqdm bar over cells naming the cells in flight (silent when disabled)."""

    def __init__(self, total: int, name: str, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: Any = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=name, unit="cell", file=sys.stderr, dynamic_ncols=True)

    def running(self, keys: Sequence[str]) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str("running: " + (", ".join(keys) or "-"), refresh=True)

    def finished(self, result: CellResult) -> None:
        if self.bar is None:
            return
        o = result.outcome
        if o.status == "done" and o.summary is not None:
            s = o.summary
            line = (f"{result.cell.key}: done in {o.wall_s:.1f} s, {s['successes']}/{s['records']} "
                    f"successes, median {_fmt(s.get('median'), 1)}")  # fmt: skip
        elif o.status == "failed":
            line = f"{result.cell.key}: FAILED: {o.error}"
        else:
            line = f"{result.cell.key}: {o.status}"
        self.bar.write(line, file=sys.stderr)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_campaign(
    spec: CampaignSpec,
    out_dir: Path,
    jobs: int | None = None,
    distributed: bool = False,
    endpoint: str = DEFAULT_ENDPOINT,
    progress: bool = True,
    *,
    timeout_s: float | None = None,
    cell_runner: CellRunner | None = None,
    executor: str = "local",
) -> CampaignResult:
    """Run (or resume) a campaign and write its reports; see the module docstring.

    `jobs` (default os.cpu_count()) cells run at once in spawned worker processes (spawned, not
    forked: the parent may hold Zenoh or tqdm threads; so a calling script needs the usual
    `if __name__ == "__main__":` guard); `jobs = 1` runs them one after another in this process.
    `distributed` runs each cell as services over Zenoh on `endpoint` (a router is started for the
    campaign if none listens). `cell_runner` replaces
    `run_cell` (a picklable module-level function; a seam for tests). ConfigError / ValueError for
    a bad spec before anything runs. On KeyboardInterrupt the reports are written for the cells
    that finished (the others `interrupted`) and the KeyboardInterrupt is re-raised.

    `executor` `"ray"` runs the pending cells as Ray tasks instead of the local pool (`_run_ray`;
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
    bar = _Progress(len(tasks), spec.name, progress)

    def record(task: CellTask, outcome: CellOutcome) -> None:
        results[task.cell] = CellResult(task.cell, task.run_id, task.run_dir, outcome)
        bar.finished(results[task.cell])

    pending: list[CellTask] = []
    for task in tasks:
        summary = completed_summary(task.run_dir, task.cfg, task.run_id)
        if summary is None:
            pending.append(task)
        else:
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
                if executor == "ray":
                    _run_ray(pending, runner, asked_jobs if ray_cluster else jobs, record, bar)
                elif jobs == 1:
                    _run_serial(pending, runner, record, bar)
                else:
                    _run_pool(pending, runner, min(jobs, len(pending)), record, bar)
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


def _run_serial(
    pending: Sequence[CellTask],
    runner: CellRunner,
    record: Callable[[CellTask, CellOutcome], None],
    bar: _Progress,
) -> None:
    for task in pending:
        bar.running([task.cell.key])
        record(task, runner(task))


def _run_pool(
    pending: Sequence[CellTask],
    runner: CellRunner,
    workers: int,
    record: Callable[[CellTask, CellOutcome], None],
    bar: _Progress,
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


# ------------------------------------------------------------------------------------------ reports


def aggregate_cells(
    cells: Sequence[CellResult], resamples: int = BOOTSTRAP_RESAMPLES, level: float = CONFIDENCE_LEVEL
) -> dict[str, dict[str, Any]]:
    """Aggregate per configuration label over the cells that finished (done or skipped)."""
    groups: dict[str, list[tuple[int, Mapping[str, Any]]]] = {}
    meta: dict[str, Cell] = {}
    for c in cells:
        meta.setdefault(c.cell.label, c.cell)
        groups.setdefault(c.cell.label, [])
        if c.status in FINISHED and c.outcome.summary is not None:
            groups[c.cell.label].append((c.cell.seed, c.outcome.summary))
    agg = aggregate_groups(groups, SCALAR_METRICS, resamples, level)
    for label, block in agg.items():
        block["config"] = meta[label].config
        block["variant"] = meta[label].variant
    return agg


ASSIGNMENT_METRICS: tuple[str, ...] = ("success_rate", "mean")


def _robot_values(run_dir: Path) -> dict[str, tuple[str, dict[str, float | None]]]:
    """records.csv of one run -> robot_id: (model, {success_rate, mean completion of successes})."""
    rows: dict[str, list[dict[str, str]]] = {}
    with (run_dir / "records.csv").open(encoding="utf-8", newline="") as fh:
        for row in csv.DictReader(fh):
            rows.setdefault(row["robot_id"], []).append(row)
    out: dict[str, tuple[str, dict[str, float | None]]] = {}
    for rid, mine in rows.items():
        ticks = [int(r["finish_tick"]) for r in mine if r["success"] == "1"]
        mean = math.fsum(ticks) / len(ticks) if ticks else None
        out[rid] = (mine[0]["model"], {"success_rate": len(ticks) / len(mine), "mean": mean})
    return out


def aggregate_assignments(
    cells: Sequence[CellResult], resamples: int = BOOTSTRAP_RESAMPLES, level: float = CONFIDENCE_LEVEL
) -> dict[str, dict[str, Any]]:
    """Per base configuration (label without the assignment): each model on each start, each model
    over all starts and each start over all models, as the across-cell mean of the robot's success
    rate and mean completion ticks (successful rounds) with a percentile-bootstrap CI; one value
    per finished cell (a seed x assignment run) in which that model ran on that start."""
    out: dict[str, dict[str, Any]] = {}
    for base in dict.fromkeys(
        (c.cell.config if c.cell.variant is None else f"{c.cell.config}-{c.cell.variant}")
        for c in cells
        if c.cell.assignment is not None
    ):
        pairs: dict[str, list[tuple[int, dict[str, float | None]]]] = {}
        models: dict[str, list[tuple[int, dict[str, float | None]]]] = {}
        starts: dict[str, list[tuple[int, dict[str, float | None]]]] = {}
        model_order: list[str] = []
        start_order: list[str] = []
        positions: dict[str, list[float]] = {}
        n_cells = 0
        for index, c in enumerate(cells):
            name = c.cell.config if c.cell.variant is None else f"{c.cell.config}-{c.cell.variant}"
            if c.cell.assignment is None or name != base or c.status not in FINISHED:
                continue
            n_cells += 1
            if not positions:
                roster = json.loads((c.run_dir / "config.json").read_text(encoding="utf-8"))["roster"]
                positions = {slot["robot_id"]: list(slot["start"]) for slot in roster}
            for rid, (model, values) in _robot_values(c.run_dir).items():
                model_order += [model] if model not in model_order else []
                start_order += [rid] if rid not in start_order else []
                pairs.setdefault(f"{model}|{rid}", []).append((index, values))
                models.setdefault(model, []).append((index, values))
                starts.setdefault(rid, []).append((index, values))
        out[base] = {
            "cells": n_cells,
            "models": model_order,
            "starts": start_order,
            "start_positions": positions,
            "pairs": aggregate_groups(pairs, ASSIGNMENT_METRICS, resamples, level),
            "by_model": aggregate_groups(models, ASSIGNMENT_METRICS, resamples, level),
            "by_start": aggregate_groups(starts, ASSIGNMENT_METRICS, resamples, level),
        }
    return out


def _relative(path: Path, base: Path) -> str:
    try:
        return str(path.relative_to(base))
    except ValueError:
        return str(path)


def write_reports(
    result: CampaignResult,
    distributed: bool,
    jobs: int | None,
    endpoint: str,
    executor: str = "local",
    mode: str | None = None,
) -> dict[str, Path]:
    """campaign.json/md/png. `mode` None: `distributed` or `in-process` from `distributed`;
    `collected` for a report built by `collect_campaign` (no executor, no jobs)."""
    out = result.out_dir
    status = "interrupted" if result.interrupted else ("complete" if not result.failed else "incomplete")
    statuses: tuple[CellStatus, ...] = get_args(CellStatus)  # done, skipped (done), ..., missing
    counts = {s: result.count(s) for s in statuses}
    mode = mode or ("distributed" if distributed else "in-process")
    doc = {
        "campaign": result.spec.name,
        "spec": result.spec.to_dict(),
        "mode": mode,
        "executor": None if mode == "collected" else executor,
        "endpoint": endpoint if distributed else None,
        "jobs": jobs,
        "status": status,
        "counts": counts,
        "wall_s": round(result.wall_s, 3),
        "cells": [c.to_dict(out) for c in result.cells],
        "aggregate": result.aggregate,
    }
    if result.spec.assignments is not None:
        doc["assignments"] = aggregate_assignments(result.cells)
    files = {
        "json": out / "campaign.json",
        "markdown": out / "campaign.md",
        "figure": out / "campaign_ci.png",
    }
    files["json"].write_bytes(render_json(doc))
    files["markdown"].write_text(render_markdown(result, doc), encoding="utf-8")
    plot_campaign(result, files["figure"])
    return files


METRIC_TITLES: dict[str, str] = {
    "success_rate": "SR",
    "median": "median",
    "mean": "mean",
    "p90": "P90",
    "early_median": "early",
    "late_median": "late",
    "improvement_pct": "I_c %",
    "lbse": "LBSE",
    "wdc_10": "WDC_0.10",
}
METRIC_DIGITS: dict[str, int] = {"success_rate": 3, "lbse": 3, "improvement_pct": 1}


def _fmt(value: Any, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{float(value):.{digits}f}"


def _fmt_agg(block: Mapping[str, Any], digits: int) -> str:
    if block["mean"] is None:
        return f"— (0/{block['n_total']})"
    lo, hi = block["ci"]
    text = f"{_fmt(block['mean'], digits)} [{_fmt(lo, digits)}, {_fmt(hi, digits)}]"
    if block["single_seed"]:
        text += " †"
    if block["n"] < block["n_total"]:
        text += f" ({block['n']}/{block['n_total']})"
    return text


def render_markdown(result: CampaignResult, doc: Mapping[str, Any]) -> str:
    spec = result.spec
    lines = [f"# Campaign `{spec.name}`", ""]
    grid = f"configurations {', '.join(spec.configs)} × seeds {', '.join(map(str, spec.seeds))}"
    if spec.variants:
        grid += f" × variants {', '.join(spec.variants)}" + (" (+ baseline)" if spec.include_baseline else "")
    if spec.assignments is not None:
        grid += f" × LLM-to-start assignments ({spec.assignments})"
    counts = doc["counts"]
    how = f"{doc['mode']}, jobs {doc['jobs']}" if doc["mode"] != "collected" else "collected from the out dir"
    if doc.get("executor") not in (None, "local"):
        how += f", executor {doc['executor']}"
    lines += [
        f"{len(result.cells)} cells: {grid}; {how}; wall {result.wall_s:.1f} s.",
        "",
        f"Status: **{doc['status']}** — " + ", ".join(f"{n} {s}" for s, n in counts.items() if n),
    ]
    lines.append("")
    if spec.overrides:
        lines.append("Overrides: " + ", ".join(f"`{k}={json.dumps(v)}`" for k, v in spec.overrides) + ".")
    for name, ovr in spec.variants.items():
        lines.append(f"Variant `{name}`: " + ", ".join(f"`{k}={json.dumps(v)}`" for k, v in ovr) + ".")
    lines += ["", "## Aggregate across seeds: mean [95 % CI]", ""]
    agg = result.aggregate
    any_block = next(iter(agg.values()), None)
    resamples = any_block["resamples"] if any_block else BOOTSTRAP_RESAMPLES
    header = ["configuration", "seeds", *(METRIC_TITLES[m] for m in SCALAR_METRICS)]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, block in agg.items():
        row = [f"{label}", str(len(block["seeds"]))]
        row += [_fmt_agg(block["metrics"][m], METRIC_DIGITS.get(m, 1)) for m in SCALAR_METRICS]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        f"Percentile bootstrap over seeds (B = {resamples:,} resamples with replacement, fixed seed). "
        "† one seed: the interval is degenerate. (n/m): the metric is defined for n of m seeds.",
    ]
    for label in agg:
        lines += ["", f"## {label}: per seed", ""]
        header = ["seed", "status", "SR", "median [IQR]", "mean", "P90", "early / late", "I_c %", "LBSE",
                  "WDC_0.10", "run dir"]  # fmt: skip
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for c in result.cells:
            if c.cell.label != label:
                continue
            s = c.outcome.summary
            rel = _relative(c.run_dir, result.out_dir)
            if s is None:
                lines.append(f"| {c.cell.seed} | {c.status} |" + " — |" * 8 + f" {rel} |")
                continue
            iqr = s.get("iqr") or [None, None]
            row = [
                str(c.cell.seed),
                c.status,
                f"{s['successes']}/{s['records']}",
                f"{_fmt(s.get('median'))} [{_fmt(iqr[0])}, {_fmt(iqr[1])}]",
                _fmt(s.get("mean")),
                _fmt(s.get("p90")),
                f"{_fmt(s.get('early_median'))} / {_fmt(s.get('late_median'))}",
                _fmt(s.get("improvement_pct")),
                _fmt(s.get("lbse"), 3),
                _fmt(s.get("wdc_10")),
                rel,
            ]
            lines.append("| " + " | ".join(row) + " |")
    for base, block in doc.get("assignments", {}).items():
        lines += _assignment_lines(base, block)
    missing = [c for c in result.cells if c.status == "missing"]
    if missing:
        lines += ["", f"## Missing cells ({len(missing)} of {len(result.cells)})", ""]
        lines += ["Not (completely) in the out dir yet; the aggregates above leave them out.", ""]
        index = {c.key: i for i, c in enumerate(spec.cells())}
        for c in missing:
            where = _relative(c.run_dir, result.out_dir)
            lines.append(
                f"- `{c.cell.key}` (cell index {index.get(c.cell.key, '?')}): no complete run in `{where}`"
            )
    failures = [c for c in result.cells if c.status == "failed"]
    if failures:
        lines += ["", "## Failures", ""]
        for c in failures:
            log = _relative(partial_dir(c.run_dir) / "error.log", result.out_dir)
            lines.append(f"- `{c.cell.key}`: {c.outcome.error} (traceback: `{log}` when the cell wrote one)")
    return "\n".join(lines) + "\n"


def _assignment_lines(base: str, block: Mapping[str, Any]) -> list[str]:
    """Model x start table: mean completion ticks [95 % CI] and success rate [95 % CI]."""

    def text(agg: Mapping[str, Any] | None) -> str:
        if agg is None:
            return "—"
        mean, sr = agg["metrics"]["mean"], agg["metrics"]["success_rate"]
        return f"{_fmt_agg(mean, 1)}; SR {_fmt_agg(sr, 3)}"

    lines = [
        "",
        f"## LLM-to-start assignments: {base}",
        "",
        f"{block['cells']} finished cells (seeds x assignments). Each entry: mean completion ticks of the"
        " robot's successful rounds [95 % CI]; SR = its success rate [95 % CI]; one value per cell in which"
        " that model ran on that start (rows: models; columns: starts, i.e. robot slots); † one cell: the"
        " interval is degenerate.",
        "",
    ]
    where = block.get("start_positions", {})
    header = ["model", *(f"{rid} {tuple(where[rid])}" if rid in where else rid for rid in block["starts"])]
    header.append("all starts")
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for model in block["models"]:
        row = [model, *(text(block["pairs"].get(f"{model}|{rid}")) for rid in block["starts"])]
        row.append(text(block["by_model"].get(model)))
        lines.append("| " + " | ".join(row) + " |")
    last = ["all models", *(text(block["by_start"].get(rid)) for rid in block["starts"]), ""]
    lines.append("| " + " | ".join(last) + " |")
    return lines


PLOT_METRICS: tuple[tuple[str, str], ...] = (
    ("success_rate", "success rate SR  (↑ better)"),
    ("median", "median completion ticks  (↓ better)"),
    ("p90", "P90 completion ticks  (↓ better)"),
    ("lbse", "LBSE  (↑ better)"),
    ("wdc_10", "WDC$_{0.10}$ worst-decile ticks  (↓ better)"),
    ("improvement_pct", "early→late improvement I$_c$ %  (↑ better)"),
)


def _seed_text(seeds: Sequence[int]) -> str:
    ordered = sorted(seeds)
    if len(ordered) > 2 and ordered == list(range(ordered[0], ordered[-1] + 1)):
        return f"seeds {ordered[0]}–{ordered[-1]}"
    return "seed " + str(ordered[0]) if len(ordered) == 1 else "seeds " + ", ".join(map(str, ordered))


def plot_campaign(result: CampaignResult, path: Path) -> None:
    """Per metric panel: each configuration's across-seed mean with its 95 % CI, seeds as faint dots."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    agg = result.aggregate
    labels = list(agg)
    configs = list(dict.fromkeys(block["config"] for block in agg.values()))
    palette = ["#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3", "#8C8C8C"]
    color_of = {c: palette[i % len(palette)] for i, c in enumerate(configs)}
    crowded = len(labels) > 6
    fig = Figure(figsize=(min(max(11.0, 0.75 * len(labels) * 3), 24.0), 7.6), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3, squeeze=False).ravel()
    xs = list(range(len(labels)))
    for ax, (metric, title) in zip(axes, PLOT_METRICS, strict=True):
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3, linewidth=0.6)
        ax.set_axisbelow(True)
        for spine in ("top", "right"):
            ax.spines[spine].set_visible(False)
        ticks = []
        for x, label in zip(xs, labels, strict=True):
            block = agg[label]["metrics"][metric]
            color = color_of[agg[label]["config"]]
            ticks.append(
                label if block["n"] == block["n_total"] else f"{label}\n{block['n']}/{block['n_total']} seeds"
            )
            pts = [v for v in block["values"] if v is not None]
            if pts:  # a strip of seed dots left of the mean, deterministic jitter
                offsets = [-0.17 + 0.05 * (((i * 7) % 5) - 2) / 2 for i in range(len(pts))]
                ax.scatter([x + o for o in offsets], pts, s=18, color=color, alpha=0.45, linewidths=0,
                           zorder=2)  # fmt: skip
            if block["mean"] is None:
                ax.text(x, 0.5, "n/a", transform=ax.get_xaxis_transform(), ha="center", fontsize=8,
                        color="0.5")  # fmt: skip
                continue
            lo, hi = block["ci"]
            mean = block["mean"]
            ax.errorbar([x + 0.06], [mean], yerr=[[mean - lo], [hi - mean]], fmt="o", color=color,
                        ecolor=color, elinewidth=2.0, capsize=5, capthick=1.6, markersize=7,
                        markeredgecolor="white", zorder=3)  # fmt: skip
        ax.set_xticks(xs)
        ax.set_xticklabels(ticks, rotation=30 if crowded else 0, ha="right" if crowded else "center",
                           fontsize=9)  # fmt: skip
        ax.set_xlim(-0.6, len(labels) - 0.4)
        ax.margins(y=0.12)
        if metric == "success_rate":
            low = min((v for b in agg.values() for v in b["metrics"][metric]["values"] if v is not None),
                      default=0.0)  # fmt: skip
            ax.set_ylim(max(0.0, min(low, 0.9) - 0.05), 1.02)
        if metric == "improvement_pct":
            ax.axhline(0.0, color="0.4", linewidth=0.8, linestyle="--", zorder=1)
    fig.suptitle(
        f"Campaign {result.spec.name}: mean over {_seed_text(result.spec.seeds)} with 95 % "
        "percentile-bootstrap CI (bars); dots = individual seeds",
        fontsize=11,
    )
    fig.savefig(path)
