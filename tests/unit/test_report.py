"""The report: the pure data preparation on hand-computed values, then end-to-end on tiny runs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from contracts import messages as m
from crossllm.report import ReportError, build_report, default_out_dir, expand_run_dirs
from services.run_dir import summary_document, write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.exports import read_rows, render_json
from shared.llm.stub import StubFaults
from shared.llm.writers import StubPolicyWriter
from shared.metrics.report_data import (
    PAPER_SCALE,
    PiecewiseScale,
    account_llm_calls,
    completion_box,
    describe_config,
    jitter_offsets,
    llm_accounting,
    order_configs,
    outcomes_from_records,
    pooled_trace,
    robot_labels,
    robot_traces,
    stack_levels,
    summary_mismatches,
)
from shared.metrics.summary import RoundOutcome
from tests.oracle import check_run, report_problems

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
T_MAX = 1000


def ok(robot: str, rnd: int, tick: int) -> RoundOutcome:
    return RoundOutcome(robot, rnd, True, tick, 20)


def timeout(robot: str, rnd: int, max_ticks: int = T_MAX) -> RoundOutcome:
    return RoundOutcome(robot, rnd, False, max_ticks, 20)


# ---------------------------------------------------------------- the piecewise scale


def test_scale_maps_the_papers_breakpoints() -> None:
    s = PAPER_SCALE
    assert s.forward(0) == 0.0
    assert s.forward(50) == pytest.approx(0.35)
    assert s.forward(100) == pytest.approx(0.7)
    assert s.forward(200) == pytest.approx(0.85)
    assert s.forward(300) == pytest.approx(1.0)
    assert s.forward(644) == 1.0  # clipped to the upper boundary
    assert s.forward(-5) == 0.0
    for value in (0, 37, 100, 150, 299):
        assert s.inverse(s.forward(value)) == pytest.approx(value)


def test_scale_places_clipped_values_and_timeouts_with_labels() -> None:
    clipped = PAPER_SCALE.place(644)
    assert (clipped.position, clipped.clipped, clipped.label) == (1.0, True, "644")
    inside = PAPER_SCALE.place(300)
    assert inside.position == pytest.approx(1.0) and (inside.clipped, inside.label) == (False, None)
    plain = PAPER_SCALE.place(42)
    assert plain.position == pytest.approx(0.294) and (plain.clipped, plain.label) == (False, None)
    to = PAPER_SCALE.place(1000, timeout=True)
    assert (to.position, to.clipped, to.label) == (1.0, True, "TO")
    # a timeout is drawn at the top even when T_max lies below 300
    assert PAPER_SCALE.place(120, timeout=True).position == 1.0


def test_scale_ticks_and_validation() -> None:
    ticks = PAPER_SCALE.ticks()
    assert [t.label for t in ticks] == ["0", "20", "40", "60", "80", "100", "200", "300"]
    assert [t.position for t in ticks] == pytest.approx([0, 0.14, 0.28, 0.42, 0.56, 0.7, 0.85, 1.0])
    assert PAPER_SCALE.break_values == (100.0,)
    with pytest.raises(ValueError, match="increasing"):
        PiecewiseScale(breakpoints=(0.0, 300.0, 100.0))
    with pytest.raises(ValueError, match="needs"):
        PiecewiseScale(breakpoints=(0.0, 100.0), positions=(0.0, 0.5, 1.0))


# ---------------------------------------------------------------- traces and boxes


def test_robot_traces_and_pooled_median_count_a_timeout_as_t_max() -> None:
    outcomes = [
        ok("r1", 1, 40), ok("r2", 1, 60), timeout("r3", 1),
        ok("r1", 2, 30), ok("r2", 2, 644), ok("r3", 2, 50),
    ]  # fmt: skip
    traces = robot_traces(outcomes, ["r1", "r2", "r3"], T_MAX)
    assert list(traces) == ["r1", "r2", "r3"]
    assert [(p.round, p.ticks, p.placement.label) for p in traces["r2"]] == [(1, 60, None), (2, 644, "644")]
    assert [(p.round, p.ticks, p.success, p.placement.label) for p in traces["r3"]] == [
        (1, 1000, False, "TO"),
        (2, 50, True, None),
    ]
    pooled = pooled_trace(outcomes, rounds=3, max_ticks=T_MAX)
    # round 1: median(40, 60, 1000) = 60; round 2: median(30, 644, 50) = 50; round 3 has no data
    assert [(p.round, p.ticks, p.placement.label) for p in pooled] == [(1, 60.0, None), (2, 50.0, None)]


def test_pooled_median_even_n_clipped_and_majority_timeout() -> None:
    outcomes = [ok("a", 1, 40), timeout("b", 1), timeout("a", 2), timeout("b", 2)]
    pooled = pooled_trace(outcomes, rounds=2, max_ticks=T_MAX)
    assert [(p.ticks, p.placement.position, p.placement.label) for p in pooled] == [
        (520.0, 1.0, "520"),  # (40 + 1000) / 2, above 300
        (1000.0, 1.0, "TO"),
    ]


def test_stack_levels_per_round() -> None:
    levels = stack_levels([(3, "r1"), (3, "r2"), (12, "r2"), (3, "__pooled__"), (3, "r1")])
    assert levels == {(3, "r1"): 0, (3, "r2"): 1, (12, "r2"): 0, (3, "__pooled__"): 2}


def test_completion_box_uses_linear_percentiles_and_excludes_timeouts() -> None:
    outcomes = [ok("r", k, t) for k, t in enumerate([10, 20, 30, 40, 50], start=1)] + [timeout("r", 6)]
    box = completion_box(outcomes)
    assert box is not None
    # positions (n - 1) q = 4 q: P5 at 0.2 -> 12, P25 at 1 -> 20, P95 at 3.8 -> 48
    assert (box.p5, box.p25, box.median, box.p75, box.p95) == pytest.approx((12, 20, 30, 40, 48))
    assert (box.successes, box.timeouts, box.values) == (5, 1, (10, 20, 30, 40, 50))
    assert completion_box([timeout("r", 1)]) is None


def test_jitter_is_seeded_and_bounded() -> None:
    a, b = jitter_offsets(50, seed=3, half_width=0.2), jitter_offsets(50, seed=3, half_width=0.2)
    assert a == b and len(a) == 50
    assert all(-0.2 <= x < 0.2 for x in a)
    assert jitter_offsets(50, seed=4, half_width=0.2) != a


# ---------------------------------------------------------------- LLM accounting


def _call(robot: str, **over: object) -> dict[str, object]:
    row: dict[str, object] = {
        "robot_id": robot, "model": "m", "round": 1, "stage": "refine", "mode": "", "latency_ms": 0.0,
        "prompt_tokens": 100, "completion_tokens": 10, "http_status": None, "retries": 0,
        "parsed": True, "fallback": "none", "error": None, "clamped": [], "defaulted": [],
    }  # fmt: skip
    row.update(over)
    return row


def test_llm_accounting_by_hand() -> None:
    rows = [
        _call("r1", stage="init", latency_ms=100.0, prompt_tokens=600, completion_tokens=200,
              http_status=200, clamped=["step_size"]),
        _call("r1", latency_ms=200.0, prompt_tokens=1000, completion_tokens=50, http_status=200,
              clamped=["step_size", "max_turn_deg"], defaulted=["near_aligned"]),
        _call("r1", latency_ms=300.0, parsed=False, fallback="previous", error="timeout", http_status=None,
              retries=2, prompt_tokens=None, completion_tokens=None),
        _call("r1", latency_ms=400.0, parsed=False, fallback="default", error="timeout", http_status=500,
              retries=1),
        _call("r1", latency_ms=1000.0, error="HTTP 500", http_status=200),
    ]  # fmt: skip
    acc = account_llm_calls(rows)
    assert acc.calls == 5
    assert acc.stages == {"init": 1, "refine": 4}
    # numpy linear: p50 at position 2 -> 300; p90 at 3.6 -> 400 + 0.6 * 600 = 760
    assert acc.latency_p50_ms == pytest.approx(300.0)
    assert acc.latency_p90_ms == pytest.approx(760.0)
    assert (acc.prompt_tokens, acc.completion_tokens) == (600 + 1000 + 100 + 100, 200 + 50 + 10 + 10)
    assert acc.prompt_tokens_mean == pytest.approx(1800 / 4)  # the call without counts is left out
    assert acc.completion_tokens_mean == pytest.approx(270 / 4)
    assert acc.parsed == 3 and acc.parsed_pct == pytest.approx(60.0)
    assert (acc.fallback_default, acc.fallback_previous) == (1, 1)
    assert (acc.clamped_fields, acc.clamped_calls) == (3, 2)
    assert acc.clamped_by_field == {"step_size": 2, "max_turn_deg": 1}
    assert (acc.defaulted_fields, acc.defaulted_calls) == (1, 1)
    assert acc.errors == 3
    assert acc.top_errors == [("timeout", 2), ("HTTP 500", 1)]
    assert acc.http_statuses == {"200": 3, "500": 1}
    assert (acc.retries, acc.retried_calls, acc.has_http) == (3, 2, True)


def test_llm_accounting_per_robot_and_empty() -> None:
    rows = [_call("r2"), _call("r9"), _call("r2", parsed=False, fallback="previous")]
    per_robot = llm_accounting(rows, ["r1", "r2"])
    assert list(per_robot) == ["r1", "r2", "r9"]
    assert per_robot["r1"].calls == 0 and per_robot["r1"].parsed_pct is None
    assert per_robot["r1"].latency_p50_ms is None
    assert (per_robot["r2"].calls, per_robot["r2"].parsed_pct) == (2, 50.0)
    assert per_robot["r2"].has_http is False


# ---------------------------------------------------------------- small helpers


def test_config_order_labels_and_descriptions() -> None:
    assert order_configs(["X", "C4", "B", "C1", "C3"]) == ["C1", "C3", "C4", "B", "X"]
    assert robot_labels([("r1", "Phi-4"), ("r2", "Llama"), ("r3", "Llama")]) == {
        "r1": "Phi-4",
        "r2": "r2: Llama",
        "r3": "r3: Llama",
    }
    assert (
        describe_config({"board": False, "ucb": False, "controller": "dqn"}) == "LLM (no shared board) + DQN"
    )
    assert (
        describe_config({"board": True, "ucb": True, "controller": "double_dqn"})
        == "LLM + shared board + UCB + Double DQN"
    )
    assert describe_config({"board": True, "ucb": True, "controller": "rule"}).endswith(
        "regional rule (no DQN)"
    )


def test_outcomes_from_records_rows(tmp_path: Path) -> None:
    _run(tmp_path, "C3")
    rows = read_rows(m.RecordRow, tmp_path / "records.csv")
    assert outcomes_from_records(rows) == [
        RoundOutcome(r.robot_id, r.round, r.success, r.finish_tick, r.lower_bound) for r in rows
    ]
    assert len(rows) == 3 * 4 and {type(r.success) for r in rows} == {bool}


def test_summary_mismatches_name_the_metric_and_the_round() -> None:
    summary = {"median": 42.0, "iqr": [40.0, 59.75], "round_median": [60.0, 50.0, 45.0], "lbse": None}
    assert summary_mismatches(summary, json.loads(json.dumps(summary))) == []
    assert summary_mismatches(summary, {**summary, "median": 42.0 + 1e-12}) == []
    stored = {**summary, "median": 41.0, "round_median": [60.0, 51.0, 45.0], "lbse": 0.4}
    del stored["iqr"]
    assert summary_mismatches(summary, stored) == [
        "median: 41.0 vs 42.0",
        "iqr: missing (recomputed [40.0, 59.75])",
        "lbse: 0.4 vs None",
        "round_median[2]: 51.0 vs 50.0",
    ]


# ---------------------------------------------------------------- end to end


def _run(out: Path, name: str, faults: str = "", **over: object) -> dict[str, object]:
    overrides = [("rounds", 4), ("max_ticks", 300), ("seed", 1), *over.items()]
    cfg = resolve_config(name, overrides=overrides)
    writer = StubPolicyWriter(seed=1, faults=StubFaults.parse(faults) if faults else StubFaults())
    return write_run(out, run_experiment(cfg, writer, f"{name}-test"))


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A `--config all`-like parent: subdirectories named so that their order is not C1, C4."""
    parent = tmp_path_factory.mktemp("campaign")
    summaries = {
        "C4": _run(parent / "a-C4", "C4", faults="all=0.3"),
        "C1": _run(parent / "z-C1", "C1"),
    }
    (parent / "summary.json").write_bytes(render_json(summary_document("camp", 1, summaries)))
    return parent


