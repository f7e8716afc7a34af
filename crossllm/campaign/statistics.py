"""A campaign's statistics files (issue #23 item 2): the IQM / profile / improvement block of
campaign.json and its campaign.md section (`shared.metrics.campaign_stats`), the figure
campaign_stats.png, the long-format table of every cell's records (campaign_records.csv and, with
pyarrow, .parquet) and marl_eval.json (marl-eval's raw-data format).

Reads the finished cells' run directories (records.csv, evals.csv, config.json); the numbers
are the pure core's.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from contracts import messages as m
from contracts.rows import columns
from crossllm.campaign.cells import FINISHED, CellResult
from shared.evaluation import eval_outcomes
from shared.exports import csv_cell, read_rows, render_json
from shared.metrics.campaign_stats import SCORE_METRICS, RunRecords, campaign_statistics, final_evaluation
from shared.metrics.report_data import outcomes_from_records
from shared.metrics.summary import tick_cost

RECORDS_CSV = "campaign_records.csv"
RECORDS_PARQUET = "campaign_records.parquet"
MARL_EVAL_JSON = "marl_eval.json"
STATS_PNG = "campaign_stats.png"
MARL_EVAL_ENV = "crossllm"
"""marl-eval's environment level; its task level is the campaign's name, its algorithms the labels."""
LEAD_COLUMNS: tuple[str, ...] = ("campaign", "cell", "label", "variant")
"""Before records.csv's own columns (run_id, config, seed, robot_id, model, round, ...)."""
PARQUET_HINT = "pip install 'crossllm[parquet]' (or make install-parquet)"


def finished(cells: Sequence[CellResult]) -> list[CellResult]:
    return [c for c in cells if c.status in FINISHED]


def _records(cell: CellResult) -> list[m.RecordRow]:
    return read_rows(m.RecordRow, cell.run_dir / "records.csv")


def run_records(cell: CellResult) -> RunRecords:
    """One finished cell as the statistics see it (training records, evaluations, roster)."""
    rows = _records(cell)
    cfg = json.loads((cell.run_dir / "config.json").read_text(encoding="utf-8"))
    robots = tuple(str(slot["robot_id"]) for slot in cfg.get("roster") or [])
    robots += tuple(r for r in dict.fromkeys(row.robot_id for row in rows) if r not in robots)
    evals_file = cell.run_dir / "evals.csv"
    evaluation = []
    if evals_file.is_file():
        evaluation = eval_outcomes([row.model_dump() for row in read_rows(m.EvalRow, evals_file)])
    return RunRecords(cell.cell.label, cell.cell.seed, robots, int(cfg["max_ticks"]),
                      tuple(outcomes_from_records(rows)), tuple(evaluation))  # fmt: skip


def statistics_block(cells: Sequence[CellResult]) -> dict[str, Any]:
    """`campaign_statistics` over the finished cells; a cell whose files cannot be read is left
    out and named under `unreadable` (with why), never a reason to lose the whole report."""
    runs, unreadable = [], []
    for c in finished(cells):
        try:
            runs.append(run_records(c))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            unreadable.append(f"{c.cell.key}: {type(exc).__name__}: {exc}")
    block = campaign_statistics(runs)
    block["unreadable"] = unreadable
    return block


# ------------------------------------------------------------------------------- records table


def write_records_table(
    campaign: str, cells: Sequence[CellResult], out: Path
) -> tuple[Path, Path | None, str]:
    """campaign_records.csv (always) and campaign_records.parquet (with pyarrow): one row per robot
    and round of every finished cell. Returns (csv, parquet or None, a note when parquet is
    missing)."""
    names = (*LEAD_COLUMNS, *columns(m.RecordRow))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(names)
    typed: list[dict[str, Any]] = []
    for c in finished(cells):
        lead = {"campaign": campaign, "cell": c.cell.key, "label": c.cell.label, "variant": c.cell.variant}
        for row in _records(c):
            values = {**lead, **row.model_dump(exclude={"schema_version"})}
            writer.writerow([csv_cell(values[n]) for n in names])
            typed.append(values)
    csv_path = out / RECORDS_CSV
    csv_path.write_text(buffer.getvalue(), encoding="utf-8")
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        return (
            csv_path,
            None,
            f"{RECORDS_PARQUET} not written: pyarrow is not installed ({exc}); {PARQUET_HINT}",
        )
    table = pa.Table.from_pylist(typed) if typed else pa.table({n: pa.array([], pa.string()) for n in names})
    parquet_path = out / RECORDS_PARQUET
    pq.write_table(table.select(list(names)), parquet_path)
    return csv_path, parquet_path, ""


