"""Whole tiny campaigns: cells in a process pool (jobs=2), resume, failures, a distributed cell over Zenoh."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from crossllm.campaign import CampaignSpec, run_campaign
from crossllm.campaign.cells import (
    CampaignResult,
    CellOutcome,
    CellTask,
    completed_summary,
    partial_dir,
    run_cell,
)
from crossllm.launch import free_port
from services.bus.zenoh_bus import router_reachable
from shared.metrics.aggregate import (
    SCALAR_METRICS,
)
from tests.helpers import TINY
from tests.oracle import check_run


def _flaky_runner(task: CellTask) -> CellOutcome:
    """Module level (picklable into spawned workers): C4 seed 1 crashes, the rest run normally."""
    if task.cell.key == "C4/s1":
        raise RuntimeError("simulated crash in C4/s1")
    return run_cell(task)


def _summaries(out: Path, label: str) -> dict[int, dict[str, Any]]:
    found = {}
    for path in sorted((out / label).glob("s*/summary.json")):
        found[int(path.parent.name[1:])] = json.loads(path.read_text())["configurations"][label]
    return found


def test_tiny_campaign_runs_every_cell_and_writes_the_reports(tiny: tuple[CampaignResult, Path]) -> None:
    result, out = tiny
    assert result.ok and [c.status for c in result.cells] == ["done"] * 4
    for label in ("C1", "C4"):
        for seed in (0, 1):
            run_dir = out / label / f"s{seed}"
            assert (run_dir / "records.csv").is_file() and not partial_dir(run_dir).exists()
            cfg = json.loads((run_dir / "config.json").read_text())
            assert (cfg["run_id"], cfg["config"], cfg["seed"]) == (f"tiny-{label}-s{seed}", label, seed)
            assert cfg["rounds"] == 3 and cfg["max_ticks"] == 200
    doc = json.loads((out / "campaign.json").read_text())
    assert doc["status"] == "complete" and doc["counts"]["done"] == 4
    assert [c["run_dir"] for c in doc["cells"]] == ["C1/s0", "C1/s1", "C4/s0", "C4/s1"]
    assert doc["spec"]["overrides"] == [["rounds", 3], ["max_ticks", 200]]
    md = (out / "campaign.md").read_text()
    assert "## Aggregate across seeds: mean [95 % CI]" in md and "## C4: per seed" in md
    png = (out / "campaign_ci.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_aggregate_matches_a_hand_computation(tiny: tuple[CampaignResult, Path]) -> None:
    _, out = tiny
    aggregate = json.loads((out / "campaign.json").read_text())["aggregate"]
    assert list(aggregate) == ["C1", "C4"]
    for label in ("C1", "C4"):
        assert sorted(_summaries(out, label)) == [0, 1] and aggregate[label]["seeds"] == [0, 1]
        # each seed's metrics re-derived from its exports by the independent oracle, not read
        # from the summary.json the same code wrote
        verdicts = {s: check_run(out / label / f"s{s}") for s in (0, 1)}
        assert all(not v.problems for v in verdicts.values()), [v.text() for v in verdicts.values()]
        for metric in SCALAR_METRICS:
            values = [verdicts[s].summary[metric] for s in (0, 1)]
            block = aggregate[label]["metrics"][metric]
            assert [v is None for v in block["values"]] == [v is None for v in values], metric
            assert all(
                math.isclose(got, want, rel_tol=1e-12, abs_tol=1e-12)
                for got, want in zip(block["values"], values, strict=True)
                if want is not None
            ), (metric, block["values"], values)
            kept = [v for v in values if v is not None]
            assert block["n"] == len(kept) and block["n_total"] == 2
            if not kept:
                assert block["mean"] is None and block["ci"] is None
                continue
            assert math.isclose(block["mean"], sum(kept) / len(kept), rel_tol=0, abs_tol=1e-12)
            # Two seeds a, b: resampled means are a, (a+b)/2, b with 1/4, 1/2, 1/4, so the 2.5 / 97.5
            # percentiles of 10,000 resamples are exactly min and max.
            assert block["ci"] == [min(kept), max(kept)]
        assert f"| {label} | 2 |" in (out / "campaign.md").read_text()


def test_resume_skips_finished_cells_and_reruns_a_broken_one_identically(
    tiny: tuple[CampaignResult, Path], tmp_path: Path
) -> None:
    _, source = tiny
    out = tmp_path / "copy"
    shutil.copytree(source, out)  # leave the module fixture untouched
    before = json.loads((out / "campaign.json").read_text())
    spec = CampaignSpec("tiny", ["C1", "C4"], [0, 1], overrides=TINY)

    again = run_campaign(spec, out, jobs=2, progress=False)
    assert [c.status for c in again.cells] == ["skipped (done)"] * 4
    after = json.loads((out / "campaign.json").read_text())
    assert after["aggregate"] == before["aggregate"] and after["counts"]["skipped (done)"] == 4

    records = (out / "C4" / "s1" / "records.csv").read_bytes()
    ticks = (out / "C4" / "s1" / "ticks.csv").read_bytes()
    (out / "C4" / "s1" / "summary.json").unlink()
    (out / "C4" / "s1" / "stale.txt").write_text("from the broken run")
    third = run_campaign(spec, out, jobs=2, progress=False)
    assert {c.cell.key: c.status for c in third.cells} == {
        "C1/s0": "skipped (done)",
        "C1/s1": "skipped (done)",
        "C4/s0": "skipped (done)",
        "C4/s1": "done",
    }
    assert (out / "C4" / "s1" / "records.csv").read_bytes() == records  # determinism
    assert (out / "C4" / "s1" / "ticks.csv").read_bytes() == ticks
    assert not (out / "C4" / "s1" / "stale.txt").exists()  # rerun from scratch
    assert json.loads((out / "campaign.json").read_text())["aggregate"] == before["aggregate"]

    changed = CampaignSpec("tiny", ["C1"], [0], overrides=[("rounds", 3), ("max_ticks", 150)])
    cfg = changed.resolve(changed.cells()[0])
    assert completed_summary(out / "C1" / "s0", cfg, "tiny-C1-s0") is None  # other T_max: not done


def test_a_failing_cell_is_reported_and_the_others_still_aggregate(tmp_path: Path) -> None:
    spec = CampaignSpec("flaky", ["C4"], [0, 1, 2], overrides=[("rounds", 2), ("max_ticks", 150)])
    result = run_campaign(spec, tmp_path, jobs=2, progress=False, cell_runner=_flaky_runner)
    status = {c.cell.key: c.status for c in result.cells}
    assert status == {"C4/s0": "done", "C4/s1": "failed", "C4/s2": "done"}
    assert not result.ok and [c.cell.key for c in result.failed] == ["C4/s1"]
    doc = json.loads((tmp_path / "campaign.json").read_text())
    assert doc["status"] == "incomplete" and doc["counts"]["failed"] == 1
    failed = next(c for c in doc["cells"] if c["key"] == "C4/s1")
    assert "simulated crash in C4/s1" in failed["error"] and failed["summary"] is None
    block = doc["aggregate"]["C4"]
    assert block["seeds"] == [0, 2] and block["metrics"]["median"]["n"] == 2
    assert "## Failures" in (tmp_path / "campaign.md").read_text()
    assert (tmp_path / "C4" / "s0" / "summary.json").is_file()
    assert not (tmp_path / "C4" / "s1").exists()

    healed = run_campaign(spec, tmp_path, jobs=1, progress=False)
    assert [c.status for c in healed.cells] == ["skipped (done)", "done", "skipped (done)"]
    assert json.loads((tmp_path / "campaign.json").read_text())["aggregate"]["C4"]["seeds"] == [0, 1, 2]


def test_a_distributed_cell_over_zenoh_equals_in_process(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    spec = CampaignSpec("dist", ["C3"], [0], overrides=[("rounds", 2), ("max_ticks", 200)])
    result = run_campaign(spec, tmp_path / "d", jobs=2, distributed=True, endpoint=endpoint, progress=False)
    assert result.ok, [c.outcome.error for c in result.cells]
    assert not router_reachable(endpoint)  # the campaign's own router is stopped again
    local = run_campaign(spec, tmp_path / "p", jobs=1, progress=False)
    for name in ("records.csv", "ticks.csv"):
        dist_bytes = (tmp_path / "d" / "C3" / "s0" / name).read_bytes()
        assert dist_bytes == (tmp_path / "p" / "C3" / "s0" / name).read_bytes(), name
    assert result.aggregate == local.aggregate
    doc = json.loads((tmp_path / "d" / "campaign.json").read_text())
    assert doc["mode"] == "distributed" and doc["endpoint"] == endpoint
    again = run_campaign(spec, tmp_path / "d", jobs=2, distributed=True, endpoint=endpoint, progress=False)
    assert [c.status for c in again.cells] == ["skipped (done)"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[CampaignResult, Path]]:
    out = tmp_path_factory.mktemp("campaign")
    spec = CampaignSpec("tiny", ["C1", "C4"], [0, 1], overrides=TINY)
    yield run_campaign(spec, out, jobs=2, progress=False), out


def test_a_cell_written_by_an_older_version_without_the_newer_keys_is_still_done(
    tiny: tuple[CampaignResult, Path], tmp_path: Path
) -> None:
    """config.json of a version before issue #11 had no eval_every / eval_episodes / obstacles and no
    platform per robot: those keys at their defaults are the same configuration; any other value, or
    a key this version does not know, is not."""
    _, source = tiny
    cell = tmp_path / "s0"
    shutil.copytree(source / "C1" / "s0", cell)
    spec = CampaignSpec("tiny", ["C1"], [0], overrides=TINY)
    cfg = spec.resolve(spec.cells()[0])
    path = cell / "config.json"
    doc = json.loads(path.read_text())
    assert doc["eval_every"] == 0 and doc["world"]["obstacles"] == [] and "platform" in doc["roster"][0]

    def stored_as(change: Callable[[dict[str, Any]], None]) -> dict[str, Any] | None:
        older = json.loads(json.dumps(doc))
        change(older)
        path.write_text(json.dumps(older))
        return completed_summary(cell, cfg, "tiny-C1-s0")

    def drop_new_keys(d: dict[str, Any]) -> None:
        del d["eval_every"], d["eval_episodes"], d["world"]["obstacles"]
        for slot in d["roster"]:
            del slot["platform"]

    assert stored_as(drop_new_keys) is not None
    assert stored_as(lambda d: d.update(eval_every=5)) is None  # a value that differs
    assert stored_as(lambda d: d.update(future_key=1)) is None  # a key this version does not know
    assert stored_as(lambda d: d.update(run_id="another")) is None
    assert stored_as(lambda d: d.pop("max_ticks")) is None  # its default (1000) is not this cell's 200
    assert stored_as(lambda d: d["llm"].pop("tick_call_cap")) is None  # not a key known to be neutral
    assert stored_as(lambda d: d["world"].update(min=10**400)) is None  # unreadable: rerun, no crash
