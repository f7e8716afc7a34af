"""The report of one or more run directories: Markdown with the paper's Tables II-IV, Figures 2-3
as PNGs, and an accounting of the LLM calls (SPEC section 9).

`build_report(run_dirs, out_dir)` accepts single-configuration run directories and multi-
configuration parent directories (`crossllm run --config all` writes DIR/C1 .. DIR/C4), recomputes
every metric from records.csv with `shared.metrics.summary.summarize` and cross-checks it against the
summary.json files it finds; a disagreement becomes a warning line in the report, never silence.
Configurations are shown in the order C1..C4, then others alphabetically.

The data preparation is `shared.report_data` (pure); this module reads files, writes Markdown and
draws with matplotlib's object API on the Agg canvas (no pyplot, no global backend switch).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from crossllm.report_eval import EVAL_PNG, draw_eval_vs_training, eval_markdown, load_evals
from crossllm.report_world import PATHS_PNG, draw_world_paths, world_markdown
from shared.metrics.report_data import (
    PAPER_SCALE,
    LlmAccount,
    PiecewiseScale,
    TracePoint,
    completion_box,
    describe_config,
    jitter_offsets,
    llm_accounting,
    order_configs,
    outcomes_from_records,
    pooled_trace,
    robot_labels,
    robot_order,
    robot_traces,
    stack_levels,
    summary_mismatches,
)
from shared.metrics.summary import RoundOutcome, summarize
from shared.metrics.tables import MISSING, PAPER_RESULTS, fmt_number, table_ii, table_iii, table_iv

REPORT_MD = "report.md"
FIG2_PNG = "fig2_trajectories.png"
FIG3_PNG = "fig3_completion.png"
PAPER_SHAPE = {"N": 3, "K": 30, "T_max": 1000}
"""The paper's N, K and T_max; the reference values are only like-for-like under them."""

ROBOT_COLORS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
"""Okabe-Ito, colour-blind safe; robot i keeps colour i in every panel."""
ROBOT_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
CONFIG_COLORS = ("#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3", "#8C8C8C")


class ReportError(ValueError):
    """A run directory cannot be read (no records.csv anywhere, unreadable files)."""


@dataclass(frozen=True)
class Finding:
    """A warning of the report: one headline, optional detail lines."""

    text: str
    details: tuple[str, ...] = ()


@dataclass(frozen=True)
class ReportPaths:
    """What `build_report` wrote, and the warnings it put in the report."""

    out_dir: Path
    markdown: Path
    fig2: Path
    fig3: Path
    warnings: tuple[str, ...] = ()
    fig_eval: Path | None = None
    """The evaluation-vs-training figure, when a run has evals.csv (issue #11 item 1)."""
    fig_world: Path | None = None
    """The paths-in-the-world figure, when a run has obstacles (issue #11 item 2)."""

    @property
    def files(self) -> tuple[Path, ...]:
        extra = tuple(p for p in (self.fig_eval, self.fig_world) if p)
        return (self.markdown, self.fig2, self.fig3, *extra)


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


# ---------------------------------------------------------------- loading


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


def _read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _config_name(path: Path) -> str:
    """The configuration label of a run directory: config.json, else records.csv, else its name."""
    cfg_file = path / "config.json"
    if cfg_file.is_file():
        data = _read_json(cfg_file)
        if isinstance(data, dict) and data.get("config"):
            return str(data["config"])
    with (path / "records.csv").open(newline="", encoding="utf-8") as fh:
        first = next(csv.DictReader(fh), None)
    if first and first.get("config"):
        return first["config"]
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
        records = _read_csv(records_file)
        outcomes = outcomes_from_records(records)
    except (OSError, csv.Error) as exc:
        raise ReportError(f"{records_file}: cannot read ({exc})") from exc
    except (KeyError, ValueError, TypeError) as exc:
        raise ReportError(f"{records_file}: not a records.csv export (bad or missing cell: {exc})") from exc

    factors: dict[str, Any] = {}
    if (path / "config.json").is_file():
        data = _read_json(path / "config.json")
        factors = data if isinstance(data, dict) else {}
    else:
        warnings.append(
            Finding("config.json is missing: K, T_max and the roster are inferred from records.csv")
        )

    configs_in_records = list(dict.fromkeys(r.get("config", "") for r in records))
    config = str(factors.get("config") or (configs_in_records[0] if configs_in_records else path.name))
    if len(configs_in_records) > 1:
        warnings.append(Finding(f"records.csv mixes configurations {configs_in_records} (SPEC 9 forbids it)"))
    run_ids = list(dict.fromkeys(r.get("run_id", "") for r in records))
    run_id = str(factors.get("run_id") or (run_ids[0] if run_ids else ""))
    seed_value = factors.get("seed", records[0].get("seed") if records else None)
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
    models = {r["robot_id"]: r.get("model", "") for r in records}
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


