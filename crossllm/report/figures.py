"""The report's figures: Figure 2 (completion ticks over rounds, one panel per configuration, on the
paper's piecewise-linear scale) and Figure 3 (successful completion ticks by configuration), and
the look they share with the evaluation figure (robot colours and markers, the axis break, PNG
saving).

Drawn with matplotlib's object API on the Agg canvas (no pyplot, no global backend switch); the
data preparation is `shared.metrics.report_data` (pure).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from crossllm.report.load import RunData
from shared.metrics.report_data import (
    PAPER_SCALE,
    PiecewiseScale,
    TracePoint,
    completion_box,
    describe_config,
    jitter_offsets,
    pooled_trace,
    robot_labels,
    robot_traces,
    stack_levels,
)
from shared.metrics.tables import PAPER_RESULTS

FIG2_PNG = "fig2_trajectories.png"
FIG3_PNG = "fig3_completion.png"
ROBOT_COLORS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
"""Okabe-Ito, colour-blind safe; robot i keeps colour i in every panel."""
ROBOT_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
PAPER_COLOR = "#B2182B"
"""The paper's values in every figure: a dark red dashed line."""
PAPER_MEDIAN_LABEL = "paper's median (its Table II)"
CONFIG_COLORS = ("#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3", "#8C8C8C")


def _grid(count: int) -> tuple[int, int]:
    if count <= 3:
        return 1, max(count, 1)
    if count == 4:
        return 2, 2
    return (count + 2) // 3, 3


def save_png(fig: Figure, path: Path) -> None:
    """At 150 dpi on the Agg canvas, without the Software (matplotlib version) entry."""
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=150, metadata={"Software": None})


def robot_styles(runs: Sequence[RunData]) -> tuple[dict[str, int], dict[str, str]]:
    """Global robot index (colour / marker) and label, over every run's roster in order."""
    roster: dict[str, str] = {}
    for run in runs:
        for robot, model in run.roster:
            roster.setdefault(robot, model)
    index = {robot: i for i, robot in enumerate(roster)}
    return index, robot_labels(list(roster.items()))


def draw_axis_break(ax: Axes, position: float) -> None:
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
        draw_axis_break(ax, scale.forward(value))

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

    paper = PAPER_RESULTS.get(panel.run.label, {}).get("median")
    if paper is not None:  # the paper's pooled median over all rounds, on the same scale
        (line,) = ax.plot([0.5, panel.run.rounds + 0.5], [scale.forward(paper)] * 2, color=PAPER_COLOR,
                          ls=(0, (4, 3)), lw=1.1, zorder=2, label=PAPER_MEDIAN_LABEL)  # fmt: skip
        handles.setdefault(PAPER_MEDIAN_LABEL, line)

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
    index, labels = robot_styles(runs)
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
    save_png(fig, path)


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
    papers = [
        (n, PAPER_RESULTS[run.label]) for n, run in enumerate(runs, start=1) if run.label in PAPER_RESULTS
    ]
    for n, paper in papers:  # the paper's median and IQR beside ours
        ax.plot(
            [n - 0.34, n + 0.34], [paper["median"]] * 2, color=PAPER_COLOR, ls=(0, (4, 3)), lw=1.4, zorder=4
        )
        ax.plot([n + 0.34] * 2, list(paper["iqr"]), color=PAPER_COLOR, lw=2.2, alpha=0.6, zorder=4)
    ax.text(
        0.99,
        0.98,
        "box: IQR, bar: median, whiskers: P5-P95\npoints: successful records (jittered); timeouts excluded"
        + ("\nred dashed: the paper's median, red bar: its IQR" if papers else ""),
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
    save_png(fig, path)
