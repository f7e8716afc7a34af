"""Two different boards of one round fail the run, naming both (services/world/rounds.py
`_check_board`): never resolved by the order they arrived in."""

from __future__ import annotations

import hashlib

import pytest

from contracts import keys
from contracts import messages as m
from contracts.registry import encode
from crossllm.testing.nemesis.flood.examples import example
from services.bus import Sample
from services.bus.memory import MemoryBus, MemoryHub
from services.world.service import WorldService
from services.world.state import RunFailed
from shared.config import resolve_config

RUN = "boards"


def _board(cfg_ids: list[str], k: int, rationale: str) -> m.BoardMsg:
    entries = []
    for slot, rid in enumerate(cfg_ids):
        summary = example(m.RoundSummaryMsg, robot_id=rid, round_index=k)
        assert isinstance(summary, m.RoundSummaryMsg)
        entries.append(summary.model_copy(update={"slot": slot, "rationale": rationale}))
    return m.BoardMsg(round=k, entries=entries, best_shared=entries[0].best)


def _world() -> tuple[WorldService, list[str]]:
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 30)])
    return WorldService(MemoryBus(MemoryHub()), cfg, RUN), [s.robot_id for s in cfg.robots]


def test_a_second_different_board_of_the_round_fails_the_run_naming_both() -> None:
    world, ids = _world()
    key = keys.board_round(RUN)
    genuine, forged = _board(ids, 2, "genuine"), _board(ids, 2, "forged")
    world._check_board(Sample(key, genuine, 0, "board"), genuine, 2)
    world._check_board(Sample(key, genuine, 0, "board"), genuine, 2)  # a repeat: the same board
    with pytest.raises(RunFailed) as failed:
        world._check_board(Sample(key, forged, 0, "intruder"), forged, 2)
    first = hashlib.sha256(encode(genuine)).hexdigest()[:12]
    second = hashlib.sha256(encode(forged)).hexdigest()[:12]
    assert str(failed.value).startswith(
        f"two different boards of round 2: {first} (from board) and {second} (from intruder)"
    )


def test_only_boards_a_robot_could_still_refine_from_are_checked() -> None:
    world, ids = _world()
    key = keys.board_round(RUN)
    world._check_board(Sample(key, _board(ids, 1, "a"), 0, "board"), _board(ids, 1, "a"), 3)
    world._check_board(
        Sample(key, _board(ids, 1, "b"), 0, "x"), _board(ids, 1, "b"), 3
    )  # round k-2: read by none
    one = _board(ids[:1], 3, "one robot")  # not the roster: no board of this run, counted invalid
    world._check_board(Sample(key, one, 0, "x"), one, 3)
    assert world.rejections.counts == {("board/round", "invalid"): 1}
    world._check_board(Sample(key, _board(ids, 3, "a"), 0, "board"), _board(ids, 3, "a"), 3)
    with pytest.raises(RunFailed, match="two different boards of round 3"):
        world._check_board(Sample(key, _board(ids, 3, "b"), 0, "x"), _board(ids, 3, "b"), 3)
