"""A campaign's reports: campaign.json, campaign.md and campaign_ci.png. The across-seed mean of
every metric per configuration label with a 95 % bootstrap interval (`shared.metrics.aggregate`),
the model x start table of an assignments campaign, the markdown and the figure; the statistics
of today's standard and their files (IQM, profiles, probability of improvement, the long-format
records, marl_eval.json: `crossllm.campaign.statistics`) and the comparison with the paper."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, get_args

from contracts import messages as m
from crossllm.campaign.cells import (
    FINISHED,
    CampaignResult,
    CellResult,
    CellStatus,
    partial_dir,
    relative_path,
)
from crossllm.campaign.spec import Cell
from crossllm.campaign.statistics import STATS_PNG, statistics_block, statistics_lines, write_statistics
from shared.exports import read_rows, render_json
from shared.llm.advisor import describe_advisor
from shared.metrics.aggregate import (
    BOOTSTRAP_RESAMPLES,
    CONFIDENCE_LEVEL,
    SCALAR_METRICS,
    aggregate_groups,
)
from shared.metrics.campaign_stats import improvement_of
from shared.metrics.paper_compare import comparison_paragraph
from shared.metrics.tables import PAPER_RESULTS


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
    rows: dict[str, list[m.RecordRow]] = {}
    for row in read_rows(m.RecordRow, run_dir / "records.csv"):
        rows.setdefault(row.robot_id, []).append(row)
    out: dict[str, tuple[str, dict[str, float | None]]] = {}
    for rid, mine in rows.items():
        ticks = [r.finish_tick for r in mine if r.success]
        mean = math.fsum(ticks) / len(ticks) if ticks else None
        out[rid] = (mine[0].model, {"success_rate": len(ticks) / len(mine), "mean": mean})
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
    stats_block = statistics_block(result.cells)
    doc["statistics"] = stats_block
    extra, parquet_note = write_statistics(result.spec.name, result.cells, out, stats_block)
    doc["files"] = {key: path.name for key, path in extra.items()}
    doc["parquet_note"] = parquet_note or None
    files = {
        "json": out / "campaign.json",
        "markdown": out / "campaign.md",
        "figure": out / "campaign_ci.png",
        **extra,
    }
    files["json"].write_bytes(render_json(doc))
    files["markdown"].write_text(render_markdown(result, doc), encoding="utf-8")
    plot_campaign(result, files["figure"])
    return files


def paper_lines(result: CampaignResult, doc: Mapping[str, Any]) -> list[str]:
    """campaign.md's comparison with the paper: the across-seed means of the configurations the
    paper has (no variant), with the campaign's probability of improvement per pair."""
    agg = result.aggregate
    plain = {label: b for label, b in agg.items() if b.get("variant") is None and label in PAPER_RESULTS}
    stats_block = doc.get("statistics") or {}
    sentences = comparison_paragraph(
        {label: b["metrics"]["median"]["mean"] for label, b in plain.items()},
        {label: b["metrics"]["success_rate"]["mean"] for label, b in plain.items()},
        (lambda x, y: improvement_of(stats_block, "median_ticks", x, y)) if stats_block else None,
        source="this campaign (across-seed means)",
        improvement_basis="; ".join(
            dict.fromkeys(b["source_text"] for b in (stats_block.get("labels") or {}).values())
        ),
    )
    if not sentences:
        return []
    return ["", "## Compared with the paper", "", " ".join(sentences)]


# -------------------------------------------------------------------------------------- campaign.md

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


