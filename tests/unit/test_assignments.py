"""LLM-to-start assignments (issue #11 item 5): the permutation lists, the permuted rosters, the
campaign cells and the model x start report. Expected values are written out by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from contracts import messages as m
from crossllm.campaign import CampaignSpec, parse_assignments
from crossllm.campaign.assignments import assign_models, assignment_list
from crossllm.campaign.cells import CellOutcome, CellResult
from crossllm.campaign.reports import aggregate_assignments
from crossllm.campaign.spec import Cell
from shared.config import PAPER_MODELS, ConfigError, resolve_config
from shared.exports import render_csv


def test_all_permutations_for_three_in_lexicographic_order() -> None:
    assert assignment_list(3, "all") == [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    assert assignment_list(1, "all") == [(0,)]
    assert len(assignment_list(4, "all")) == 24


def test_sample_for_four_is_deterministic_distinct_and_starts_with_identity() -> None:
    got = assignment_list(4, 5)
    assert got == assignment_list(4, 5)
    assert len(set(got)) == 5 and got[0] == (0, 1, 2, 3)
    # by hand: the documented stream default_rng([1201, 4]).permutation(4), repeats and identity skipped
    rng = np.random.default_rng([1201, 4])
    want = [(0, 1, 2, 3)]
    while len(want) < 5:
        perm = tuple(int(i) for i in rng.permutation(4))
        if perm not in want:
            want.append(perm)
    assert got == want
    assert got == [(0, 1, 2, 3), (3, 0, 2, 1), (3, 2, 0, 1), (1, 0, 3, 2), (1, 0, 2, 3)]  # written down
    assert assignment_list(4, 6)[:5] == got  # a larger sample extends a smaller one
    assert all(sorted(p) == [0, 1, 2, 3] for p in got)
    assert assignment_list(4, 1) == [(0, 1, 2, 3)]


def test_bad_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="only 6"):
        assignment_list(3, 7)
    with pytest.raises(ValueError, match="positive count"):
        assignment_list(3, 0)
    with pytest.raises(ValueError, match="give a count K"):
        assignment_list(9, "all")
    assert parse_assignments("all") == "all" and parse_assignments(" 5 ") == 5
    for bad in ("0", "-2", "x", "2.5", ""):
        with pytest.raises(ValueError, match="--assignments"):
            parse_assignments(bad)


def test_assign_models_moves_models_and_endpoints_not_starts() -> None:
    roster = [
        {
            "robot_id": "a",
            "start": [10.0, 10.0],
            "model": "m-a",
            "llm": {"base_url": "http://127.0.0.1:1/v1"},
        },
        {"robot_id": "b", "start": [-10.0, 10.0], "model": "m-b", "heading": 90.0},
        {"robot_id": "c", "start": [10.0, -10.0], "model": "m-c"},
    ]
    cfg = resolve_config("C4", {"roster": roster}, [], where="test")
    moved = assign_models(cfg, (2, 0, 1))
    assert [s.robot_id for s in moved.robots] == ["a", "b", "c"]
    assert [s.start for s in moved.robots] == [(10.0, 10.0), (-10.0, 10.0), (10.0, -10.0)]
    assert [s.heading for s in moved.robots] == [None, 90.0, None]
    assert [s.model for s in moved.robots] == ["m-c", "m-a", "m-b"]
    assert moved.robots[1].llm is not None and moved.robots[1].llm.base_url == "http://127.0.0.1:1/v1"
    assert moved.robots[0].llm is None and moved.robots[2].llm is None
    assert assign_models(cfg, (0, 1, 2)).robots == cfg.robots
    with pytest.raises(ValueError, match="not a permutation"):
        assign_models(cfg, (0, 0, 1))


def test_campaign_cells_and_labels() -> None:
    spec = CampaignSpec("t", ["C4"], [0, 1], overrides=[("rounds", 2)], assignments="all")
    spec.validate()
    cells = spec.cells()
    assert len(cells) == 12
    assert [c.label for c in cells[::2]] == ["C4-a012", "C4-a021", "C4-a102", "C4-a120", "C4-a201", "C4-a210"]
    assert [c.seed for c in cells[:2]] == [0, 1]
    cfg = spec.resolve(cells[6])  # C4-a120, seed 0: slot r1 runs slot 2's model, ...
    assert cfg.config == "C4-a120" and cfg.seed == 0
    assert [s.model for s in cfg.robots] == [PAPER_MODELS[1], PAPER_MODELS[2], PAPER_MODELS[0]]
    plain = CampaignSpec("t", ["C4"], [0]).cells()
    assert plain == [Cell("C4", None, 0)] and plain[0].label == "C4"
    with pytest.raises(ValueError, match="positive count"):
        CampaignSpec("t", ["C4"], [0], assignments=0).validate()
    with pytest.raises((ValueError, ConfigError), match="only 6"):
        CampaignSpec("t", ["C4"], [0], assignments=9).validate()


def _records(path: Path, rows: list[tuple[str, str, int, int]]) -> None:
    """records.csv whose rows differ in what the assignment table reads: (robot, model, success, tick)."""
    path.mkdir(parents=True)
    base = _record_row()
    records = [
        base.model_copy(update={"robot_id": r, "model": model, "success": bool(s), "finish_tick": t})
        for r, model, s, t in rows
    ]
    (path / "records.csv").write_text(render_csv(m.RecordRow, records), encoding="utf-8")
    roster = [{"robot_id": "r1", "start": [1.0, 2.0]}, {"robot_id": "r2", "start": [-3.0, 4.0]}]
    (path / "config.json").write_text(json.dumps({"roster": roster}), encoding="utf-8")


def _record_row() -> m.RecordRow:
    return m.RecordRow(
        run_id="t", config="C4", seed=0, robot_id="r1", model="A", round=1, success=True, finish_tick=1,
        start_distance=5.0, lower_bound=1, ucb_arm=None, ucb_credit=None, next_arm=None, step_size=1.0,
        near_step_size=0.5, max_turn_deg=45.0, align_threshold_deg=10.0, near_distance=5.0,
        far_misaligned="TURN_ONLY", far_aligned="FORWARD", near_misaligned="TURN_AND_FORWARD_SMALL",
        near_aligned="FORWARD_SMALL", policy_source="llm", episode_reward=None,
        epsilon_end=None, mean_loss=None,
    )  # fmt: skip


def test_model_by_start_table_by_hand(tmp_path: Path) -> None:
    """Two cells of N = 2, K = 2: identity (r1: A, r2: B) and swapped (r1: B, r2: A)."""
    _records(
        tmp_path / "x", [("r1", "A", 1, 40), ("r2", "B", 1, 60), ("r1", "A", 1, 50), ("r2", "B", 0, 100)]
    )
    _records(tmp_path / "y", [("r1", "B", 1, 70), ("r2", "A", 1, 30), ("r1", "B", 1, 90), ("r2", "A", 1, 40)])
    done = CellOutcome("done", {})
    cells = [
        CellResult(Cell("C4", None, 0, (0, 1)), "x", tmp_path / "x", done),
        CellResult(Cell("C4", None, 0, (1, 0)), "y", tmp_path / "y", done),
    ]
    table = aggregate_assignments(cells, resamples=200)["C4"]
    assert table["cells"] == 2 and table["models"] == ["A", "B"] and table["starts"] == ["r1", "r2"]
    assert table["start_positions"] == {"r1": [1.0, 2.0], "r2": [-3.0, 4.0]}

    def mean_sr(block: dict) -> tuple[float | None, float | None]:
        return block["metrics"]["mean"]["mean"], block["metrics"]["success_rate"]["mean"]

    assert mean_sr(table["pairs"]["A|r1"]) == (45.0, 1.0)  # (40 + 50) / 2
    assert mean_sr(table["pairs"]["B|r2"]) == (60.0, 0.5)  # one success of two
    assert mean_sr(table["pairs"]["B|r1"]) == (80.0, 1.0)
    assert mean_sr(table["pairs"]["A|r2"]) == (35.0, 1.0)
    assert mean_sr(table["by_model"]["A"]) == (40.0, 1.0)  # cells: 45 and 35
    assert mean_sr(table["by_model"]["B"]) == (70.0, 0.75)  # cells: 60 and 80; 0.5 and 1.0
    assert mean_sr(table["by_start"]["r1"]) == (62.5, 1.0)  # 45 and 80
    lo, hi = table["by_model"]["B"]["metrics"]["mean"]["ci"]
    assert 60.0 <= lo <= hi <= 80.0 and math.isfinite(lo)
    from crossllm.campaign.reports import _assignment_lines

    md = _assignment_lines("C4", table)
    assert "| model | r1 (1.0, 2.0) | r2 (-3.0, 4.0) | all starts |" in md
    assert any(line.startswith("| B | 80.0 [80.0, 80.0] †; SR 1.000 [1.000, 1.000] † | 60.0 ") for line in md)
    # a plain (unassigned) cell contributes nothing
    assert aggregate_assignments([CellResult(Cell("C4", None, 0), "z", tmp_path / "z", done)]) == {}