# --------------------------------------------------------------------------------- marl_eval.json


def _step(outcomes: Sequence[Any], max_ticks: int, step_count: int) -> dict[str, Any]:
    return {
        "step_count": step_count,
        "success_rate": [sum(1 for o in outcomes if o.success) / len(outcomes)],
        "tick_cost": [float(tick_cost(o, max_ticks)) for o in outcomes],
    }


def marl_eval_document(campaign: str, cells: Sequence[CellResult]) -> dict[str, Any]:
    """{env: {task: {algorithm: {run: {step_i: {step_count, metric: [...]}, absolute_metrics}}}}}.

    env `crossllm`, task the campaign, algorithm the configuration label, run `seed_<s>`. Step i
    is training round i + 1 (metrics over its N robot episodes), so every cell of a campaign of
    one K has the same steps, as marl-eval requires; `step_count` is the robot ticks spent in
    training up to and including that round. Metrics: `success_rate` (one value per step) and
    `tick_cost` (one per episode, a timeout as T_max; lower is better: marl-eval assumes higher,
    so negate it before its plots). `absolute_metrics` are the episodes of the final evaluation
    (evals.csv, after the last evaluated round) when the cell has one, else of the last round
    (marl-eval's protocol re-evaluates the best policy with 10x the episodes; a campaign runs no
    extra ones)."""
    algorithms: dict[str, dict[str, Any]] = {}
    for c in finished(cells):
        run = run_records(c)
        steps: dict[str, Any] = {}
        total = 0
        rounds = sorted({o.round for o in run.training})
        for i, k in enumerate(rounds):
            episodes = [o for o in run.training if o.round == k]
            total += sum(o.finish_tick for o in episodes)
            steps[f"step_{i}"] = _step(episodes, run.max_ticks, total)
        final = final_evaluation(run)[1] or [o for o in run.training if rounds and o.round == rounds[-1]]
        if final:
            last = _step(final, run.max_ticks, total)
            steps["absolute_metrics"] = {"success_rate": last["success_rate"], "tick_cost": last["tick_cost"]}
        algorithms.setdefault(c.cell.label, {})[f"seed_{c.cell.seed}"] = steps
    return {MARL_EVAL_ENV: {campaign: algorithms}}


# ------------------------------------------------------------------------------------ campaign.md

TITLES = {"success_rate": "success rate ↑", "median_ticks": "median ticks ↓", "p90_ticks": "P90 ticks ↓"}
DIGITS = {"success_rate": 3, "median_ticks": 1, "p90_ticks": 1}


def _est(entry: Mapping[str, Any] | None, digits: int) -> str:
    if entry is None:
        return "—"
    lo, hi = entry["ci"]
    return f"{entry['value']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def statistics_lines(block: Mapping[str, Any], figure: str | None) -> list[str]:
    """campaign.md's section: IQM and mean per label, the probability of improvement per pair."""
    labels = block.get("labels") or {}
    skipped = [f"- left out, unreadable: `{why}`" for why in block.get("unreadable") or []]
    if not labels:
        return ["", "## Statistics over runs", "", "No finished cell: nothing to aggregate.", *skipped]
    lines = [
        "",
        "## Statistics over runs: IQM and mean [95 % stratified-bootstrap CI]",
        "",
        "A run is a cell (one seed); its scores are per robot (the strata: seeds are resampled within "
        "each robot). Success rate = the robot's fraction of episodes at the goal; median / P90 ticks = "
        "of its tick cost, **a timeout counted as T_max** (unlike Table II, which uses successes only). "
        f"IQM = mean of the middle 50 % of runs x robots. B = {block['resamples']:,} resamples, seeded.",
        "",
    ]
    header = [
        "configuration",
        "runs",
        "scored on",
        *(f"{TITLES[n]} {a}" for n in SCORE_METRICS for a in ("IQM", "mean")),
    ]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, b in labels.items():
        row = [label, str(len(b["seeds"])), b["source_text"]]
        for name in SCORE_METRICS:
            entry = b["metrics"][name]
            row += [_est(entry and entry["iqm"], DIGITS[name]), _est(entry and entry["mean"], DIGITS[name])]
        lines.append("| " + " | ".join(row) + " |")
    if skipped:
        lines += ["", *skipped]
    pairs = block.get("improvement", {})
    if any(pairs.values()):
        lines += [
            "",
            "### Probability of improvement",
            "",
            "P(X better than Y) [95 % CI]: the chance that a random run of X beats a random run of Y on "
            "the same robot (Mann-Whitney U / (n m), ties 1/2, averaged over robots); better = a higher "
            "success rate, fewer ticks. 0.5 = no difference; a CI that excludes 0.5 is a difference "
            "the campaign resolves.",
            "",
        ]
        header = ["X vs Y", *(TITLES[n] for n in SCORE_METRICS)]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        first = next(iter(pairs.values()))
        for i, pair in enumerate(first):
            row = [f"{pair['x']} vs {pair['y']}"]
            for name in SCORE_METRICS:
                entries = pairs.get(name) or []
                entry = entries[i] if i < len(entries) else None
                text = _est(entry, 2)
                if entry is not None and (entry["ci"][0] > 0.5 or entry["ci"][1] < 0.5):
                    text = f"**{text}**"
                row.append(text)
            lines.append("| " + " | ".join(row) + " |")
    if figure:
        lines += [
            "",
            f"![IQM and performance profiles]({figure})",
            "",
            "*Top: IQM (filled) and mean (open) per configuration with 95 % stratified-bootstrap CIs. "
            "Bottom: performance profiles, the fraction of runs x robots whose score beats the threshold "
            "(success rate > tau; ticks < tau), with a 95 % band.*",
        ]
    return lines


