"""Reading run directories for the report: which runs, their records, config.json, summary.json
cross-checks, llm_calls.jsonl and evals.csv, as one `RunData` per configuration.

Every metric is recomputed from records.csv with `shared.metrics.summary.summarize`; each
summary.json found (the run's and, for a `--config all` child, its parent's) is compared with the
recomputed values, and a disagreement becomes a `Finding` (a warning line in the report).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from contracts import messages as m
from shared.evaluation import eval_outcomes
from shared.exports import read_rows
from shared.metrics.report_data import order_configs, outcomes_from_records, robot_order, summary_mismatches
from shared.metrics.summary import RoundOutcome, summarize

EVALS_CSV = "evals.csv"


class ReportError(ValueError):
    """A run directory cannot be read (no records.csv anywhere, unreadable files)."""


@dataclass(frozen=True)
class Finding:
    """A warning of the report: one headline, optional detail lines."""

    text: str
    details: tuple[str, ...] = ()


@dataclass
class RunData:
    """One configuration's run directory, loaded."""

    path: Path
    config: str
    run_id: str
    seed: int | None
    rounds: int
    max_ticks: int
    factors: dict[str, Any]
    roster: list[tuple[str, str]]
    """(robot_id, model) in roster order (robots only in the records follow)."""
    outcomes: list[RoundOutcome]
    llm_calls: list[dict[str, Any]] | None
    """None when llm_calls.jsonl is absent."""
    summary: dict[str, Any]
    """Recomputed from records.csv."""
    label: str = ""
    """Column name in the tables: the configuration, disambiguated when it repeats."""
    checks: list[str] = field(default_factory=list)
    """Cross-checks that passed, e.g. "summary.json"."""
    warnings: list[Finding] = field(default_factory=list)
    evals: list[RoundOutcome] | None = None
    """The evaluation episodes of evals.csv (round = the round each followed); None without."""
    eval_summary: dict[str, Any] | None = None
    """Section 7's metrics over the evaluation episodes."""


def default_out_dir(run_dirs: Sequence[Path]) -> Path:
    """The CLI's default: FIRST_RUN_DIR/report."""
    if not run_dirs:
        raise ReportError("no run directory given")
    return Path(run_dirs[0]) / "report"


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ReportError(f"{path}: cannot read JSON ({exc})") from exc


def _read_jsonl(path: Path, warnings: list[Finding]) -> list[dict[str, Any]]:
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError as exc:
            warnings.append(Finding(f"{path.name} line {number} is not valid JSON ({exc}); skipped"))
            continue
        if isinstance(row, dict):
            rows.append(row)
        else:
            warnings.append(Finding(f"{path.name} line {number} is not a JSON object; skipped"))
    return rows


def _config_name(path: Path) -> str:
    """The configuration label of a run directory: config.json, else records.csv, else its name."""
    cfg_file = path / "config.json"
    if cfg_file.is_file():
        data = _read_json(cfg_file)
        if isinstance(data, dict) and data.get("config"):
            return str(data["config"])
    try:
        records = read_rows(m.RecordRow, path / "records.csv")
    except (OSError, ValueError):  # load_run reports it
        return path.name
    if records and records[0].config:
        return records[0].config
    return path.name


def expand_run_dirs(run_dirs: Sequence[Path]) -> list[tuple[Path, Path | None]]:
    """(run directory, parent directory or None) for every configuration to report.

    A directory holding records.csv is one run; otherwise its subdirectories holding one are
    (a `--config all` parent). The result is ordered C1..C4, then others alphabetically; runs of
    the same configuration keep the order given. A directory given twice is reported once.
    """
    found: list[tuple[Path, Path | None]] = []
    seen: set[Path] = set()
    for given in run_dirs:
        path = Path(given)
        if not path.is_dir():
            raise ReportError(f"{path}: not a directory")
        if (path / "records.csv").is_file():
            candidates: list[tuple[Path, Path | None]] = [(path, None)]
        else:
            children = sorted(p for p in path.iterdir() if p.is_dir() and (p / "records.csv").is_file())
            if not children:
                raise ReportError(f"{path}: no records.csv here or in its subdirectories")
            candidates = [(child, path) for child in children]
        for run, parent in candidates:
            key = run.resolve()
            if key not in seen:
                seen.add(key)
                found.append((run, parent))
    names = [_config_name(run) for run, _ in found]
    order = order_configs(dict.fromkeys(names))
    return [
        pair
        for _, _, pair in sorted(
            ((order.index(name), i, pair) for i, (name, pair) in enumerate(zip(names, found, strict=True))),
            key=lambda t: (t[0], t[1]),
        )
    ]


def _stored_block(document: Any, config: str) -> Mapping[str, Any] | None:
    """The `configurations[config]` block of a summary.json document, if there is one."""
    if isinstance(document, dict):
        configurations = document.get("configurations")
        if isinstance(configurations, dict):
            block = configurations.get(config)
            if isinstance(block, dict):
                return block
    return None