def _table(markdown: str, heading: str) -> list[str]:
    section = markdown.split(heading, 1)[1].split("\n## ", 1)[0]
    return [line for line in section.splitlines() if line.startswith("|")]


def test_single_run_report(campaign: Path, tmp_path: Path) -> None:
    run = campaign / "z-C1"
    paths = build_report([run], tmp_path / "out")
    assert paths.files == (tmp_path / "out" / "report.md", tmp_path / "out" / "fig2_trajectories.png",
                           tmp_path / "out" / "fig3_completion.png")  # fmt: skip
    for png in (paths.fig2, paths.fig3):
        data = png.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000
    md = paths.markdown.read_text()
    assert paths.warnings == ()
    assert "OK C1: recomputed metrics agree with summary.json." in md
    oracle = check_run(run)  # the tables against metrics re-derived independently of the code
    assert not oracle.problems, oracle.text()
    assert report_problems(md, {"C1": oracle.summary}) == []
    table2 = _table(md, "## Table II")
    assert table2[0] == "| Metric | C1 |"
    labels = [line.split("|")[1].strip() for line in table2[2:]]
    delta = "*Δ ours − paper*"
    assert labels == [
        "Success (SR %)", "*paper*", delta, "Median [IQR]", "*paper*", delta, "Mean", "*paper*", delta,
        "P90", "*paper*", delta, "Early", "*paper*", delta, "Late", "*paper*", delta,
        "I_c (%)", "*paper*", delta,
    ]  # fmt: skip
    assert "| *paper* | 90/90 (100.0) |" in table2
    assert f"| {delta} | 0.0 pp |" in table2  # 12/12 here, 90/90 in the paper
    assert [line.split("|")[1].strip() for line in _table(md, "## Table III")[2:]] == [
        "LBSE ↑", "*paper*", delta, "WDC_0.10 (ticks) ↓", "*paper*", delta,
    ]  # fmt: skip
    table4 = _table(md, "## Table IV")
    assert table4[0] == "| Config. | Llama-3.3-70B-Instruct | Phi-4 | Llama-3.1-70B-Instruct |"
    assert table4[2].startswith("| C1 |") and table4[3] == "| *paper* | 57.5 | 80.0 | 46.5 |"
    assert table4[4].startswith(f"| {delta} |")
    assert "## Compared with the paper" in md and "the paper orders C1 (69.0)." in md
    assert "![Figure 2: completion ticks over rounds per configuration](fig2_trajectories.png)" in md
    assert "](fig3_completion.png)" in md
    assert "K = 4" in md.split("## Checks", 1)[1].split("## Table II", 1)[0]  # differs from the paper
    llm = md.split("## LLM calls", 1)[1]
    assert "### C1" in llm and "| **all** | 12 | init 3, refine 9 |" in llm
    assert "| **all** | 12/12 (100.0 %) | 0 / 0 |" in llm
    assert default_out_dir([run]) == run / "report"


