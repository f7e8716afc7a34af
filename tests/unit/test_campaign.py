"""Campaigns: grid, worker processes, resume, failures, reports, and the across-seed aggregate."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from crossllm.campaign import CampaignSpec, parse_seeds, parse_variant, run_campaign
from crossllm.campaign.cells import CellOutcome, CellTask, completed_summary, run_cell
from shared.config import ConfigError
from shared.metrics.aggregate import (
    aggregate_metric,
    bootstrap_ci,
)
from tests.helpers import REPO, TINY


def _interrupting_runner(task: CellTask) -> CellOutcome:
    if task.cell.seed == 1:
        raise KeyboardInterrupt
    return run_cell(task)


# ------------------------------------------------------------------------------------------- seeds


@pytest.mark.parametrize(
    ("text", "seeds"),
    [("0-4", [0, 1, 2, 3, 4]), ("0,2,5", [0, 2, 5]), ("3", [3]), (" 7 ", [7]), ("0-1,9", [0, 1, 9])],
)
def test_parse_seeds(text: str, seeds: list[int]) -> None:
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty item"),
        ("1,,2", "empty item"),
        ("a", "'a' is not a seed"),
        ("1-x", "'1-x' is not a seed"),
        ("4-0", "runs backwards"),
        ("0-2,1", "[1] listed more than once"),
        ("-1", "not a seed"),
    ],
)
def test_parse_seeds_errors_say_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=None) as err:
        parse_seeds(text)
    assert message in str(err.value)


def test_parse_variant() -> None:
    assert parse_variant("c2.8:ucb_c=2.8") == ("c2.8", [("ucb_c", 2.8)])
    assert parse_variant("w:beta=0.1,world.topology=torus") == (
        "w",
        [("beta", 0.1), ("world.topology", "torus")],
    )
    assert parse_variant("s:goal=[3,4]") == ("s", [("goal", [3, 4])])
    with pytest.raises(ValueError, match="NAME:KEY=VALUE"):
        parse_variant("ucb_c=2.8")
    with pytest.raises(ValueError, match="not run-id safe"):
        parse_variant("a/b:ucb_c=1")


# --------------------------------------------------------------------------------------- aggregate


def test_bootstrap_hand_cases() -> None:
    agg = aggregate_metric([1.0, 2.0, 3.0])
    assert agg.mean == 2.0 and agg.n == 3 and not agg.single_seed
    assert agg.ci_low is not None and agg.ci_high is not None
    assert 1.0 <= agg.ci_low <= 2.0 <= agg.ci_high <= 3.0
    # P(resampled mean = 1) = 1/27 > 2.5 %: the percentile interval is the full range here.
    assert (agg.ci_low, agg.ci_high) == (1.0, 3.0)
    assert aggregate_metric([1.0, 2.0, 3.0]) == agg  # deterministic for the fixed seed
    # The interval against the exact bootstrap distribution (not a copy of the code):
    # tests/unit/test_oracle_metrics.py::test_the_campaign_bootstrap_interval_matches_the_exact_bootstrap
    data = np.array([0.3, 1.7, 2.2, 3.9, 4.1, 5.6, 6.05, 7.3, 8.8, 9.45])
    got = bootstrap_ci([float(v) for v in data])
    assert 2.5 < got[0] < float(data.mean()) < got[1] < 7.5  # about mean +- 1.96 sd / sqrt(n)
    assert bootstrap_ci([float(v) for v in data], seed=1) != got  # the seed is the only randomness


def test_bootstrap_degenerate_cases() -> None:
    same = aggregate_metric([0.1, 0.1, 0.1, 0.1])
    assert (same.mean, same.ci_low, same.ci_high) == (0.1, 0.1, 0.1)
    one = aggregate_metric([None, 42.0, None])
    assert (one.mean, one.ci_low, one.ci_high, one.n, one.n_total) == (42.0, 42.0, 42.0, 1, 3)
    assert one.single_seed and one.to_dict()["single_seed"]
    assert one.to_dict()["values"] == [None, 42.0, None]
    none = aggregate_metric([None, None])
    assert none.mean is None and none.ci_low is None and none.n == 0 and none.to_dict()["ci"] is None
    two = aggregate_metric([10, 20])
    assert (two.mean, two.ci_low, two.ci_high) == (15.0, 10.0, 20.0)
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_ci([])


# ------------------------------------------------------------------------------------ spec checks


def test_spec_errors_before_anything_runs(tmp_path: Path) -> None:
    out = tmp_path / "never"
    bad = [
        (CampaignSpec("x", ["C9"], [0]), "unknown configuration"),
        (CampaignSpec("x", ["C1"], []), "at least one seed"),
        (CampaignSpec("x", ["C1"], [0, 0]), "seeds listed twice"),
        (CampaignSpec("bad name", ["C1"], [0]), "not run-id safe"),
        (CampaignSpec("x", ["C1"], [0], variants={"a*b": [("ucb_c", 1.0)]}), "not run-id safe"),
        (
            CampaignSpec("x", ["C4", "C4-no-board"], [0], variants={"no-board": []}, include_baseline=True),
            "collide",
        ),
    ]
    for spec, message in bad:
        with pytest.raises(ValueError, match=message):
            run_campaign(spec, out, jobs=1, progress=False)
    with pytest.raises(ConfigError, match="rounds"):
        run_campaign(CampaignSpec("x", ["C1"], [0], overrides=[("rounds", 0)]), out, jobs=1, progress=False)
    assert not out.exists()


def test_grid_names_and_variants() -> None:
    spec = CampaignSpec("camp", ["C3"], [0, 5], variants={"c2.8": [("ucb_c", 2.8)]}, include_baseline=True)
    cells = spec.cells()
    assert [c.key for c in cells] == ["C3/s0", "C3/s5", "C3-c2.8/s0", "C3-c2.8/s5"]
    assert [c.run_id("camp") for c in cells][2] == "camp-C3-c2.8-s0"
    cfg = spec.resolve(cells[3])
    assert (cfg.config, cfg.seed, cfg.ucb_c, cfg.controller) == ("C3-c2.8", 5, 2.8, "rule")
    assert spec.resolve(cells[0]).ucb_c == 1.4
    assert [c.label for c in CampaignSpec("c", ["C1"], [0], variants={"v": []}).cells()] == ["C1-v"]


# ------------------------------------------------------------------------------------ tiny campaign


def test_an_interrupted_campaign_keeps_finished_cells_and_reports(tmp_path: Path) -> None:
    spec = CampaignSpec("intr", ["C3"], [0, 1, 2], overrides=[("rounds", 2), ("max_ticks", 150)])
    with pytest.raises(KeyboardInterrupt):
        run_campaign(spec, tmp_path, jobs=1, progress=False, cell_runner=_interrupting_runner)
    doc = json.loads((tmp_path / "campaign.json").read_text())
    assert doc["status"] == "interrupted"
    assert [c["status"] for c in doc["cells"]] == ["done", "interrupted", "interrupted"]
    assert doc["aggregate"]["C3"]["metrics"]["median"]["single_seed"]
    assert "†" in (tmp_path / "campaign.md").read_text()
    assert completed_summary(tmp_path / "C3" / "s0", spec.resolve(spec.cells()[0]), "intr-C3-s0")


def test_variants_get_their_own_label_run_id_and_directory(tmp_path: Path) -> None:
    spec = CampaignSpec(
        "var", ["C3"], [4], variants={"c2.8": [("ucb_c", 2.8)]}, include_baseline=True, overrides=TINY
    )
    result = run_campaign(spec, tmp_path, jobs=1, progress=False)
    assert result.ok and list(result.aggregate) == ["C3", "C3-c2.8"]
    cfg = json.loads((tmp_path / "C3-c2.8" / "s4" / "config.json").read_text())
    assert (cfg["run_id"], cfg["config"], cfg["ucb_c"]) == ("var-C3-c2.8-s4", "C3-c2.8", 2.8)
    summary = json.loads((tmp_path / "C3-c2.8" / "s4" / "summary.json").read_text())
    assert list(summary["configurations"]) == ["C3-c2.8"]
    assert result.aggregate["C3-c2.8"]["variant"] == "c2.8"
    assert result.aggregate["C3"]["metrics"]["median"]["single_seed"]


# ------------------------------------------------------------------------------------- distributed


# ------------------------------------------------------------------------------------- the package

CAMPAIGN_MODULES = ("assignments", "spec", "cells", "statistics", "reports", "executors", "run")
"""crossllm/campaign/ in the package docstring's order: each module imports only those before it."""


def _campaign_imports(path: Path) -> set[str]:
    """The modules of crossllm/campaign/ that `path` imports (`<package>`: the package itself)."""
    found: set[str] = set()
    modules = {*CAMPAIGN_MODULES, "k8s"}
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level:  # relative: .spec, . import spec
            found |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
            continue
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[:2] == ["crossllm", "campaign"]:
                found.add(parts[2] if len(parts) > 2 and parts[2] in modules else "<package>")
    return found


def test_the_campaign_modules_import_only_the_ones_before_them() -> None:
    folder = REPO / "crossllm" / "campaign"
    allowed = {name: set(CAMPAIGN_MODULES[:i]) for i, name in enumerate(CAMPAIGN_MODULES)}
    allowed["k8s"] = {"spec"}  # the Job emitter needs the spec and its file, nothing that runs cells
    assert {p.stem for p in folder.glob("*.py")} == {*allowed, "__init__"}
    for name, ok in allowed.items():
        imported = _campaign_imports(folder / f"{name}.py")
        assert imported <= ok, f"crossllm/campaign/{name}.py imports {sorted(imported - ok)}"
    assert _campaign_imports(folder / "__init__.py") <= {*allowed}  # it re-exports from the modules only