def fmt_value(value: Any, digits: int = 1) -> str:
    """`value` with `digits` decimals; `—` when it is missing or not finite."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{float(value):.{digits}f}"


def _fmt_agg(block: Mapping[str, Any], digits: int) -> str:
    if block["mean"] is None:
        return f"— (0/{block['n_total']})"
    lo, hi = block["ci"]
    text = f"{fmt_value(block['mean'], digits)} [{fmt_value(lo, digits)}, {fmt_value(hi, digits)}]"
    if block["single_seed"]:
        text += " †"
    if block["n"] < block["n_total"]:
        text += f" ({block['n']}/{block['n_total']})"
    return text


def _advisor_lines(result: CampaignResult) -> list[str]:
    """Which policy writer produced each configuration's results (issue #23): an LLM, the stub,
    the rule-based advisor or none, and its advice timing."""
    first: dict[str, Any] = {}
    for c in result.cells:
        first.setdefault(c.cell.label, c.cell)
    lines = ["Advisors (who wrote the policies):"]
    for label, cell in first.items():
        cfg = result.spec.resolve(cell)
        lines.append(f"- {label}: {describe_advisor(cfg.model_dump(mode='json'))}")
    return lines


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
    lines += ["", *_advisor_lines(result)]
    for label in agg:
        lines += ["", f"## {label}: per seed", ""]
        header = ["seed", "status", "SR", "median [IQR]", "mean", "P90", "early / late", "I_c %", "LBSE",
                  "WDC_0.10", "run dir"]  # fmt: skip
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for c in result.cells:
            if c.cell.label != label:
                continue
            s = c.outcome.summary
            rel = relative_path(c.run_dir, result.out_dir)
            if s is None:
                lines.append(f"| {c.cell.seed} | {c.status} |" + " — |" * 8 + f" {rel} |")
                continue
            iqr = s.get("iqr") or [None, None]
            row = [
                str(c.cell.seed),
                c.status,
                f"{s['successes']}/{s['records']}",
                f"{fmt_value(s.get('median'))} [{fmt_value(iqr[0])}, {fmt_value(iqr[1])}]",
                fmt_value(s.get("mean")),
                fmt_value(s.get("p90")),
                f"{fmt_value(s.get('early_median'))} / {fmt_value(s.get('late_median'))}",
                fmt_value(s.get("improvement_pct")),
                fmt_value(s.get("lbse"), 3),
                fmt_value(s.get("wdc_10")),
                rel,
            ]
            lines.append("| " + " | ".join(row) + " |")
    for base, block in doc.get("assignments", {}).items():
        lines += _assignment_lines(base, block)
    stats_block = doc.get("statistics") or {}
    lines += statistics_lines(stats_block, STATS_PNG if "stats_figure" in doc.get("files", {}) else None)
    lines += paper_lines(result, doc)
    lines += ["", "## Files", ""]
    lines += [f"- `{name}`" for name in doc.get("files", {}).values()]
    if doc.get("parquet_note"):
        lines.append(f"- **{doc['parquet_note']}**")
    missing = [c for c in result.cells if c.status == "missing"]
    if missing:
        lines += ["", f"## Missing cells ({len(missing)} of {len(result.cells)})", ""]
        lines += ["Not (completely) in the out dir yet; the aggregates above leave them out.", ""]
        index = {c.key: i for i, c in enumerate(spec.cells())}
        for c in missing:
            where = relative_path(c.run_dir, result.out_dir)
            lines.append(
                f"- `{c.cell.key}` (cell index {index.get(c.cell.key, '?')}): no complete run in `{where}`"
            )
    failures = [c for c in result.cells if c.status == "failed"]
    if failures:
        lines += ["", "## Failures", ""]
        for c in failures:
            log = relative_path(partial_dir(c.run_dir) / "error.log", result.out_dir)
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


# ---------------------------------------------------------------------------------- campaign_ci.png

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
    marked = False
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
            paper = PAPER_RESULTS.get(agg[label]["config"], {}).get(metric)
            if paper is not None and agg[label].get("variant") is None:  # the paper's value: a dashed bar
                ax.plot([x - 0.32, x + 0.32], [paper, paper], color="black", ls="--", lw=1.2, zorder=4)
                marked = True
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
        "percentile-bootstrap CI (bars); dots = individual seeds"
        + ("; dashed = the paper's value" if marked else ""),
        fontsize=11,
    )
    fig.savefig(path)
