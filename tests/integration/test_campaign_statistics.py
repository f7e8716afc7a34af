"""A tiny campaign's statistics files end to end (issue #23 item 2): campaign.json's statistics
block, campaign.md's sections, campaign_records.csv / .parquet, marl_eval.json, the figure, and
the campaign's plain progress lines off a terminal.

C3 and C4 x 3 seeds, each plain (scored on its training records) and with evaluation rollouts
(variant `ev`, scored on its final evaluation), 3 rounds of at most 200 ticks, in this process.
The expected scores are recomputed here from campaign_records.csv and evals.csv with numpy and
scipy (rliable's trim_mean and Mann-Whitney U), not with the code under test.
"""

from __future__ import annotations

import csv
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.stats

from crossllm.campaign import CampaignSpec, run_campaign
from crossllm.campaign.cells import CampaignResult
from crossllm.campaign.statistics import write_records_table
from tests.helpers import TINY, run_cli

SEEDS = [0, 1, 2]
LABELS = ["C3", "C3-ev", "C4", "C4-ev"]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[CampaignResult, Path]]:
    out = tmp_path_factory.mktemp("stats")
    spec = CampaignSpec("tiny", ["C3", "C4"], SEEDS, variants={"ev": [("eval_every", 3)]},
                        include_baseline=True, overrides=TINY)  # fmt: skip
    yield run_campaign(spec, out, jobs=1, progress=False), out


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def _cost(row: dict[str, str], t_max: int = 200) -> float:
    return float(row["finish_tick"]) if row["success"] == "1" else float(t_max)


def _expected_scores(out: Path, label: str) -> dict[str, list[list[float]]]:
    """seeds x robots: success rate, median and P90 tick cost, from the exported files."""
    records = [r for r in _csv(out / "campaign_records.csv") if r["label"] == label]
    robots = list(dict.fromkeys(r["robot_id"] for r in records))
    scores: dict[str, list[list[float]]] = {"success_rate": [], "median_ticks": [], "p90_ticks": []}
    for seed in SEEDS:
        if label.endswith("-ev"):
            rows = _csv(out / label / f"s{seed}" / "evals.csv")
            last = max(int(r["after_round"]) for r in rows)
            rows = [r for r in rows if int(r["after_round"]) == last]
        else:
            rows = [r for r in records if int(r["seed"]) == seed]
        per = {rid: [r for r in rows if r["robot_id"] == rid] for rid in robots}
        scores["success_rate"].append(
            [sum(r["success"] == "1" for r in per[rid]) / len(per[rid]) for rid in robots]
        )
        scores["median_ticks"].append(
            [float(np.percentile([_cost(r) for r in per[rid]], 50)) for rid in robots]
        )
        scores["p90_ticks"].append([float(np.percentile([_cost(r) for r in per[rid]], 90)) for rid in robots])
    return scores


def test_statistics_block_matches_the_exported_records(campaign: tuple[CampaignResult, Path]) -> None:
    result, out = campaign
    assert result.ok
    stats = json.loads((out / "campaign.json").read_text(encoding="utf-8"))["statistics"]
    assert list(stats["labels"]) == LABELS
    for label in LABELS:
        block = stats["labels"][label]
        assert block["source"] == ("evaluation" if label.endswith("-ev") else "training")
        assert block["seeds"] == SEEDS and block["strata"] == ["r1", "r2", "r3"]
        expected = _expected_scores(out, label)
        assert set(block["scores"]) == set(expected)
        for name, matrix in expected.items():
            np.testing.assert_allclose(block["scores"][name], matrix)
        for name, matrix in expected.items():
            flat = np.asarray(matrix).reshape(-1)
            assert block["metrics"][name]["iqm"]["value"] == pytest.approx(scipy.stats.trim_mean(flat, 0.25))
            assert block["metrics"][name]["mean"]["value"] == pytest.approx(flat.mean())
            low, high = block["metrics"][name]["iqm"]["ci"]
            assert min(flat) <= low <= high <= max(flat)
    # P(C3 fewer ticks than C4) per robot with scipy's Mann-Whitney U, averaged over robots
    c3, c4 = (
        np.asarray(_expected_scores(out, "C3")["median_ticks"]),
        np.asarray(_expected_scores(out, "C4")["median_ticks"]),
    )
    u = [
        scipy.stats.mannwhitneyu(-c3[:, j], -c4[:, j], alternative="greater").statistic / 9 for j in range(3)
    ]
    pair = next(p for p in stats["improvement"]["median_ticks"] if (p["x"], p["y"]) == ("C3", "C4"))
    assert pair["value"] == pytest.approx(float(np.mean(u)))
    assert len(stats["improvement"]["median_ticks"]) == 6  # 4 labels: every pair once
    assert set(stats["profiles"]) == {"success_rate", "median_ticks", "p90_ticks"}