def test_parent_dir_expands_in_config_order_and_accounts_llm_faults(campaign: Path, tmp_path: Path) -> None:
    assert [run.name for run, _ in expand_run_dirs([campaign])] == ["z-C1", "a-C4"]
    assert all(parent == campaign for _, parent in expand_run_dirs([campaign]))
    paths = build_report([campaign, campaign / "a-C4"], tmp_path / "rep")  # the repeat is dropped
    md = paths.markdown.read_text()
    assert paths.warnings == ()
    oracles = {name: check_run(campaign / f"{prefix}-{name}") for prefix, name in (("z", "C1"), ("a", "C4"))}
    assert all(not v.problems for v in oracles.values()), [v.text() for v in oracles.values()]
    assert report_problems(md, {name: v.summary for name, v in oracles.items()}) == []
    assert _table(md, "## Table II")[0] == "| Metric | C1 | C4 |"
    assert [line.split("|")[1].strip() for line in _table(md, "## Table IV")[2:]] == [
        "C1", "*paper*", "*Δ ours − paper*", "C4", "*paper*", "*Δ ours − paper*",
    ]  # fmt: skip
    assert f"OK C4: recomputed metrics agree with summary.json, {campaign.name}/summary.json." in md
    calls = [json.loads(line) for line in (campaign / "a-C4" / "llm_calls.jsonl").read_text().splitlines()]
    parsed = sum(1 for c in calls if c["parsed"])
    previous = sum(1 for c in calls if c["fallback"] == "previous")
    default = sum(1 for c in calls if c["fallback"] == "default")
    c4 = md.split("### C4", 1)[1]
    assert f"| **all** | {parsed}/12 (" in c4 and f"| {default} / {previous} |" in c4
    assert "No HTTP status or retry recorded" in c4
    assert paths.fig2.read_bytes().startswith(PNG_MAGIC)