def _assign_labels(runs: Sequence[RunData]) -> None:
    """The configuration name, or "C4 #2" etc. when one configuration appears more than once."""
    counts: dict[str, int] = {}
    totals = {run.config: sum(1 for r in runs if r.config == run.config) for run in runs}
    for run in runs:
        counts[run.config] = counts.get(run.config, 0) + 1
        run.label = run.config if totals[run.config] == 1 else f"{run.config} #{counts[run.config]}"


# ---------------------------------------------------------------- figure helpers


def _grid(count: int) -> tuple[int, int]:
    if count <= 3:
        return 1, max(count, 1)
    if count == 4:
        return 2, 2
    return (count + 2) // 3, 3


def _save(fig: Figure, path: Path) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=150, metadata={"Software": None})


def _robot_styles(runs: Sequence[RunData]) -> tuple[dict[str, int], dict[str, str]]:
    """Global robot index (colour / marker) and label, over every run's roster in order."""
    roster: dict[str, str] = {}
    for run in runs:
        for robot, model in run.roster:
            roster.setdefault(robot, model)
    index = {robot: i for i, robot in enumerate(roster)}
    return index, robot_labels(list(roster.items()))


def _draw_axis_break(ax: Axes, position: float) -> None:
    """A gap with two slanted strokes on the left spine, and a faint guide line across the panel."""
    trans = ax.get_yaxis_transform()  # x in axes fraction, y in data
    ax.axhline(position, color="0.55", lw=0.6, ls=(0, (1, 2)), zorder=1)
    ax.plot(
        [-0.012, 0.012],
        [position - 0.012, position + 0.012],
        transform=trans,
        color="white",
        lw=5.0,
        clip_on=False,
        zorder=5,
        solid_capstyle="butt",
    )
    for offset in (-0.011, 0.011):
        ax.plot(
            [-0.014, 0.014],
            [position + offset - 0.010, position + offset + 0.010],
            transform=trans,
            color="black",
            lw=0.9,
            clip_on=False,
            zorder=6,
        )


POOLED = "__pooled__"
"""The stacking key of the pooled median's labels at the upper boundary."""
LABEL_STEP = 0.045
"""Vertical spacing (axis units, the scale's height being 1) of stacked labels above the boundary."""


@dataclass
class _Panel:
    run: RunData
    traces: dict[str, list[TracePoint]]
    pooled: list[TracePoint]
    levels: dict[tuple[int, str], int]
    """(round, robot or POOLED) -> stacking level of its label above the upper boundary."""


def _panel_data(run: RunData, scale: PiecewiseScale) -> _Panel:
    traces = robot_traces(run.outcomes, [r for r, _ in run.roster], run.max_ticks, scale)
    pooled = pooled_trace(run.outcomes, run.rounds, run.max_ticks, scale)
    marks = [(p.round, robot) for robot, pts in traces.items() for p in pts if p.placement.label]
    # The pooled median is labelled only where no robot shows the same label already (with N odd
    # the median is one of the robots' values).
    shown = {(p.round, p.placement.label) for pts in traces.values() for p in pts if p.placement.label}
    marks += [
        (p.round, POOLED) for p in pooled if p.placement.label and (p.round, p.placement.label) not in shown
    ]
    return _Panel(run, traces, pooled, stack_levels(marks))