def test_campaign_md_has_the_statistics_and_the_paper_comparison(
    campaign: tuple[CampaignResult, Path],
) -> None:
    _, out = campaign
    md = (out / "campaign.md").read_text(encoding="utf-8")
    for heading in ("## Statistics over runs: IQM and mean", "### Probability of improvement",
                    "## Compared with the paper", "## Files"):  # fmt: skip
        assert heading in md
    assert "evaluation rollouts (evals.csv) after round 3" in md and "training records (records.csv)" in md
    assert "the paper orders C4 (42.0) < C3 (57.0)" in md
    assert (out / "campaign_stats.png").stat().st_size > 10_000


def test_records_table_csv_and_parquet(campaign: tuple[CampaignResult, Path]) -> None:
    _, out = campaign
    rows = _csv(out / "campaign_records.csv")
    assert len(rows) == len(LABELS) * len(SEEDS) * 3 * 3  # cells x robots x rounds
    assert list(rows[0])[:6] == ["campaign", "cell", "label", "variant", "run_id", "config"]
    assert {r["cell"] for r in rows} == {f"{label}/s{s}" for label in LABELS for s in SEEDS}
    cell = _csv(out / "C4-ev" / "s1" / "records.csv")
    mine = [{k: v for k, v in r.items() if k not in ("campaign", "cell", "label", "variant")}
            for r in rows if r["cell"] == "C4-ev/s1"]  # fmt: skip
    assert mine == cell  # every column of the cell's records.csv, verbatim
    pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow is not installed: make install-parquet")
    table = pq.read_table(out / "campaign_records.parquet")
    assert table.num_rows == len(rows) and table.column_names == list(rows[0])
    assert table.column("finish_tick").to_pylist() == [int(r["finish_tick"]) for r in rows]
    assert table.column("success").to_pylist() == [r["success"] == "1" for r in rows]


def test_without_pyarrow_the_csv_is_written_and_the_reason_given(
    campaign: tuple[CampaignResult, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    result, _ = campaign
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow -> ImportError
    csv_path, parquet, note = write_records_table("tiny", result.cells, tmp_path)
    assert csv_path.is_file() and parquet is None and not (tmp_path / "campaign_records.parquet").exists()
    assert "pyarrow is not installed" in note and "crossllm[parquet]" in note


def _check_marl_eval(doc: dict[str, Any]) -> None:
    """marl-eval's documented raw-data format and the checks of its DiagnoseData.check_data
    (marl-eval itself does not install here: its pinned pandas fails to build)."""
    for env, tasks in doc.items():
        algos = [sorted(algos) for algos in tasks.values()]
        assert all(a == algos[0] for a in algos), "the same algorithms in every task"
        runs, steps, metrics = [], [], []
        for algorithms in tasks.values():
            for name, by_run in algorithms.items():
                assert "," not in name
                runs.append(len(by_run))
                for run in by_run.values():
                    steps.append(len(run))
                    assert "absolute_metrics" in run
                    for key, step in run.items():
                        assert key == "absolute_metrics" or (
                            key.startswith("step_") and isinstance(step["step_count"], int)
                        )
                        assert all(isinstance(v, list) and v for k, v in step.items() if k != "step_count")
                        metrics.append(sorted(k for k in step if k not in ("step_count", "elapsed_time")))
        assert len(set(runs)) == 1 and len(set(steps)) == 1 and all(m == metrics[0] for m in metrics), env


def test_marl_eval_json(campaign: tuple[CampaignResult, Path]) -> None:
    _, out = campaign
    doc = json.loads((out / "marl_eval.json").read_text(encoding="utf-8"))
    _check_marl_eval(doc)
    runs = doc["crossllm"]["tiny"]
    assert sorted(runs) == sorted(LABELS) and sorted(runs["C4"]) == ["seed_0", "seed_1", "seed_2"]
    run = runs["C4-ev"]["seed_1"]
    records = _csv(out / "C4-ev" / "s1" / "records.csv")
    first = [r for r in records if r["round"] == "1"]
    assert run["step_0"]["step_count"] == sum(int(r["finish_tick"]) for r in first)
    assert run["step_0"]["tick_cost"] == [_cost(r) for r in first]
    assert run["step_2"]["step_count"] == sum(int(r["finish_tick"]) for r in records)
    evals = [r for r in _csv(out / "C4-ev" / "s1" / "evals.csv") if r["after_round"] == "3"]
    assert run["absolute_metrics"]["tick_cost"] == [_cost(r) for r in evals]


def test_a_campaign_off_a_terminal_prints_plain_lines(tmp_path: Path) -> None:
    args = ("--config", "C3", "--seeds", "0-1", "--rounds", "2", "--max-ticks", "150", "--in-process")
    proc = run_cli("campaign", *args, "--jobs", "1", "--name", "plain", "--out", str(tmp_path), timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "\r" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "cells:" in line]
    assert [line.split(":")[0].strip() for line in lines] == ["plain   1/2 cells", "plain   2/2 cells"]
    assert all("elapsed, ETA" in line for line in lines)
