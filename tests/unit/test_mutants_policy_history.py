"""Kills for the mutation survivors of the table form of a refinement prompt's history (issue #12
item 3, prompts.py): the codes a table carries, values that are not codes, the prompt without UCB
advice and with more than two rounds, and the context block's sorted nested keys.

Expected values are literals; the inputs are the hand-written history of test_prompt_history.py.
"""

from __future__ import annotations

import json
from typing import Any

from shared.policy.prompts import history_entries, history_table, refine_messages
from tests.unit.test_prompt_history import HISTORY, P1, P2, START, WORLD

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
