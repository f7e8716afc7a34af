"""`llm.prompt_history`: the robot's history H_i^k as one object a round (`full`) or as a columnar
table (`table`), which reads back to the same entries, orders the prompt static -> history ->
per-round, and gives the deterministic stub the very same prompt, hence the same policies.
Expected values are written out by hand."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from contracts import messages as m
from services.llm_writers import roster_writer
from services.run_dir import write_run
from shared.config import ConfigError, resolve_config
from shared.experiment import run_experiment
from shared.llm.stub import read_context, stub_reply
from shared.policy.prompts import (
    as_full_form,
    board_entries,
    board_table,
    history_entries,
    history_table,
    refine_messages,
)
from shared.robot.board import Board, summary_dict
from shared.robot.ucb import Arm

P1 = {"step_size": 2.5, "near_step_size": 0.4, "max_turn_deg": 30.0, "align_threshold_deg": 12.5,
      "near_distance": 4.0, "far_misaligned": "TURN_AND_FORWARD", "far_aligned": "FORWARD",
      "near_misaligned": "TURN_AND_FORWARD_SMALL", "near_aligned": "FORWARD_SMALL"}  # fmt: skip
P2 = {**P1, "step_size": 2.75, "near_misaligned": "TURN_ONLY"}
# Two rounds as RobotAgent.end_round writes them (its key order).
HISTORY = [
    {"round": 1, "policy": P1, "source": "llm", "arm": None, "success": True, "finish_tick": 68,
     "credit": None, "episode_reward": -0.1050000000000002, "final_distance": 0.5021300203618541},
    {"round": 2, "policy": P2, "source": "fallback_previous", "arm": "SMALL_MUTATION", "success": False,
     "finish_tick": 1000, "credit": 0.0, "episode_reward": -12.5, "final_distance": 31.25},
]  # fmt: skip
CODES = {"F": "FORWARD", "FS": "FORWARD_SMALL", "T": "TURN_ONLY", "TF": "TURN_AND_FORWARD",
         "TFS": "TURN_AND_FORWARD_SMALL", "KC": "KEEP_CURRENT", "ABS": "ADOPT_BEST_SHARED",
         "SM": "SMALL_MUTATION", "EN": "EXPLORE_NEW", "HWB": "HYBRID_WITH_BEST"}  # fmt: skip
TABLE = {
    "codes": CODES,
    "columns": ["round", "success", "finish_tick", "final_distance", "episode_reward", "source", "arm",
                "credit", "policy.step_size", "policy.near_step_size", "policy.max_turn_deg",
                "policy.align_threshold_deg", "policy.near_distance", "policy.far_misaligned",
                "policy.far_aligned", "policy.near_misaligned", "policy.near_aligned"],
    "rows": [
        [1, True, 68, 0.5021300203618541, -0.1050000000000002, "llm", None, None,
         2.5, 0.4, 30.0, 12.5, 4.0, "TF", "F", "TFS", "FS"],
        [2, False, 1000, 31.25, -12.5, "fallback_previous", "SM", 0.0,
         2.75, 0.4, 30.0, 12.5, 4.0, "TF", "F", "T", "FS"],
    ],
}  # fmt: skip
WORLD = {"min": -50, "max": 50, "topology": "box"}
START = {"x": 49.0, "y": 40.0, "heading": 225.0, "distance": 58.0}
PREAMBLE = (
    'You are robot r1. Your complete history so far is the table "history" in the context block below:'
    ' one row per completed round, oldest first; "columns" names each cell, policy.* is the policy that'
    ' ran in that round, arm the advice that produced it, and "codes" expands the short action and'
    ' advice names. The shared board, when there is one, is the table "board" written the same way:'
    " one row per robot.\n<context>\n"
)


def test_a_two_round_history_as_a_table() -> None:
    assert history_table(HISTORY) == TABLE
    text = json.dumps(history_table(HISTORY)["rows"][0], separators=(",", ":"))
    assert text == (
        '[1,true,68,0.5021300203618541,-0.1050000000000002,"llm",null,null,2.5,0.4,30.0,12.5,4.0,'
        '"TF","F","TFS","FS"]'
    )  # every float as stored: nothing rounded


def test_the_table_reads_back_to_the_same_entries() -> None:
    assert history_entries(TABLE) == HISTORY
    assert history_table([]) == {"codes": CODES, "columns": [], "rows": []}
    assert history_entries(history_table([])) == []


def test_the_column_order_does_not_depend_on_the_key_order_of_an_entry() -> None:
    shuffled = [dict(sorted(entry.items())) for entry in HISTORY]
    assert history_table(shuffled) == TABLE


def test_an_extra_key_follows_the_known_columns_and_a_missing_one_reads_as_null() -> None:
    table = history_table([{"round": 1, "zeta": 7, "alpha": "a"}, {"round": 2, "policy": {"step_size": 1.0}}])
    assert table["columns"] == ["round", "alpha", "zeta", "policy.step_size"]
    assert table["rows"] == [[1, "a", 7, None], [2, None, None, 1.0]]
    assert history_entries(table) == [
        {"round": 1, "alpha": "a", "zeta": 7, "policy": None},
        {"round": 2, "alpha": None, "zeta": None, "policy": {"step_size": 1.0}},
    ]


@pytest.mark.parametrize(
    "bad",
    [None, [], "rows", {"columns": "round", "rows": [[1]]}, {"columns": [1], "rows": [[1]]},
     {"columns": ["round"], "rows": "x"}],
)  # fmt: skip
def test_a_malformed_table_reads_as_no_history(bad: Any) -> None:
    assert history_entries(bad) == []


def test_a_malformed_row_is_skipped() -> None:
    table = {"columns": ["round", "success"], "rows": [[1, True], [2], "x", [3, False, 9], [4, False]]}
    assert history_entries(table) == [{"round": 1, "success": True}, {"round": 4, "success": False}]


def _best(rid: str, round_index: int, tick: int, policy: dict[str, Any]) -> m.BestRecordMsg:
    return m.BestRecordMsg(robot_id=rid, round=round_index, finish_tick=tick, policy=policy)


def _summary(rid: str) -> m.RoundSummaryMsg:
    return m.RoundSummaryMsg(
        slot=0,
        robot_id=rid, model="m", round=2, success=True, finish_tick=40, final_x=10.0, final_y=-5.0,
        final_heading=90.0, final_distance=0.5, policy=P2, policy_source="llm", mission="go",
        rationale="r", expected_dqn_improvement="e", cross_llm_summary="s", current_arm="SMALL_MUTATION",
        next_arm="KEEP_CURRENT", ucb_credit=0.5, episode_reward=1.0, epsilon=0.9,
        action_counts={"FORWARD": 40}, mean_loss=0.1, best=_best(rid, 2, 40, P2),
    )  # fmt: skip


BOARD = Board(2, (_summary("r1"), _summary("r2")), _best("r2", 2, 40, P2))
P2_SORTED = [12.5, "F", "TF", 30.0, "FS", 4.0, "T", 0.4, 2.75]  # P2's fields in name order, coded
POLICY_COLUMNS = ["align_threshold_deg", "far_aligned", "far_misaligned", "max_turn_deg", "near_aligned",
                  "near_distance", "near_misaligned", "near_step_size", "step_size"]  # fmt: skip
BOARD_TABLE = {
    "columns": ["robot_id", "model", "success", "finish_tick", "current_arm", "next_arm",
                "action_counts.FORWARD", "best.finish_tick", *[f"best.policy.{c}" for c in POLICY_COLUMNS],
                "best.robot_id", "best.round", "cross_llm_summary", "episode_reward", "epsilon",
                "expected_dqn_improvement", "final_distance", "final_heading", "final_x", "final_y",
                "mean_loss", "mission", *[f"policy.{c}" for c in POLICY_COLUMNS], "policy_source",
                "rationale", "round", "ucb_credit"],
    "rows": [
        [rid, "m", True, 40, "SM", "KC", 40, 40, *P2_SORTED, rid, 2, "s", 1.0, 0.9, "e", 0.5, 90.0, 10.0,
         -5.0, 0.1, "go", *P2_SORTED, "llm", "r", 2, 0.5]
        for rid in ("r1", "r2")
    ],
}  # fmt: skip
PLATFORM = {"max_step": 1.0, "max_turn_deg": 30.0, "step_noise": 0.0, "turn_noise_deg": 5.0}


def _refine(form: str, board: Board | None = BOARD, platform: dict[str, Any] | None = None) -> list[Any]:
    return refine_messages(
        robot_id="r1", model="Phi-4", policy_round=3, rounds_total=30, goal=(10, -5), world=WORLD,
        max_ticks=1000, start=START, current_policy=P2, history=HISTORY,
        best_own=_best("r1", 1, 68, P1), board=board, mode=Arm.SMALL_MUTATION, platform=platform,
        history_form=form,  # type: ignore[arg-type]
    )  # fmt: skip


def test_the_table_prompt_puts_the_static_part_first_and_the_round_last() -> None:
    system, user = (m["content"] for m in _refine("table"))
    assert system == _refine("full")[0]["content"]  # the system message is the same in both forms
    assert user.startswith(PREAMBLE)
    block = user[len(PREAMBLE) :].split("\n</context>\n", 1)[0]
    keys = list(json.loads(block, object_pairs_hook=lambda pairs: [k for k, _ in pairs]))
    assert keys == ["stage", "robot_id", "model", "rounds_total", "goal", "start", "world", "ranges",
                    "actions", "history", "policy_round", "mode", "current_policy", "best_own",
                    "best_shared", "board"]  # fmt: skip
    assert block.startswith(
        '{"stage":"refine","robot_id":"r1","model":"Phi-4","rounds_total":30,"goal":[10,-5],'
    )
    assert json.loads(block)["history"] == TABLE
    tail = user.split("\n</context>\n", 1)[1]
    assert tail.startswith(
        "Write the policy for round 3 of 30.\nLast round (2) you timed out.\n"
        'Your best so far: tick 68 in round 1.\nShared board after round 2: the table "board" at the end'
        " of the context block, one row per robot.\nBest shared policy: r2, tick 40.\nRefinement advice:"
    )
    assert json.loads(block)["board"] == BOARD_TABLE
    assert tail.endswith(
        "Refinement advice: SMALL_MUTATION: apply a small numerical mutation to the current policy."
    )


def test_the_full_prompt_keeps_its_layout() -> None:
    user = _refine("full")[1]["content"]
    assert user.startswith(
        "You are robot r1. Write the policy for round 3 of 30.\nLast round (2) you timed out.\n"
    )
    block = json.loads(user.split("<context>\n", 1)[1].split("\n</context>", 1)[0])
    assert block["history"] == HISTORY and list(block) == sorted(block)


def test_the_platform_is_static_and_comes_before_the_history() -> None:
    user = _refine("table", platform=PLATFORM)[1]["content"]
    block = user[len(PREAMBLE) :].split("\n</context>\n", 1)[0]
    keys = list(json.loads(block, object_pairs_hook=lambda pairs: [k for k, _ in pairs]))
    assert keys[keys.index("actions") + 1 : keys.index("history") + 1] == ["platform", "history"]


@pytest.mark.parametrize(("board", "platform"), [(BOARD, None), (None, None), (BOARD, PLATFORM)])
def test_a_table_prompt_rewritten_as_the_full_form_is_the_full_prompt(
    board: Board | None, platform: dict[str, Any] | None
) -> None:
    assert as_full_form(_refine("table", board, platform)) == _refine("full", board, platform)
    assert as_full_form(_refine("full", board, platform)) == _refine("full", board, platform)


def test_the_stub_reads_both_forms_alike_and_replies_the_same() -> None:
    full, table = _refine("full"), _refine("table")
    ctx = read_context(table)
    assert ctx == read_context(full)
    assert [(r.round, r.success, r.finish_tick) for r in ctx.history] == [(1, True, 68), (2, False, 1000)]
    assert ctx.history[1].policy is not None and ctx.history[1].policy.step_size == 2.75
    assert ctx.history[1].policy.near_misaligned.value == "TURN_ONLY"
    assert stub_reply(7, "Phi-4", table) == stub_reply(7, "Phi-4", full)


def test_an_unknown_form_is_refused() -> None:
    with pytest.raises(ValueError, match="history_form"):
        _refine("rows")


def test_the_config_key_defaults_to_full_and_is_validated() -> None:
    assert resolve_config("C4").llm.prompt_history == "full"
    assert resolve_config("C4", overrides=[("llm.prompt_history", "table")]).llm.prompt_history == "table"
    with pytest.raises(ConfigError, match=r"llm\.prompt_history"):
        resolve_config("C4", overrides=[("llm.prompt_history", "rows")])


def _records(tmp_path: Path, preset: str, form: str) -> bytes:
    cfg = resolve_config(
        preset, overrides=[("rounds", 4), ("max_ticks", 150), ("seed", 3), ("llm.prompt_history", form)]
    )
    target = tmp_path / f"{preset}-{form}"
    write_run(target, run_experiment(cfg, roster_writer(cfg), "history-form"))
    return (target / "records.csv").read_bytes()


@pytest.mark.parametrize("preset", ["C4", "C1", "C4-hetero"])
def test_the_same_stub_run_with_either_history_form_writes_the_same_records(
    tmp_path: Path, preset: str
) -> None:
    full = _records(tmp_path, preset, "full")
    assert full.count(b"\n") == 1 + 4 * 3  # a header and K x N rows
    assert _records(tmp_path, preset, "table") == full


# ---------------------------------------------------------------- the board as a table


def test_the_board_as_a_table_and_back() -> None:
    entries = [summary_dict(e) for e in BOARD.entries]
    assert board_table(entries) == BOARD_TABLE
    assert board_entries(BOARD_TABLE) == entries
    assert board_table([]) == {"columns": [], "rows": []} and board_entries(board_table([])) == []


def test_a_robot_with_no_best_and_fewer_action_kinds_reads_back_exactly() -> None:
    first = {**summary_dict(_summary("r1")), "best": None, "action_counts": {"TURN_ONLY": 3}}
    second = {**summary_dict(_summary("r2")), "action_counts": {"FORWARD": 39, "TURN_ONLY": 1}}
    table = board_table([first, second])
    assert isinstance(table, dict)
    columns = table["columns"]
    assert columns[6:8] == ["action_counts.FORWARD", "action_counts.TURN_ONLY"]
    assert table["rows"][0][6:9] == [None, 3, None]  # no FORWARD count; best.finish_tick null
    assert table["rows"][1][6:9] == [39, 1, 40]
    assert board_entries(table) == [first, second]


def test_a_board_a_table_cannot_carry_stays_a_list() -> None:
    clash = [{"robot_id": "a", "best": 3}, {"robot_id": "b", "best": {"round": 1}}]
    assert board_table(clash) == clash and board_entries(clash) == clash
    dotted = [{"robot_id": "a", "x.y": 1}]
    assert board_table(dotted) == dotted
    empty = [{"robot_id": "a", "action_counts": {}}, {"robot_id": "b", "action_counts": {"FORWARD": 2}}]
    assert board_table(empty) == empty  # {} would read back as null
    same_keys = [{"robot_id": "a", "best": None}, {"robot_id": "b", "best": {"round": 1}}]
    assert board_table(same_keys) == {"columns": ["robot_id", "best.round"], "rows": [["a", None], ["b", 1]]}


@pytest.mark.parametrize(
    "bad",
    [
        {"columns": "x", "rows": []},
        {"columns": ["a"], "rows": "x"},
        {"columns": ["a"], "rows": 5},
        {"rows": []},
    ],
)
def test_a_malformed_board_table_reads_as_no_entries(bad: Any) -> None:
    assert board_entries(bad) == []
    table = {"columns": ["robot_id", "best", "best.round"], "rows": [["a", 1, 2], ["b"], "x"]}
    assert board_entries(table) == [{"robot_id": "a", "best": 1}]  # a clashing cell is dropped


def test_the_table_form_writes_the_board_once() -> None:
    full, table = _refine("full")[1]["content"], _refine("table")[1]["content"]
    assert full.count("mission: go") == 2 and "mission: go" not in table
    assert table.count('"go"') == 2 and full.count('"mission":"go"') == 2
    assert len(table) < len(full)


def test_every_table_prompt_of_a_run_is_the_full_runs_prompt_rewritten(tmp_path: Path) -> None:
    """Five robots, eight rounds of C4 (stub-written text, real DQN numbers), once in each form:
    every table-form prompt, rewritten by as_full_form, is byte for byte the prompt the full-form
    run sent for the same robot and round (the two runs are the same run: the stub answers both
    alike), and its board went as a table with one row per robot."""
    from shared.config import generated_roster

    roster = [slot.model_dump(mode="json") for slot in generated_roster(5)]
    prompts = {}
    for form in ("full", "table"):
        cfg = resolve_config("C4", overrides=[("rounds", 8), ("max_ticks", 200), ("roster", roster),
                                              ("llm.prompt_history", form)])  # fmt: skip
        write_run(tmp_path / form, run_experiment(cfg, roster_writer(cfg), "boards"))
        rows = [
            json.loads(line) for line in (tmp_path / form / "llm_transcripts.jsonl").read_text().splitlines()
        ]
        prompts[form] = {(r["robot_id"], r["round"]): r["messages"] for r in rows}
    assert prompts["full"].keys() == prompts["table"].keys() and len(prompts["full"]) == 5 * 8
    tables = 0
    for key, messages in prompts["table"].items():
        assert as_full_form(messages) == prompts["full"][key], key
        block = json.loads(messages[-1]["content"].split("<context>\n", 1)[1].split("\n</context>", 1)[0])
        if block["stage"] == "refine":
            assert list(block["board"]) == ["columns", "rows"] and len(block["board"]["rows"]) == 5
            assert "- r1 (" not in messages[-1]["content"]  # the board's lines are not in the prose
            tables += 1
    assert tables == 5 * 7


def test_a_board_no_table_carries_stays_a_list_with_its_lines_in_the_prose() -> None:
    odd = Board(2, (_summary("r1").model_copy(update={"action_counts": {}}), _summary("r2")), None)
    table = _refine("table", odd)[1]["content"]
    assert "Shared board after round 2:\n- r1 (m): reached the goal" in table  # not the pointer
    block = json.loads(table.split("<context>\n", 1)[1].split("\n</context>", 1)[0])
    assert isinstance(block["board"], list) and block["board"][0]["action_counts"] == {}
    assert as_full_form(_refine("table", odd)) == _refine("full", odd)


def test_only_advice_and_policy_region_cells_are_coded() -> None:
    """Free text that happens to spell an action or advice name (or its code) is left alone."""
    entry = {"robot_id": "a", "mission": "FORWARD", "model": "F", "policy_source": "KEEP_CURRENT",
             "current_arm": "KEEP_CURRENT", "next_arm": "WEIRD", "notes": {"far_aligned": "FORWARD"},
             "policy": {"far_aligned": "FORWARD", "comment": "TURN_ONLY"}}  # fmt: skip
    table = board_table([entry])
    assert isinstance(table, dict)
    cells = dict(zip(table["columns"], table["rows"][0], strict=True))
    assert cells == {
        "robot_id": "a", "model": "F", "current_arm": "KC", "next_arm": "WEIRD", "mission": "FORWARD",
        "notes.far_aligned": "FORWARD", "policy.comment": "TURN_ONLY", "policy.far_aligned": "F",
        "policy_source": "KEEP_CURRENT",
    }  # fmt: skip
    assert board_entries(table) == [entry]  # "F" as a model name is not decoded; WEIRD stays


def test_a_malformed_row_before_good_ones_is_skipped_and_deep_clashes_too() -> None:
    """A column that is both a value and an object (no table of ours has one): the value set first
    stays, the deeper cells are dropped."""
    columns = ["robot_id", "best", "best.policy.step_size"]
    table = {"columns": columns, "rows": [["a"], ["b", 1, 2.0], ["c", None, 3.0]]}
    assert board_entries(table) == [{"robot_id": "b", "best": 1}, {"robot_id": "c", "best": None}]


def test_as_full_form_finds_the_last_user_message_and_leaves_odd_contexts_alone() -> None:
    table = _refine("table")
    full = _refine("full")
    reply = {"role": "assistant", "content": "{}"}
    assert as_full_form([*table, reply]) == [*full, reply]  # the user message is not the last one
    assert as_full_form([table[1], reply]) == [full[1], reply]
    user = table[1]["content"]
    block = json.loads(user.split("<context>\n", 1)[1].split("\n</context>", 1)[0])
    block["history"] = []  # a list, not a table: not a table prompt of ours
    odd = (
        user.split("<context>\n", 1)[0]
        + "<context>\n"
        + json.dumps(block)
        + "\n</context>\n"
        + user.split("\n</context>\n", 1)[1]
    )
    assert as_full_form([table[0], {"role": "user", "content": odd}])[1]["content"] == odd


# ----------------------------------------------------------------------------------------------------
# Kills for the mutation survivors of the table form of a refinement prompt's history (issue #12
# item 3, prompts.py): the codes a table carries, values that are not codes, the prompt without UCB
# advice and with more than two rounds, and the context block's sorted nested keys.
#
# Expected values are literals; the inputs are the hand-written history of test_prompt_history.py.


THIRD = {"round": 3, "policy": P2, "source": "llm", "arm": "KEEP_CURRENT", "success": True,
         "finish_tick": 44, "credit": 0.25, "episode_reward": 3.5, "final_distance": 0.25}  # fmt: skip


def test_a_table_is_decoded_with_the_codes_it_carries_and_unknown_values_stay() -> None:
    table = {
        "codes": {"Q": "FORWARD"},
        "columns": ["arm", "source", "policy.far_aligned"],
        "rows": [["Q", "F", "Q"], ["ZZ", "Q", "F"]],
    }
    assert history_entries(table) == [
        {"arm": "FORWARD", "source": "F", "policy": {"far_aligned": "FORWARD"}},
        {
            "arm": "ZZ",
            "source": "Q",
            "policy": {"far_aligned": "F"},
        },  # "source" is not coded; ZZ, F: no codes
    ]


def test_only_coded_columns_are_encoded_and_an_unknown_name_is_kept() -> None:
    entry = {"round": 1, "policy": {**P1, "far_aligned": "JUMP"}, "source": "FORWARD", "arm": "EXPLORE_NEW"}
    (row,) = history_table([entry])["rows"]
    columns = history_table([entry])["columns"]
    cells = dict(zip(columns, row, strict=True))
    assert cells["source"] == "FORWARD"  # a text column, even when it reads like an action
    assert cells["arm"] == "EN"
    assert cells["policy.far_aligned"] == "JUMP"  # no code for it: written as it is
    assert cells["policy.far_misaligned"] == "TF"


def test_a_table_prompt_without_advice_names_the_newest_of_three_rounds() -> None:
    """UCB off (C1, C2): mode None. With three rounds the last one is round 3, not the second."""
    _, user = (
        m["content"]
        for m in refine_messages(
            robot_id="r1",
            model="Phi-4",
            policy_round=4,
            rounds_total=30,
            goal=(10, -5),
            world=WORLD,
            max_ticks=1000,
            start=START,
            current_policy=P2,
            history=[*HISTORY, THIRD],
            best_own=None,
            board=None,
            mode=None,
            history_form="table",
        )
    )
    block = user.split("<context>\n", 1)[1].split("\n</context>\n", 1)[0]
    context: dict[str, Any] = json.loads(block)
    assert context["mode"] is None
    assert [row[0] for row in context["history"]["rows"]] == [1, 2, 3]
    assert '"start":{"distance":58.0,"heading":225.0,"x":49.0,"y":40.0}' in block  # nested keys sorted
    tail = user.split("\n</context>\n", 1)[1]
    assert "Last round (3) you reached the goal at tick 44." in tail
    assert "Last round (2)" not in tail