def _top_label(ax: Axes, x: int, top: float, level: int, text: str, color: str, bold: bool) -> None:
    """A label stacked `level` rows above the upper boundary `top` of the scaled axis."""
    ax.text(
        x,
        top + 0.012 + LABEL_STEP * level,
        text,
        color=color,
        fontsize=6.5,
        fontweight="bold" if bold else "normal",
        ha="center",
        va="bottom",
        zorder=5,
    )


def _draw_panel(
    ax: Axes,
    panel: _Panel,
    scale: PiecewiseScale,
    ylim_top: float,
    index: Mapping[str, int],
    labels: Mapping[str, str],
    handles: dict[str, Line2D],
) -> None:
    top = scale.top_position
    ticks = scale.ticks()
    ax.axhspan(top, ylim_top, color="0.93", lw=0, zorder=0)
    ax.axhline(top, color="0.35", lw=0.8, zorder=1)
    for tick in ticks:
        ax.axhline(tick.position, color="0.88", lw=0.5, zorder=0)
    for value in scale.break_values:
        _draw_axis_break(ax, scale.forward(value))

    for robot, points in panel.traces.items():
        if not points:
            continue
        i = index.get(robot, len(index))
        color = ROBOT_COLORS[i % len(ROBOT_COLORS)]
        marker = ROBOT_MARKERS[i % len(ROBOT_MARKERS)]
        label = labels.get(robot, robot)
        (line,) = ax.plot(
            [p.round for p in points],
            [p.placement.position for p in points],
            color=color,
            marker=marker,
            ms=3.4,
            lw=1.1,
            mec="white",
            mew=0.4,
            zorder=3,
            label=label,
        )
        handles.setdefault(label, line)
        for p in points:
            if p.placement.label is None:
                continue
            ax.plot(
                [p.round],
                [top],
                marker=marker if p.success else "x",
                color=color,
                ms=5,
                mew=1.4,
                zorder=4,
                clip_on=False,
            )
            _top_label(ax, p.round, top, panel.levels[(p.round, robot)], p.placement.label, color, bold=True)
    if panel.pooled:
        (line,) = ax.plot(
            [p.round for p in panel.pooled],
            [p.placement.position for p in panel.pooled],
            color="black",
            ls="--",
            lw=1.5,
            zorder=4,
            label="pooled median",
        )
        handles.setdefault("pooled median", line)
        for p in panel.pooled:
            level = panel.levels.get((p.round, POOLED))
            if level is not None and p.placement.label is not None:
                _top_label(ax, p.round, top, level, p.placement.label, "black", bold=False)

    rounds = panel.run.rounds
    ax.set_ylim(-0.02, ylim_top)
    ax.set_yticks([t.position for t in ticks], labels=[t.label for t in ticks])
    ax.set_xlim(0.5, rounds + 0.5)
    step = 5 if rounds > 12 else 1
    ax.set_xticks(sorted({1, *range(step, rounds + 1, step)}))
    ax.tick_params(labelsize=8)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def draw_trajectories(runs: Sequence[RunData], path: Path, scale: PiecewiseScale = PAPER_SCALE) -> None:
    """Figure 2: completion ticks over rounds, one panel per configuration, one curve per robot.

    The y axis is the paper's piecewise-linear scale (`report_data.PAPER_SCALE`): data are
    mapped to axis positions and the ticks carry the tick values; a shaded band above the upper
    boundary holds the labels of clipped values and timeouts.
    """
    index, labels = _robot_styles(runs)
    nrows, ncols = _grid(len(runs))
    panels = [_panel_data(run, scale) for run in runs]
    max_stack = max([1, *(lvl + 1 for panel in panels for lvl in panel.levels.values())])
    ylim_top = scale.top_position + 0.03 + LABEL_STEP * max_stack  # one headroom for every panel

    fig = Figure(figsize=(5.2 * ncols, 3.4 * nrows + 0.55), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    handles: dict[str, Line2D] = {}
    for n, panel in enumerate(panels):
        ax: Axes = axes[n // ncols][n % ncols]
        _draw_panel(ax, panel, scale, ylim_top, index, labels, handles)
        ax.set_title(
            f"({chr(ord('a') + n)}) {panel.run.label}: {describe_config(panel.run.factors)}", fontsize=9.5
        )
        if n % ncols == 0:
            ax.set_ylabel("Completion ticks", fontsize=9)
        if n + ncols >= len(panels):  # the lowest panel of its column
            ax.set_xlabel("Round", fontsize=9)
    for n in range(len(panels), nrows * ncols):
        axes[n // ncols][n % ncols].set_visible(False)

    if any(not o.success for run in runs for o in run.outcomes):
        handles["timeout (TO), drawn at the top"] = Line2D(
            [], [], color="0.3", marker="x", ls="none", ms=5, mew=1.4
        )
    if handles:
        fig.legend(
            list(handles.values()),
            list(handles),
            loc="outside lower center",
            ncol=min(len(handles), {1: 2, 2: 5}.get(ncols, 6)),  # what fits in the figure's width
            fontsize=8.5,
            frameon=False,
        )
    _save(fig, path)


def draw_completion(runs: Sequence[RunData], path: Path) -> None:
    """Figure 3: successful completion ticks by configuration (IQR box, median, P5-P95 whiskers)."""
    fig = Figure(figsize=(max(4.2, 1.35 * len(runs) + 1.8), 4.3), layout="constrained")
    ax = fig.subplots()
    stats: list[dict[str, Any]] = []
    colors: list[str] = []
    positions: list[int] = []
    names: list[str] = []
    for n, run in enumerate(runs, start=1):
        box = completion_box(run.outcomes)
        timeouts = sum(1 for o in run.outcomes if not o.success)
        note = f"n = {box.successes if box else 0}" + (f"\n{timeouts} TO excluded" if timeouts else "")
        names.append(f"{run.label}\n{note}")
        color = CONFIG_COLORS[(n - 1) % len(CONFIG_COLORS)]
        if box is None:
            ax.text(
                n,
                0.5,
                "no successes",
                transform=ax.get_xaxis_transform(),
                ha="center",
                fontsize=8,
                color="0.4",
            )
            continue
        stats.append(
            {
                "med": box.median,
                "q1": box.p25,
                "q3": box.p75,
                "whislo": box.p5,
                "whishi": box.p95,
                "fliers": [],
                "label": run.label,
            }
        )
        positions.append(n)
        colors.append(color)
        offsets = jitter_offsets(len(box.values), seed=n, half_width=0.17)
        ax.scatter([n + dx for dx in offsets], box.values, s=10, color=color, alpha=0.55, lw=0, zorder=2)
    if stats:
        artists = ax.bxp(
            stats,
            positions=positions,
            widths=0.52,
            showfliers=False,
            patch_artist=True,
            boxprops={"edgecolor": "0.15", "linewidth": 1.1},
            medianprops={"color": "black", "linewidth": 2.0, "solid_capstyle": "butt"},
            whiskerprops={"color": "0.15", "linewidth": 1.0},
            capprops={"color": "0.15", "linewidth": 1.0},
            manage_ticks=False,
            zorder=3,
        )
        for patch, color in zip(artists["boxes"], colors, strict=True):
            patch.set_facecolor((*to_rgb(color), 0.18))
            patch.set_zorder(1.5)  # the fill behind the points; median, whiskers and caps above them
    ax.text(
        0.99,
        0.98,
        "box: IQR, bar: median, whiskers: P5-P95\npoints: successful records (jittered); timeouts excluded",
        transform=ax.transAxes,
        ha="right",
        va="top",
        fontsize=7,
        color="0.35",
    )
    ax.set_xticks(range(1, len(runs) + 1), labels=names)
    ax.set_xlim(0.4, len(runs) + 0.6)
    ax.set_ylim(0, None if stats else 100)
    ax.set_ylabel("Successful completion ticks", fontsize=9)
    ax.set_title("Successful completion ticks by configuration", fontsize=10)
    ax.grid(axis="y", color="0.9", lw=0.6)
    ax.set_axisbelow(True)
    ax.tick_params(labelsize=8)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    _save(fig, path)


# ---------------------------------------------------------------- Markdown


def _cell(value: float | None, digits: int = 1) -> str:
    return fmt_number(value, digits) if value is not None else MISSING


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align: str = "") -> str:
    """A pipe table; `align` has one letter per column, l or r (default: first left, rest right)."""
    align = align or "l" + "r" * (len(header) - 1)
    rule = "|" + "|".join(":---" if a == "l" else "---:" for a in align) + "|"
    lines = ["| " + " | ".join(header) + " |", rule]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _llm_section(run: RunData) -> list[str]:
    out = [f"### {run.label}", ""]
    if run.llm_calls is None:
        return [*out, "No llm_calls.jsonl in this run directory.", ""]
    if not run.llm_calls:
        return [*out, "llm_calls.jsonl is empty: no LLM call was made.", ""]
    labels = robot_labels(run.roster)
    per_robot = llm_accounting(run.llm_calls, [r for r, _ in run.roster])
    groups: list[tuple[str, LlmAccount]] = [(labels.get(r, r), acc) for r, acc in per_robot.items()]
    groups.append(("**all**", llm_accounting([{**c, "robot_id": "*"} for c in run.llm_calls])["*"]))

    def stages(acc: LlmAccount) -> str:
        return ", ".join(f"{name} {count}" for name, count in acc.stages.items())

    cost_rows = [
        [
            name,
            str(acc.calls),
            stages(acc),
            f"{_cell(acc.latency_p50_ms)} / {_cell(acc.latency_p90_ms)}",
            f"{acc.prompt_tokens} ({_cell(acc.prompt_tokens_mean)})",
            f"{acc.completion_tokens} ({_cell(acc.completion_tokens_mean)})",
        ]
        for name, acc in groups
    ]
    out.append(
        _md_table(
            [
                "Robot (model)",
                "Calls",
                "Stages",
                "Latency p50 / p90 (ms)",
                "Prompt tokens sum (mean)",
                "Completion tokens sum (mean)",
            ],
            cost_rows,
            "lrlrrr",
        )
    )
    quality_rows = [
        [
            name,
            f"{acc.parsed}/{acc.calls} ({_cell(acc.parsed_pct)} %)",
            f"{acc.fallback_default} / {acc.fallback_previous}",
            f"{acc.clamped_fields} ({acc.clamped_calls})",
            f"{acc.defaulted_fields} ({acc.defaulted_calls})",
            str(acc.errors),
        ]
        for name, acc in groups
    ]
    out.append(
        _md_table(
            [
                "Robot (model)",
                "Parsed (valid %)",
                "Fallbacks default / previous",
                "Clamped fields (calls)",
                "Defaulted fields (calls)",
                "Errors",
            ],
            quality_rows,
        )
    )
    total = groups[-1][1]
    notes = []
    if total.clamped_by_field:
        notes.append("Clamped fields: " + ", ".join(f"`{k}` x{v}" for k, v in total.clamped_by_field.items()))
    if total.defaulted_by_field:
        notes.append(
            "Defaulted fields: " + ", ".join(f"`{k}` x{v}" for k, v in total.defaulted_by_field.items())
        )
    if total.errors:
        notes.append("Top errors: " + "; ".join(f"`{msg}` x{count}" for msg, count in total.top_errors))
    if total.has_http:
        statuses = ", ".join(f"{code}: {count}" for code, count in total.http_statuses.items()) or "none"
        notes.append(f"HTTP statuses: {statuses}; retries: {total.retries} over {total.retried_calls} calls")
    else:
        notes.append("No HTTP status or retry recorded (in-process / stub backend).")
    out += [f"- {note}" for note in notes]
    return [*out, ""]


def _shape_note(runs: Sequence[RunData]) -> str | None:
    differs = []
    for run in runs:
        if run.config not in PAPER_RESULTS:
            continue
        shape = {"N": len(run.roster), "K": run.rounds, "T_max": run.max_ticks}
        diff = [f"{k} = {shape[k]}" for k in PAPER_SHAPE if shape[k] != PAPER_SHAPE[k]]
        if diff:
            differs.append(f"{run.label} ({', '.join(diff)})")
    if not differs:
        return None
    return (
        "The paper's values are for N = 3 robots, K = 30 rounds, T_max = 1000 ticks; "
        f"these runs differ: {'; '.join(differs)}. Compare with care."
    )


def render_markdown(runs: Sequence[RunData], fig2: str, fig3: str, fig_eval: str = EVAL_PNG) -> str:
    summaries = {run.label: run.summary for run in runs}
    _, labels = _robot_styles(runs)
    paper_configs = [run.label for run in runs if run.label in PAPER_RESULTS]
    lines = [f"# crossllm report: {', '.join(run.label for run in runs)}", ""]
    lines += [
        "Metrics are recomputed from each run's `records.csv` (SPEC section 7) and cross-checked against "
        "its `summary.json`."
        + (
            f" Rows marked *paper* give the paper's published values ({', '.join(paper_configs)})."
            if paper_configs
            else ""
        ),
        "",
        "## Runs",
        "",
    ]
    run_rows = []
    for run in runs:
        llm = run.factors.get("llm") if isinstance(run.factors.get("llm"), dict) else {}
        backend = str(llm.get("backend", MISSING)) if llm else MISSING
        faults = str(llm.get("stub_faults") or "") if llm else ""
        run_rows.append(
            [
                run.label,
                f"`{run.run_id}`",
                str(run.seed) if run.seed is not None else MISSING,
                describe_config(run.factors) if run.factors else MISSING,
                str(len(run.roster)),
                str(run.rounds),
                str(run.max_ticks),
                backend + (f" (faults {faults})" if faults else ""),
                f"`{run.path}`",
            ]
        )
    lines.append(
        _md_table(
            ["Config.", "Run id", "Seed", "Factors", "N", "K", "T_max", "LLM backend", "Directory"],
            run_rows,
            "llrlrrrll",
        )
    )
    lines += ["## Checks", ""]
    warnings = [(run.label, w) for run in runs for w in run.warnings]
    for run in runs:
        if run.checks:
            lines.append(f"- OK {run.label}: recomputed metrics agree with {', '.join(run.checks)}.")
    for label, finding in warnings:
        lines.append(f"- **WARNING** {label}: {finding.text}")
        lines += [f"  - `{detail}`" for detail in finding.details]
    note = _shape_note(runs)
    if note:
        lines.append(f"- Note: {note}")
    lines.append("")

    lines += [
        "## Table II: overall performance",
        "",
        "Completion-time statistics use successful records only (timeouts excluded); P90 is the 90th "
        "percentile of successful completion ticks; percentiles interpolate linearly. Early and late "
        "medians pool the successful records of the first and last min(5, K) rounds; "
        'I_c = 100 (M_early - M_late) / M_early. "–" marks a metric without data.',
        "",
        table_ii(summaries, reference=True, markdown=True),
        "## Table III: complementary efficiency and slow-tail summaries",
        "",
        "LBSE = (1/NK) sum y min(1, L_i / T) (higher is better); WDC_0.10 = mean of the worst 10 % tick "
        "costs, a timeout counted as T_max (lower is better).",
        "",
        table_iii(summaries, reference=True, markdown=True),
        "## Table IV: successful completion-tick medians by robot",
        "",
        "Columns are the robots in roster order, labelled by their LLM; the *paper* row matches robots "
        "by roster position.",
        "",
        table_iv(summaries, labels, reference=True, markdown=True),
        "## Figure 2: completion ticks over rounds",
        "",
        f"![Figure 2: completion ticks over rounds per configuration]({fig2})",
        "",
        "*Completion ticks per round, one panel per configuration. Each curve is one robot (legend by its "
        "LLM); the dashed line is the pooled round-wise median of the N robots, a timeout counted as "
        "T_max. All panels share the paper's piecewise-linear vertical scale: 0-100 ticks occupy 70 % of "
        "the height and 100-300 ticks the remaining 30 %; the break marks on the axis at 100 show the "
        "change of scale. Values above 300 ticks are placed on the upper boundary (shaded band above "
        "it) and labelled with their actual value; a timeout is marked `TO` there.*",
        "",
        "## Figure 3: successful completion ticks by configuration",
        "",
        f"![Figure 3: successful completion ticks by configuration]({fig3})",
        "",
        "*Boxes span the IQR [P25, P75] with the median as the bar; whiskers span the 5th-95th percentiles "
        "(not 1.5 IQR); the points are the individual successful records, jittered horizontally with a "
        "fixed seed. Timeouts are excluded here (their count is under each label) and retained in "
        "Table II's success rate and Table III's WDC_0.10. Linear vertical scale.*",
        "",
        *eval_markdown(runs, fig_eval),
        "## LLM calls",
        "",
        "Per configuration and robot, from `llm_calls.jsonl`: latency percentiles interpolate linearly; "
        "token means are per call; *parsed* counts replies from which a policy dict was recovered; "
        "fallbacks count initialisation replies replaced by the default policy and refinement replies "
        "that kept the previous policy; clamped / defaulted count the policy fields the sanitizer moved "
        "into range or filled in (and, in brackets, the calls with any).",
        "",
    ]
    for run in runs:
        lines += _llm_section(run)
    return "\n".join(lines).rstrip() + "\n"


# ---------------------------------------------------------------- entry point


def build_report(run_dirs: Sequence[Path], out_dir: Path) -> ReportPaths:
    """Write report.md, fig2_trajectories.png and fig3_completion.png into `out_dir`."""
    pairs = expand_run_dirs(run_dirs)
    if not pairs:
        raise ReportError("no run directory given")
    runs = [load_run(run, parent) for run, parent in pairs]
    _assign_labels(runs)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = ReportPaths(out_dir, out_dir / REPORT_MD, out_dir / FIG2_PNG, out_dir / FIG3_PNG)
    draw_trajectories(runs, paths.fig2)
    draw_completion(runs, paths.fig3)
    fig_eval = out_dir / EVAL_PNG if any(run.evals for run in runs) else None
    if fig_eval is not None:
        draw_eval_vs_training(runs, fig_eval, _robot_styles(runs), ROBOT_COLORS, _draw_axis_break)
    fig_world = out_dir / PATHS_PNG if draw_world_paths(runs, out_dir / PATHS_PNG, ROBOT_COLORS) else None
    markdown = render_markdown(runs, FIG2_PNG, FIG3_PNG)
    if fig_world is not None:
        markdown = markdown.rstrip("\n") + "\n\n" + "\n".join(world_markdown(runs, PATHS_PNG))
    paths.markdown.write_text(markdown, encoding="utf-8")
    warnings = tuple(f"{run.label}: {w.text}" for run in runs for w in run.warnings)
    return ReportPaths(paths.out_dir, paths.markdown, paths.fig2, paths.fig3, warnings, fig_eval, fig_world)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m crossllm.report RUN_DIR... [--out DIR]` (the CLI's `crossllm report` is the same)."""
    parser = argparse.ArgumentParser(prog="python -m crossllm.report", description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        paths = build_report(args.run_dirs, args.out or default_out_dir(args.run_dirs))
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for warning in paths.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    for file in paths.files:
        print(file)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = [
    "FIG2_PNG",
    "FIG3_PNG",
    "REPORT_MD",
    "ReportError",
    "ReportPaths",
    "RunData",
    "build_report",
    "default_out_dir",
    "expand_run_dirs",
    "load_run",
]