def test_mismatching_summary_is_a_warning_in_the_report(campaign: Path, tmp_path: Path) -> None:
    run = tmp_path / "C1"
    shutil.copytree(campaign / "z-C1", run)
    doc = json.loads((run / "summary.json").read_text())
    doc["configurations"]["C1"]["median"] = -1.0
    (run / "summary.json").write_text(json.dumps(doc))
    paths = build_report([run], tmp_path / "out")
    md = paths.markdown.read_text()
    assert len(paths.warnings) == 1 and "median" in paths.warnings[0]
    assert "- **WARNING** C1: summary.json disagrees with the metrics recomputed from records.csv" in md
    assert "  - `median: -1.0 vs " in md


def test_all_timeouts_and_a_free_config_label(tmp_path: Path) -> None:
    """No success at all: "–" cells, an empty box panel, TO markers; a label without paper values."""
    run = tmp_path / "late"
    _run(run, "C3", max_ticks=15, config="C3-short")
    paths = build_report([run], tmp_path / "out")
    md = paths.markdown.read_text()
    table2 = _table(md, "## Table II")
    assert table2[0] == "| Metric | C3-short |"
    assert "| Median [IQR] | – |" in table2 and "| Success (SR %) | 0/12 (0.0) |" in table2
    assert "| *paper* |  |" in table2  # no paper values for a free label
    assert paths.fig2.read_bytes().startswith(PNG_MAGIC)
    assert paths.fig3.read_bytes().startswith(PNG_MAGIC)


def test_unreadable_inputs_are_errors(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match=r"no records\.csv"):
        build_report([tmp_path], tmp_path / "out")
    with pytest.raises(ReportError, match="not a directory"):
        build_report([tmp_path / "missing"], tmp_path / "out")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "records.csv").write_text("robot_id,round\nr1,x\n")
    with pytest.raises(ReportError, match=r"not a records\.csv export"):
        build_report([bad], tmp_path / "out")
