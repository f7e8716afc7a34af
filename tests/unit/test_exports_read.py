"""`read_rows` / `parse_csv`, the inverse of `render_csv`: an export read back as its typed rows
renders to the same bytes, on real exports of a run and on hand-made edge rows."""

from __future__ import annotations

from pathlib import Path

import pytest

from contracts import messages as m
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.exports import parse_csv, read_rows, render_csv
from shared.llm.stub import StubFaults
from shared.llm.writers import StubPolicyWriter

EXPORTS: dict[str, type[m.Message]] = {
    "records.csv": m.RecordRow,
    "ticks.csv": m.TickRow,
    "evals.csv": m.EvalRow,
}


@pytest.mark.parametrize("name", ["C4", "C1"])
def test_the_exports_of_a_run_read_back_byte_for_byte(tmp_path: Path, name: str) -> None:
    overrides = [("rounds", 3), ("max_ticks", 200), ("seed", 2), ("eval_every", 1), ("eval_episodes", 2)]
    cfg = resolve_config(name, overrides=overrides)
    result = run_experiment(cfg, StubPolicyWriter(seed=2, faults=StubFaults.parse("all=0.2")), "rt")
    write_run(tmp_path, result)
    for file, model in EXPORTS.items():
        text = (tmp_path / file).read_text(encoding="utf-8")
        rows = read_rows(model, tmp_path / file)
        assert rows, file
        assert render_csv(model, rows) == text, file
    assert read_rows(m.RecordRow, tmp_path / "records.csv") == list(result.records)
    assert read_rows(m.TickRow, tmp_path / "ticks.csv") == list(result.ticks)


def _tick(**over: object) -> m.TickRow:
    base: dict[str, object] = dict(
        run_id="r,un \"1\"", robot_id="r1", round=1, tick=0, x=49.0, y=40.0, heading=0.0,
        action="TURN_ONLY", turn_deg=-0.0, forward=0.0, x_next=49.0, y_next=40.0, heading_next=1e-300,
        distance=5e-324, angle_error=-1.7976931348623157e308, distance_next=0.1 + 0.2,
        angle_error_next=180.0, on_goal_next=False, timeout_next=True, reward=None, epsilon=None,
        llm_action="FORWARD",
    )  # fmt: skip
    return m.TickRow.model_validate({**base, **over})


def _record(**over: object) -> m.RecordRow:
    base: dict[str, object] = dict(
        run_id="run\nwith a newline", config="", seed=2**70, robot_id="r2", model="m", round=10**20,
        success=True, finish_tick=2**63 + 1, start_distance=64.03124237432849, lower_bound=1,
        ucb_arm=None, ucb_credit=None, next_arm="EXPLORE_NEW", step_size=1e16, near_step_size=123456789.0,
        max_turn_deg=45.0, align_threshold_deg=1e-7, near_distance=-0.0, far_misaligned="TURN_ONLY",
        far_aligned="FORWARD", near_misaligned="TURN_AND_FORWARD_SMALL", near_aligned="FORWARD_SMALL",
        policy_source="", episode_reward=None, epsilon_end=2.2250738585072014e-308, mean_loss=None,
    )  # fmt: skip
    return m.RecordRow.model_validate({**base, **over})


def test_edge_rows_round_trip() -> None:
    ticks = [_tick(), _tick(tick=2**62, reward=-0.0, epsilon=1.0, on_goal_next=True, timeout_next=False)]
    records = [_record(), _record(success=False, ucb_arm="KEEP_CURRENT", ucb_credit=-0.0, mean_loss=1e308)]
    for model, rows in ((m.TickRow, ticks), (m.RecordRow, records)):
        text = render_csv(model, rows)
        back = parse_csv(model, text)
        assert render_csv(model, back) == text
        assert [r.model_dump() for r in back] == [r.model_dump() for r in rows]
        assert [repr(r.model_dump()) for r in back] == [repr(r.model_dump()) for r in rows]  # -0.0 kept
    (first, _) = parse_csv(m.TickRow, render_csv(m.TickRow, ticks))
    assert (first.reward, first.epsilon, first.turn_deg, first.heading_next) == (None, None, -0.0, 1e-300)
    assert str(first.turn_deg) == "-0.0"
    (record, _) = parse_csv(m.RecordRow, render_csv(m.RecordRow, records))
    assert (record.config, record.policy_source, record.ucb_arm) == ("", "", None)  # '' stays a str
    assert (record.seed, record.finish_tick) == (2**70, 2**63 + 1)  # ints exact


def test_booleans_read_as_0_1_or_true_false() -> None:
    text = render_csv(m.TickRow, [_tick()])
    header, line = text.splitlines()
    assert ",0,1," in line
    spelled = line.replace(",0,1,", ",false,true,")
    (row,) = parse_csv(m.TickRow, f"{header}\n{spelled}\n")
    assert (row.on_goal_next, row.timeout_next) == (False, True)
    assert render_csv(m.TickRow, [row]) == text


def test_an_empty_export_and_files_that_are_not_the_export() -> None:
    header = render_csv(m.EvalRow, [])
    assert parse_csv(m.EvalRow, header) == []
    with pytest.raises(ValueError, match="columns"):
        parse_csv(m.EvalRow, "")
    with pytest.raises(ValueError, match="columns"):
        parse_csv(m.RecordRow, header)
    with pytest.raises(ValueError, match="line 2: 2 cells"):
        parse_csv(m.EvalRow, header + "a,b\n")
    good = "rid,C4,3,r1,5,2,1,41,59.548,20\n"
    assert parse_csv(m.EvalRow, header + good)[0].finish_tick == 41
    for bad in (good.replace(",41,", ",,"), good.replace(",1,41", ",maybe,41"), good.replace(",20", ",0")):
        with pytest.raises(ValueError):
            parse_csv(m.EvalRow, header + bad)
    with pytest.raises(ValueError):
        parse_csv(m.EvalRow, header + 'rid,"C4\n')  # an unclosed quote
