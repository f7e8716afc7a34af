"""The report's evaluation section (issue #11 item 1): evals.csv next to the training records.

When a run directory holds `evals.csv` (a run with `eval_every` > 0), the report adds a figure of
the greedy evaluation episodes against the training rounds, per robot, and Table II computed on
the evaluation episodes with SPEC section 7's definitions (every evaluation episode is one
record; its round is the round it followed, so the early / late windows hold the evaluations
after the first / last min(5, K) rounds), side by side with the training records' Table II.
`crossllm.report.load.load_evals` reads evals.csv into `RunData.evals` and `RunData.eval_summary`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from crossllm.report.figures import ROBOT_COLORS, draw_axis_break, robot_styles, save_png
from crossllm.report.load import RunData
from shared.metrics.report_data import PAPER_SCALE, PiecewiseScale, eval_points, robot_traces
from shared.metrics.tables import table_ii

EVAL_PNG = "fig_eval_vs_training.png"


def draw_eval_vs_training(runs: Sequence[RunData], path: Path, scale: PiecewiseScale = PAPER_SCALE) -> None:
    """One row per run with evaluations, one panel per robot: the training completion ticks per
    round (line) and the greedy evaluation episodes after every E-th round (diamonds at the median
    over the episodes, a bar from the fastest to the slowest episode), on Figure 2's scale, robot
    colours (over every run's roster, as in Figure 2) and axis break."""
    rows = [run for run in runs if run.evals]
    index, labels = robot_styles(runs)
    colors = ROBOT_COLORS
    ncols = max(len(run.roster) for run in rows)
    fig = Figure(figsize=(3.6 * ncols, 2.9 * len(rows) + 0.6), layout="constrained")
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    top, ylim_top = scale.top_position, scale.top_position + 0.08
    ticks = scale.ticks()
    for r, run in enumerate(rows):
        order = [robot for robot, _ in run.roster]
        training = robot_traces(run.outcomes, order, run.max_ticks, scale)
        evals = eval_points(run.evals or [], order, run.max_ticks, scale)
        for c in range(ncols):
            ax: Axes = axes[r][c]
            if c >= len(order):
                ax.set_visible(False)
                continue
            robot = order[c]
            color = colors[index.get(robot, c) % len(colors)]
            ax.axhspan(top, ylim_top, color="0.93", lw=0, zorder=0)
            for tick in ticks:
                ax.axhline(tick.position, color="0.88", lw=0.5, zorder=0)
            for value in scale.break_values:
                draw_axis_break(ax, scale.forward(value))
            pts = training.get(robot, [])
            ax.plot([p.round for p in pts], [p.placement.position for p in pts], color=color, lw=1.0,
                    marker="o", ms=2.6, alpha=0.55, zorder=2)  # fmt: skip
            for p in pts:
                if not p.success:
                    ax.plot([p.round], [top], marker="x", color=color, ms=5, mew=1.3, zorder=3, clip_on=False)
            for e in evals.get(robot, []):
                lo, hi = scale.forward(e.low), scale.forward(e.high)
                if hi > lo:
                    ax.plot([e.round, e.round], [lo, hi], color="black", lw=1.0, zorder=4)
                ax.plot([e.round], [e.placement.position], marker="D", ms=6, color=color, mec="black",
                        mew=1.0, zorder=5, clip_on=False)  # fmt: skip
                if e.placement.label:
                    ax.text(e.round, top + 0.015, e.placement.label, fontsize=6.5, ha="center", va="bottom")
            ax.set_ylim(-0.02, ylim_top)
            ax.set_yticks([t.position for t in ticks], labels=[t.label for t in ticks])
            ax.set_xlim(0.5, run.rounds + 0.5)
            step = 5 if run.rounds > 12 else 1
            ax.set_xticks(sorted({1, *range(step, run.rounds + 1, step)}))
            ax.tick_params(labelsize=7.5)
            for side in ("top", "right"):
                ax.spines[side].set_visible(False)
            ax.set_title(f"{run.label}: {labels.get(robot, robot)}", fontsize=9)
            if c == 0:
                ax.set_ylabel("Completion ticks", fontsize=8.5)
            if r == len(rows) - 1:
                ax.set_xlabel("Round", fontsize=8.5)
    evaluation = "evaluation after the round (median; bar: fastest-slowest episode)"
    legend = [
        Line2D([], [], color="0.35", lw=1.0, marker="o", ms=2.6, alpha=0.55, label="training round"),
        Line2D([], [], color="0.6", marker="D", ms=6, mec="black", ls="none", label=evaluation),
    ]
    if any(not o.success for run in rows for o in run.outcomes):
        legend.append(
            Line2D([], [], color="0.35", marker="x", ls="none", ms=5, mew=1.3, label="training timeout")
        )
    fig.legend(handles=legend, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    save_png(fig, path)


def eval_markdown(runs: Sequence[RunData], fig: str) -> list[str]:
    """The report's evaluation section (no lines when no run has evaluation episodes)."""
    rows = [run for run in runs if run.evals]
    if not rows:
        return []
    summaries = {}
    for run in rows:
        summaries[f"{run.label} training"] = run.summary
        assert run.eval_summary is not None
        summaries[f"{run.label} evaluation"] = run.eval_summary
    counts = ", ".join(
        f"{run.label}: {len(run.evals or [])} episodes after rounds "
        f"{', '.join(str(k) for k in sorted({o.round for o in run.evals or []}))}"
        for run in rows
    )
    return [
        "## Evaluation rollouts: greedy episodes vs training",
        "",
        "After every E-th round (`eval_every`) each robot ran `eval_episodes` greedy episodes from its "
        "start (epsilon = 0, no learning, no LLM call, the round's policy; `evals.csv`). "
        f"{counts}.",
        "",
        "### Table II on the evaluation episodes",
        "",
        "SPEC section 7's definitions over the evaluation episodes (each episode one record; early / late "
        "= the evaluations after the first / last min(5, K) rounds), next to the training records' values.",
        "",
        table_ii(summaries, reference=False, markdown=True),
        "### Figure: evaluation vs training completion ticks",
        "",
        f"![Evaluation vs training completion ticks per robot]({fig})",
        "",
        "*One panel per robot: the training completion ticks of every round (line; x = a training "
        "timeout), and the greedy evaluation after every E-th round (diamond = median tick cost over "
        "the episodes, a timeout counted as T_max; the bar spans the fastest to the slowest episode). "
        "Figure 2's piecewise-linear scale; values above 300 ticks sit on the upper boundary, labelled.*",
        "",
    ]
