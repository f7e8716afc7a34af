"""`build_report`: load the run directories, draw the figures, write report.md (SPEC section 9).

The one front door is `crossllm report RUN_DIR... [--out DIR]` (crossllm/cli/report.py), which calls
`build_report(run_dirs, out or default_out_dir(run_dirs))`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from crossllm.report.evals import EVAL_PNG, draw_eval_vs_training
from crossllm.report.figures import FIG2_PNG, FIG3_PNG, ROBOT_COLORS, draw_completion, draw_trajectories
from crossllm.report.load import ReportError, assign_labels, expand_run_dirs, load_run
from crossllm.report.markdown import render_markdown
from crossllm.report.world import PATHS_PNG, draw_world_paths

REPORT_MD = "report.md"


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


def build_report(run_dirs: Sequence[Path], out_dir: Path) -> ReportPaths:
    """Write report.md, fig2_trajectories.png and fig3_completion.png into `out_dir` (and the
    evaluation and world figures when a run has evaluations or obstacles)."""
    pairs = expand_run_dirs(run_dirs)
    if not pairs:
        raise ReportError("no run directory given")
    runs = [load_run(run, parent) for run, parent in pairs]
    assign_labels(runs)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    markdown, fig2, fig3 = out_dir / REPORT_MD, out_dir / FIG2_PNG, out_dir / FIG3_PNG
    draw_trajectories(runs, fig2)
    draw_completion(runs, fig3)
    fig_eval = out_dir / EVAL_PNG if any(run.evals for run in runs) else None
    if fig_eval is not None:
        draw_eval_vs_training(runs, fig_eval)
    fig_world = out_dir / PATHS_PNG if draw_world_paths(runs, out_dir / PATHS_PNG, ROBOT_COLORS) else None
    text = render_markdown(runs, FIG2_PNG, FIG3_PNG, EVAL_PNG, PATHS_PNG if fig_world else None)
    markdown.write_text(text, encoding="utf-8")
    warnings = tuple(f"{run.label}: {w.text}" for run in runs for w in run.warnings)
    return ReportPaths(out_dir, markdown, fig2, fig3, warnings, fig_eval, fig_world)