# ------------------------------------------------------------------------------ campaign_stats.png


def plot_statistics(block: Mapping[str, Any], path: Path, title: str) -> bool:
    """IQM / mean with CIs (top row) and performance profiles with bands (bottom); False (nothing
    drawn) without a scored label."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    labels = [label for label, b in (block.get("labels") or {}).items() if b["strata"]]
    if not labels:
        return False
    palette = ["#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3", "#8C8C8C"]
    fig = Figure(figsize=(4.6 * len(SCORE_METRICS), 7.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(SCORE_METRICS), squeeze=False)
    for j, name in enumerate(SCORE_METRICS):
        ax = axes[0][j]
        for i, label in enumerate(labels):
            color = palette[i % len(palette)]
            entry = block["labels"][label]["metrics"][name]
            for offset, agg, face in ((-0.12, "iqm", color), (0.12, "mean", "white")):
                value, (lo, hi) = entry[agg]["value"], entry[agg]["ci"]
                ax.errorbar([i + offset], [value], yerr=[[value - lo], [hi - value]], fmt="o", color=color,
                            mfc=face, capsize=4, markersize=7)  # fmt: skip
        ax.set_xticks(range(len(labels)), labels, rotation=30 if len(labels) > 5 else 0)
        ax.set_title(f"{TITLES[name]}: IQM (●) and mean (○)", fontsize=10)
        ax.grid(axis="y", color="0.9")
        prof = block["profiles"].get(name)
        ax2 = axes[1][j]
        if prof:
            for i, label in enumerate(labels):
                color = palette[i % len(palette)]
                curve = prof["labels"][label]
                ax2.plot(prof["taus"], curve["fraction"], color=color, label=label, lw=1.6)
                ax2.fill_between(prof["taus"], curve["low"], curve["high"], color=color, alpha=0.15, lw=0)
        ax2.set_ylim(-0.02, 1.02)
        ax2.set_xlabel("τ (success rate)" if name == "success_rate" else f"τ ({TITLES[name][:-2]})")
        ax2.set_ylabel("fraction of runs × robots " + ("> τ" if name == "success_rate" else "< τ"))
        ax2.grid(color="0.9")
        if j == 0:
            ax2.legend(fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=120, metadata={"Software": None})
    return True


def write_statistics(
    campaign: str, cells: Sequence[CellResult], out: Path, block: Mapping[str, Any]
) -> tuple[dict[str, Path], str]:
    """campaign_records.csv/.parquet, marl_eval.json and campaign_stats.png: (the files written,
    a note when the parquet table could not be written, else "")."""
    files: dict[str, Path] = {}
    csv_path, parquet_path, note = write_records_table(campaign, cells, out)
    files["records_csv"] = csv_path
    if parquet_path is not None:
        files["records_parquet"] = parquet_path
    files["marl_eval"] = out / MARL_EVAL_JSON
    files["marl_eval"].write_bytes(render_json(marl_eval_document(campaign, cells)))
    figure = out / STATS_PNG
    if plot_statistics(block, figure, f"Campaign {campaign}: runs x robots, 95 % stratified-bootstrap CIs"):
        files["stats_figure"] = figure
    return files, note
