"""The report's Markdown: the runs, the checks, the paper's Tables II-IV, the figure captions, the
evaluation and world sections (from crossllm.report.evals / .world) and the LLM-call accounting.
"""

from __future__ import annotations

from collections.abc import Sequence

from crossllm.report.evals import EVAL_PNG, eval_markdown
from crossllm.report.figures import robot_styles
from crossllm.report.load import RunData
from crossllm.report.world import world_markdown
from shared.llm.advisor import describe_advisor
from shared.metrics.paper_compare import comparison_paragraph, medians_of, success_rates_of
from shared.metrics.report_data import LlmAccount, describe_config, llm_accounting, robot_labels
from shared.metrics.tables import MISSING, PAPER_RESULTS, fmt_number, table_ii, table_iii, table_iv

PAPER_SHAPE = {"N": 3, "K": 30, "T_max": 1000}
"""The paper's N, K and T_max; the reference values are only like-for-like under them."""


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
            str(acc.truncated),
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
                "Truncated at max_tokens",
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


def _paper_section(runs: Sequence[RunData]) -> list[str]:
    """Where our ordering matches the paper's and where not, in words (no lines without a paper
    configuration). One run per configuration: no interval; a campaign's report has them."""
    plain = {run.label: run.summary for run in runs if run.label in PAPER_RESULTS}
    sentences = comparison_paragraph(medians_of(plain), success_rates_of(plain), source="this report")
    if not sentences:
        return []
    sentences.append(
        "One run per configuration gives no interval: `crossllm campaign` over seeds gives each "
        "difference a confidence interval and a probability of improvement."
    )
    return ["## Compared with the paper", "", " ".join(sentences), ""]


def render_markdown(
    runs: Sequence[RunData], fig2: str, fig3: str, fig_eval: str = EVAL_PNG, fig_world: str | None = None
) -> str:
    """The whole report.md; the evaluation section when a run has evaluations, the world section
    when `fig_world` (the paths figure's file name) is given."""
    summaries = {run.label: run.summary for run in runs}
    _, labels = robot_styles(runs)
    paper_configs = [run.label for run in runs if run.label in PAPER_RESULTS]
    lines = [f"# crossllm report: {', '.join(run.label for run in runs)}", ""]
    lines += [
        "Metrics are recomputed from each run's `records.csv` (SPEC section 7) and cross-checked against "
        "its `summary.json`."
        + (
            f" Rows marked *paper* give the paper's published values ({', '.join(paper_configs)}) and rows"
            " marked *Δ* our value minus the paper's (with the difference as a % of the paper's value;"
            " percentages in percentage points, pp)."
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
        advisor = describe_advisor(run.factors) if llm else MISSING
        run_rows.append(
            [
                run.label,
                f"`{run.run_id}`",
                str(run.seed) if run.seed is not None else MISSING,
                describe_config(run.factors) if run.factors else MISSING,
                str(len(run.roster)),
                str(run.rounds),
                str(run.max_ticks),
                advisor,
                f"`{run.path}`",
            ]
        )
    lines.append(
        _md_table(
            ["Config.", "Run id", "Seed", "Factors", "N", "K", "T_max", "Advisor", "Directory"],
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
        table_ii(summaries, reference=True, markdown=True, difference=True),
        "## Table III: complementary efficiency and slow-tail summaries",
        "",
        "LBSE = (1/NK) sum y min(1, L_i / T) (higher is better); WDC_0.10 = mean of the worst 10 % tick "
        "costs, a timeout counted as T_max (lower is better).",
        "",
        table_iii(summaries, reference=True, markdown=True, difference=True),
        "## Table IV: successful completion-tick medians by robot",
        "",
        "Columns are the robots in roster order, labelled by their LLM; the *paper* row matches robots "
        "by roster position.",
        "",
        table_iv(summaries, labels, reference=True, markdown=True, difference=True),
        *_paper_section(runs),
        "## Figure 2: completion ticks over rounds",
        "",
        f"![Figure 2: completion ticks over rounds per configuration]({fig2})",
        "",
        "*Completion ticks per round, one panel per configuration. Each curve is one robot (legend by its "
        "LLM); the dashed line is the pooled round-wise median of the N robots, a timeout counted as "
        "T_max; the dark red dashed line is the paper's median (its Table II, pooled over all rounds). "
        "All panels share the paper's piecewise-linear vertical scale: 0-100 ticks occupy 70 % of "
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
        "fixed seed. The dark red dashed line is the paper's median and the red bar its IQR. Timeouts "
        "are excluded here (their count is under each label) and retained in "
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
    text = "\n".join(lines).rstrip() + "\n"
    if fig_world is not None:
        text = text.rstrip("\n") + "\n\n" + "\n".join(world_markdown(runs, fig_world))
    return text
