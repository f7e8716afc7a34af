"""The report of one or more run directories: Markdown with the paper's Tables II-IV, Figures 2-3
as PNGs, and an accounting of the LLM calls (SPEC section 9). `crossllm report RUN_DIR...` runs it.

`build_report(run_dirs, out_dir)` accepts single-configuration run directories and multi-
configuration parent directories (`crossllm run --config all` writes DIR/C1 .. DIR/C4), recomputes
every metric from records.csv with `shared.metrics.summary.summarize` and cross-checks it against the
summary.json files it finds; a disagreement becomes a warning line in the report, never silence.
Configurations are shown in the order C1..C4, then others alphabetically.

The modules, in import order (each imports only the ones above it):

- `load`: run directories -> `RunData` (records, config.json, summary.json checks, evals.csv);
- `figures`: Figures 2 and 3, and the robot colours, axis break and PNG saving they share;
- `evals`: the evaluation-vs-training figure and section (runs with evals.csv);
- `world`: the paths-in-the-world figure and section (runs with obstacles);
- `markdown`: report.md;
- `build`: `build_report`, which runs the above into one directory.

The data preparation is `shared.metrics.report_data` (pure); these modules read files, write
Markdown and draw with matplotlib's object API on the Agg canvas (no pyplot, no global backend
switch).
"""

from __future__ import annotations

from crossllm.report.build import REPORT_MD, ReportPaths, build_report
from crossllm.report.figures import FIG2_PNG, FIG3_PNG
from crossllm.report.load import ReportError, RunData, default_out_dir, expand_run_dirs, load_run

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
