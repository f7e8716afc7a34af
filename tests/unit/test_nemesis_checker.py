"""The nemesis' checker on hand-made export directories, its fault schedule, and its helpers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from crossllm.testing.nemesis import (
    KINDS,
    Fault,
    LogTail,
    RunResult,
    Workload,
    fault_schedule,
    observe,
    parse_kinds,
    progress_after,
    table,
)
from crossllm.testing.nemesis import suite as nemesis
from crossllm.testing.nemesis.checker import FileDiff, check_run

TICK_HEADER = "run_id,robot_id,round,tick,x,reward\n"
RECORD_HEADER = "run_id,robot_id,round,success,finish_tick\n"


def _call(robot: str, k: int, **changes: object) -> dict[str, object]:
    call = {"robot_id": robot, "round": k, "stage": "init" if k == 1 else "refine", "latency_ms": 12.5,
            "http_status": 200, "retries": 0, "parsed": True}  # fmt: skip
    return {**call, **changes}


def write_exports(
    out: Path,
    run_id: str = "ref",
    ticks: list[str] | None = None,
    calls: list[dict[str, object]] | None = None,
) -> Path:
    """A tiny run directory: 2 robots x 2 rounds, 2 ticks per round."""
    out.mkdir(parents=True, exist_ok=True)
    rows = ticks or _ticks(run_id)
    (out / "ticks.csv").write_text(TICK_HEADER + "".join(row + "\n" for row in rows))
    records = [f"{run_id},{r},{k},0,2" for r in ("r1", "r2") for k in (1, 2)]
    (out / "records.csv").write_text(RECORD_HEADER + "".join(row + "\n" for row in records))
    calls = calls or [_call(r, k) for k in (1, 2) for r in ("r1", "r2")]
    (out / "llm_calls.jsonl").write_text("".join(json.dumps(c) + "\n" for c in calls))
    return out


def _by_name(diffs: list[FileDiff]) -> dict[str, FileDiff]:
    return {d.name: d for d in diffs}


def _ticks(run_id: str = "ref") -> list[str]:
    return [f"{run_id},{r},{k},{t},{k + t * 0.5},-0.01" for r in ("r1", "r2") for k in (1, 2) for t in (0, 1)]


def test_identical_exports_check_clean(tmp_path: Path) -> None:
    diffs = check_run(write_exports(tmp_path / "ref"), write_exports(tmp_path / "run"))
    assert [d.name for d in diffs] == ["records.csv", "ticks.csv", "llm_calls.jsonl"]
    assert all(d.ok and d.differing == d.missing == d.extra == d.retried == 0 for d in diffs)
    assert _by_name(diffs)["ticks.csv"].reference_rows == _by_name(diffs)["ticks.csv"].rows == 8


def test_one_differing_tick_value_is_one_differing_row(tmp_path: Path) -> None:
    ticks = _ticks()
    ticks[5] = ticks[5].replace("-0.01", "0.99")  # r2 round 1 tick 1
    diffs = _by_name(check_run(write_exports(tmp_path / "ref"), write_exports(tmp_path / "run", ticks=ticks)))
    assert (diffs["ticks.csv"].differing, diffs["ticks.csv"].missing, diffs["ticks.csv"].extra) == (1, 0, 0)
    assert not diffs["ticks.csv"].ok and diffs["records.csv"].ok
    assert diffs["ticks.csv"].examples == ["ticks.csv r2/1/1: reward '-0.01' -> '0.99'"]


def test_a_missing_row_and_a_duplicated_row(tmp_path: Path) -> None:
    ticks = _ticks()
    missing = ticks[:3] + ticks[4:]
    diffs = _by_name(check_run(write_exports(tmp_path / "ref"), write_exports(tmp_path / "a", ticks=missing)))
    assert (diffs["ticks.csv"].differing, diffs["ticks.csv"].missing, diffs["ticks.csv"].extra) == (0, 1, 0)
    assert diffs["ticks.csv"].examples == ["ticks.csv r1/2/1: missing"]
    doubled = [*ticks, ticks[0]]  # a row delivered twice and stored twice: not idempotent
    diffs = _by_name(check_run(write_exports(tmp_path / "ref"), write_exports(tmp_path / "b", ticks=doubled)))
    assert (diffs["ticks.csv"].differing, diffs["ticks.csv"].missing, diffs["ticks.csv"].extra) == (0, 0, 1)


def test_latency_alone_differs_by_nothing(tmp_path: Path) -> None:
    calls = [_call(r, k, latency_ms=999.0 + k) for k in (1, 2) for r in ("r1", "r2")]
    diffs = _by_name(check_run(write_exports(tmp_path / "ref"), write_exports(tmp_path / "run", calls=calls)))
    assert diffs["llm_calls.jsonl"].ok and diffs["llm_calls.jsonl"].differing == 0


def test_a_retried_call_counts_apart_only_when_tolerated(tmp_path: Path) -> None:
    calls = [_call(r, k) for k in (1, 2) for r in ("r1", "r2")]
    calls[2] = _call("r1", 2, retries=1, http_status=200, latency_ms=1500.0)
    ref, run = write_exports(tmp_path / "ref"), write_exports(tmp_path / "run", calls=calls)
    tolerated = _by_name(check_run(ref, run, tolerate_retries=True))["llm_calls.jsonl"]
    assert (tolerated.retried, tolerated.differing, tolerated.ok) == (1, 0, True)
    strict = _by_name(check_run(ref, run))["llm_calls.jsonl"]
    assert (strict.retried, strict.differing, strict.ok) == (0, 1, False)
    calls[2] = _call("r1", 2, retries=1, parsed=False)  # a retry that changed the outcome still differs
    run = write_exports(tmp_path / "run2", calls=calls)
    changed = _by_name(check_run(ref, run, tolerate_retries=True))["llm_calls.jsonl"]
    assert (changed.retried, changed.differing) == (0, 1)


def test_the_run_id_column_maps_to_the_reference_and_a_foreign_one_differs(tmp_path: Path) -> None:
    ref, run = write_exports(tmp_path / "ref", "ref-id"), write_exports(tmp_path / "run", "run-id")
    assert all(d.ok for d in check_run(ref, run, run_ids=("run-id", "ref-id")))
    assert _by_name(check_run(ref, run))["ticks.csv"].differing == 8  # unmapped: every row differs
    ticks = _ticks("run-id")
    ticks[0] = ticks[0].replace("run-id", "other-run")  # a row of another run in this run's exports
    run = write_exports(tmp_path / "run2", "run-id", ticks=ticks)
    assert _by_name(check_run(ref, run, run_ids=("run-id", "ref-id")))["ticks.csv"].differing == 1


def test_an_absent_export_is_all_missing(tmp_path: Path) -> None:
    ref, run = write_exports(tmp_path / "ref"), write_exports(tmp_path / "run")
    (run / "ticks.csv").unlink()
    ticks = _by_name(check_run(ref, run))["ticks.csv"]
    assert (ticks.present, ticks.missing, ticks.ok) == (False, 8, False)


# -- the schedule -----------------------------------------------------------------------------------
def test_the_fault_schedule_is_deterministic_for_a_seed() -> None:
    workload = Workload()
    first = fault_schedule(50, 7, KINDS, workload)
    assert first == fault_schedule(50, 7, KINDS, workload)
    assert first != fault_schedule(50, 8, KINDS, workload)
    counts = {kind: sum(f.kind == kind for f in first) for kind in KINDS}
    assert set(counts.values()) <= {50 // len(KINDS), 50 // len(KINDS) + 1}  # shuffled cycles: balanced
    assert [f.index for f in first] == list(range(50))
    for fault in first:
        assert 1 <= fault.round <= workload.rounds and 0 <= fault.slot < len(workload.robot_ids)
        assert 0.0 <= fault.delay_s <= nemesis.TICK_DELAY_S
        assert fault.delay_s == 0.0 or fault.timing == "tick"
    assert {f.timing for f in first} == {"tick", "boundary"}


def test_parse_kinds_accepts_bare_roles_and_aliases() -> None:
    assert parse_kinds("robot,world,sigstop,restart:router,robot") == (
        "kill9:robot", "kill9:world", "sigstop:robot", "restart:router",
    )  # fmt: skip
    assert parse_kinds(",".join(KINDS)) == KINDS
    with pytest.raises(ValueError, match="no fault kind 'sigkill:world'"):
        parse_kinds("sigkill:world")
    result = CliRunner().invoke(nemesis.main, ["--kinds", "disk"])
    assert result.exit_code == 2 and "no fault kind 'disk'" in result.output


def test_fault_labels() -> None:
    workload = Workload()
    assert Fault(0, "kill9:robot", "tick", 2, 0.125, 1).label(workload) == (
        "kill9:robot r2 at +0.12 s into round 2"
    )
    assert (
        Fault(1, "kill9:world", "boundary", 3).label(workload) == "kill9:world at the boundary after round 3"
    )


# -- the world's log and recovery -------------------------------------------------------------------
def test_log_tail_reads_growing_and_replaced_logs_and_finds_progress(tmp_path: Path) -> None:
    log = tmp_path / "world.log"
    tail = LogTail(log)
    tail.poll()  # no file yet
    log.write_text("2026-01-02 03:04:05,100 crossllm.world INFO round 1 starts\n2026-01-02 03:04:05,9")
    tail.poll()
    assert len(tail.lines) == 1 and tail.where() == "round 1 rollout"
    with log.open("a") as handle:
        handle.write("00 crossllm.world INFO round 1 rollout done after 40 ticks\n")
    tail.poll()
    assert tail.where() == "boundary after round 1"
    t0 = observe.line_time("2026-01-02 03:04:05,100", 0.0)
    assert observe.line_time("2026-01-02 03:04:05,900 x", 0.0) == pytest.approx(t0 + 0.8)
    assert observe.line_time("not a timestamp", 42.0) == 42.0
    assert progress_after(tail, t0 + 0.1) is None
    log.write_text("2026-01-02 03:04:07,000 crossllm.world INFO round 2 starts\n")  # a restarted world's log
    tail.poll()
    assert progress_after(tail, t0 + 0.1) == pytest.approx(t0 + 1.9)
    assert progress_after(tail, t0 - 1) == pytest.approx(t0)  # the first round start counts too
    log.write_text("2026-01-02 03:04:09,000 crossllm.world INFO run x done\n")
    tail.poll()
    assert tail.where() == "after the world finished"
    assert progress_after(tail, t0 + 2.5) == pytest.approx(t0 + 3.9)


# -- finding processes ------------------------------------------------------------------------------


# -- the table --------------------------------------------------------------------------------------
def test_the_table_sums_per_kind_and_in_total(tmp_path: Path) -> None:
    ref, run = write_exports(tmp_path / "ref"), write_exports(tmp_path / "run")
    ticks = _ticks()
    ticks[0] = ticks[0].replace("-0.01", "5")
    bad = write_exports(tmp_path / "bad", ticks=ticks)
    results = [
        RunResult("a", str(run), Fault(0, "kill9:robot", "tick", 1), completed=True, injected=True,
                  recover_s=1.0, files=check_run(ref, run)),
        RunResult("b", str(bad), Fault(1, "kill9:robot", "boundary", 2), completed=True, injected=True,
                  recover_s=3.0, files=check_run(ref, bad)),
        RunResult("c", str(run), Fault(2, "kill9:world", "tick", 1), completed=False, injected=True),
    ]  # fmt: skip
    lines = table(results, round_s=0.5).splitlines()
    assert lines[2] == "kill9:robot | 2 | 2 | 2 | 1 | 0 | 0 | 0 | 0 | 0 | 2.00"
    assert lines[3] == "kill9:world | 1 | 1 | 0 | 0 | 0 | 0 | 0 | 0 | 0 | -"
    assert lines[4] == "total | 3 | 3 | 2 | 1 | 0 | 0 | 0 | 0 | 0 | 2.00"
    assert "an uninterrupted round takes 0.50 s here" in lines[-1]
    assert [r.ok for r in results] == [True, False, False]
    reference = RunResult("ref", str(ref), None, completed=True)
    assert not nemesis.suite_ok(reference, results) and nemesis.suite_ok(reference, results[:1])