def load_run(path: Path, parent: Path | None = None) -> RunData:
    """Read one run directory, recompute its metrics and cross-check every summary.json found."""
    warnings: list[Finding] = []
    records_file = path / "records.csv"
    try:
        records = read_rows(m.RecordRow, records_file)
    except OSError as exc:
        raise ReportError(f"{records_file}: cannot read ({exc})") from exc
    except ValueError as exc:
        raise ReportError(f"{records_file}: not a records.csv export (bad or missing cell: {exc})") from exc
    outcomes = outcomes_from_records(records)

    factors: dict[str, Any] = {}
    if (path / "config.json").is_file():
        data = _read_json(path / "config.json")
        factors = data if isinstance(data, dict) else {}
    else:
        warnings.append(
            Finding("config.json is missing: K, T_max and the roster are inferred from records.csv")
        )

    configs_in_records = list(dict.fromkeys(r.config for r in records))
    config = str(factors.get("config") or (configs_in_records[0] if configs_in_records else path.name))
    if len(configs_in_records) > 1:
        warnings.append(Finding(f"records.csv mixes configurations {configs_in_records} (SPEC 9 forbids it)"))
    run_ids = list(dict.fromkeys(r.run_id for r in records))
    run_id = str(factors.get("run_id") or (run_ids[0] if run_ids else ""))
    seed_value = factors.get("seed", records[0].seed if records else None)
    seed = int(seed_value) if seed_value not in (None, "") else None

    rounds = factors.get("rounds")
    if not isinstance(rounds, int):
        rounds = max((o.round for o in outcomes), default=0)
        warnings.append(
            Finding(f"rounds K not in config.json; using the largest round in records.csv ({rounds})")
        )
    max_ticks = factors.get("max_ticks")
    if not isinstance(max_ticks, int):
        timeouts = [o.finish_tick for o in outcomes if not o.success]
        max_ticks = max(timeouts or [o.finish_tick for o in outcomes] or [0])
        warnings.append(Finding(f"max_ticks T_max not in config.json; inferred {max_ticks} from records.csv"))

    roster: list[tuple[str, str]] = []
    for slot in factors.get("roster") or []:
        if isinstance(slot, dict) and slot.get("robot_id"):
            roster.append((str(slot["robot_id"]), str(slot.get("model") or "")))
    models = {r.robot_id: r.model for r in records}
    known = {robot for robot, _ in roster}
    roster += [(robot, models[robot]) for robot in robot_order([], outcomes) if robot not in known]

    expected = len(roster) * rounds
    if len(outcomes) != expected:
        warnings.append(
            Finding(
                f"records.csv has {len(outcomes)} robot-round rows, expected N x K = {len(roster)} x {rounds}"
                f" = {expected}"
            )
        )

    summary = summarize(outcomes, rounds, max_ticks, [robot for robot, _ in roster])
    checks: list[str] = []
    sources = [(path / "summary.json", "summary.json")]
    if parent is not None:
        sources.append((parent / "summary.json", f"{parent.name}/summary.json"))
    for file, name in sources:
        if not file.is_file():
            warnings.append(
                Finding(f"{name} is missing: nothing to cross-check the recomputed metrics against")
            )
            continue
        stored = _stored_block(_read_json(file), config)
        if stored is None:
            warnings.append(Finding(f"{name} has no block for configuration {config}"))
            continue
        mismatches = summary_mismatches(summary, stored)
        if mismatches:
            keys = ", ".join(line.split(":")[0].split("[")[0] for line in mismatches)
            warnings.append(
                Finding(
                    f"{name} disagrees with the metrics recomputed from records.csv on {len(mismatches)} "
                    f"metric(s) ({keys}); the tables and figures use records.csv "
                    "(details: summary.json value vs recomputed value)",
                    tuple(mismatches),
                )
            )
        else:
            checks.append(name)

    llm_file = path / "llm_calls.jsonl"
    llm_calls = _read_jsonl(llm_file, warnings) if llm_file.is_file() else None
    run = RunData(
        path=path,
        config=config,
        run_id=run_id,
        seed=seed,
        rounds=rounds,
        max_ticks=max_ticks,
        factors=factors,
        roster=roster,
        outcomes=outcomes,
        llm_calls=llm_calls,
        summary=summary,
        checks=checks,
        warnings=warnings,
    )
    problem = load_evals(run)
    if problem:
        run.warnings.append(Finding(problem))
    return run


def load_evals(run: RunData) -> str | None:
    """Read the run's evals.csv (if any) into `run.evals` and its Table II metrics into
    `run.eval_summary`; a malformed file is left out and its problem returned (a report warning)."""
    path = run.path / EVALS_CSV
    if not path.is_file():
        return None
    try:
        outcomes = eval_outcomes([row.model_dump() for row in read_rows(m.EvalRow, path)])
    except (OSError, ValueError) as exc:
        return f"{EVALS_CSV} is not an evaluation export ({exc}); left out"
    run.evals = outcomes
    run.eval_summary = summarize(outcomes, run.rounds, run.max_ticks, [robot for robot, _ in run.roster])
    return None


def assign_labels(runs: Sequence[RunData]) -> None:
    """The configuration name, or "C4 #2" etc. when one configuration appears more than once."""
    counts: dict[str, int] = {}
    totals = {run.config: sum(1 for r in runs if r.config == run.config) for run in runs}
    for run in runs:
        counts[run.config] = counts.get(run.config, 0) + 1
        run.label = run.config if totals[run.config] == 1 else f"{run.config} #{counts[run.config]}"
