"""Board delivery quality (issue #11): loss, delay and tick noise of what each robot receives.

Expected values are computed here by hand, from numpy's documented `default_rng(seed_sequence)`
streams and the rules written in shared/robot/board.py, never by calling the function under test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from contracts import messages as m
from shared.config import BoardDelivery, resolve_config
from shared.policy.schema import DEFAULT_POLICY
from shared.robot.board import (
    LOSS_STREAM,
    NOISE_STREAM,
    Board,
    best_shared_policy,
    board_view_rows,
    build_board,
    deliver,
    received_board,
    source_round,
)

POLICY = {**DEFAULT_POLICY.as_dict(), "step_size": 1.0}


def _policy(step_size: float) -> dict[str, object]:
    return {**DEFAULT_POLICY.as_dict(), "step_size": step_size}


def entry(rid: str, k: int, success: bool, tick: int, best: tuple[int, int] | None) -> m.RoundSummaryMsg:
    """An entry of B^k; `best` = (round, finish_tick) of the robot's best-so-far."""
    rec = (
        m.BestRecordMsg(robot_id=rid, round=best[0], finish_tick=best[1], policy=_policy(float(best[1])))
        if best
        else None
    )
    return m.RoundSummaryMsg(
        slot=0,
        robot_id=rid, model="m", round=k, success=success, finish_tick=tick, final_x=0.0, final_y=0.0,
        final_heading=0.0, final_distance=0.0, policy=POLICY, policy_source="llm", mission="",
        rationale="", expected_dqn_improvement="", cross_llm_summary="", current_arm=None, next_arm=None,
        ucb_credit=None, episode_reward=None, epsilon=None, action_counts={}, mean_loss=None, best=rec,
    )  # fmt: skip


def board3(k: int = 2) -> Board:
    """r1 reached the goal at 40 (its best, this round), r2 timed out (best 35 of round 1), r3 at
    60 (best 50 of round 1)."""
    return build_board(
        k,
        [
            entry("r1", k, True, 40, (k, 40)),
            entry("r2", k, False, 1000, (1, 35)),
            entry("r3", k, True, 60, (1, 50)),
        ],
    )


def test_perfect_delivery_is_the_true_board_unchanged() -> None:
    board = board3()
    for reader in range(3):
        got, view = deliver(board, reader, 2, BoardDelivery(), seed=7, max_ticks=1000)
        assert got is board  # the very object: the paper's prompts cannot change
        assert view.lost == () and view.received == ("r1", "r2", "r3")
        assert view.best_shared == board.best_shared
        assert view.best_shared is not None and view.best_shared.robot_id == "r2"


def test_delay_boundaries() -> None:
    assert [source_round(k, 0) for k in (1, 2, 5)] == [1, 2, 5]
    assert [source_round(k, 1) for k in (1, 2, 5)] == [None, 1, 4]
    assert [source_round(k, 2) for k in (1, 2, 3, 4)] == [None, None, 1, 2]
    assert [source_round(k, 5) for k in (4, 5, 6)] == [None, None, 1]
    with pytest.raises(ValueError, match="after_round"):
        source_round(0, 0)
    late = BoardDelivery(delay_rounds=2)
    boards = {1: board3(1), 2: board3(2), 3: board3(3)}
    for k in (1, 2):  # k <= d: no board at all
        got, view = received_board(boards, 0, k, late, seed=0, max_ticks=1000)
        assert got is None and view.source_round is None and view.received == ()
    got, view = received_board(boards, 1, 3, late, seed=0, max_ticks=1000)
    assert got is not None and got.round == 1 and view.source_round == 1  # B^(3-2)
    got, _ = received_board(boards, 1, 4, late, seed=0, max_ticks=1000)
    assert got is not None and got.round == 2
    with pytest.raises(ValueError, match="needs B\\^3, which is missing"):
        received_board({1: board3(1)}, 0, 5, late, seed=0, max_ticks=1000)
    with pytest.raises(ValueError, match="reads B\\^1, got B\\^2"):
        deliver(board3(2), 0, 3, late, seed=0, max_ticks=1000)


def test_loss_pattern_from_the_documented_stream() -> None:
    loss = 0.5
    seed, k = 3, 2
    board = board3(k)
    for reader in range(3):
        u = np.random.default_rng([seed, reader, k, 2101]).random(3)
        expect_lost = [f"r{j + 1}" for j in range(3) if j != reader and u[j] < loss]
        got, view = deliver(board, reader, k, BoardDelivery(loss=loss), seed, 1000)
        assert got is not None
        assert list(view.lost) == expect_lost
        assert [e.robot_id for e in got.entries] == [
            f"r{j + 1}" for j in range(3) if f"r{j + 1}" not in expect_lost
        ]
        assert f"r{reader + 1}" in view.received  # never its own entry
    assert LOSS_STREAM == 2101 and NOISE_STREAM == 2102  # not the rollout noise tags (1101, 1102)
    # written down: seed 3, round 2, loss 0.5 -> r1 loses nothing; r2 loses r1, r3; r3 loses r1 only
    lost = [deliver(board, i, k, BoardDelivery(loss=loss), seed, 1000)[1].lost for i in range(3)]
    assert lost == [(), ("r1", "r3"), ("r1",)]


def test_loss_pattern_hand_enumerated_seed() -> None:
    """One concrete case written out: seed 0, reader slot 2 (r3), round 1, loss 0.6."""
    u = np.random.default_rng([0, 2, 1, 2101]).random(3)
    lost = {j for j in (0, 1) if u[j] < 0.6}
    board = build_board(
        1,
        [
            entry("r1", 1, True, 40, (1, 40)),
            entry("r2", 1, True, 30, (1, 30)),
            entry("r3", 1, True, 70, (1, 70)),
        ],
    )
    got, view = deliver(board, 2, 1, BoardDelivery(loss=0.6), 0, 1000)
    assert got is not None
    # the stream's values, written down: u = [0.31227774, 0.43924909, 0.48983432] -> r1 and r2 lost
    assert np.allclose(u, [0.31227774, 0.43924909, 0.48983432])
    assert view.lost == ("r1", "r2") and view.received == ("r3",)
    assert set(view.lost) == {f"r{j + 1}" for j in lost}
    # best shared recomputed from what arrived: r2 (30) if r2 arrived, else r1 (40) if r1, else own r3 (70)
    want = "r2" if 1 not in lost else ("r1" if 0 not in lost else "r3")
    assert got.best_shared is not None and got.best_shared.robot_id == want
    assert view.best_shared == got.best_shared


def test_loss_everything_but_own_entry_with_loss_near_one() -> None:
    board = board3()
    got, view = deliver(board, 1, 2, BoardDelivery(loss=0.999999), 11, 1000)
    u = np.random.default_rng([11, 1, 2, 2101]).random(3)
    assert all(u[j] < 0.999999 for j in (0, 2))  # the draws are all below: everything else is lost
    assert got is not None and [e.robot_id for e in got.entries] == ["r2"]
    assert view.lost == ("r1", "r3")
    # only r2's own best (35, round 1) is known: it becomes the best shared policy
    assert got.best_shared is not None and (got.best_shared.robot_id, got.best_shared.finish_tick) == (
        "r2",
        35,
    )


def test_tick_noise_rounded_and_clamped_successful_entries_only() -> None:
    sd, seed, k, reader = 25.0, 5, 2, 1  # r2 reads; its own entry is exact
    board = board3(k)
    z = np.random.default_rng([seed, reader, k, 2102]).standard_normal((3, 2))

    def noisy(t: int, n: float, tmax: int = 1000) -> int:
        return min(max(round(t + sd * n), 1), tmax)

    got, view = deliver(board, reader, k, BoardDelivery(tick_noise=sd), seed, 1000)
    assert got is not None
    r1, r2, r3 = got.entries
    assert r1.finish_tick == noisy(40, z[0, 0])
    assert r1.best is not None and r1.best.finish_tick == r1.finish_tick  # best of this round: same fact
    assert r2.finish_tick == 1000 and r2.best is not None and r2.best.finish_tick == 35  # own: exact
    assert r3.finish_tick == noisy(60, z[2, 0])
    assert r3.best is not None and r3.best.finish_tick == noisy(50, z[2, 1])  # best of an earlier round
    assert view.finish_ticks == {"r1": (40, r1.finish_tick), "r3": (60, r3.finish_tick)}
    assert view.best_ticks["r3"] == (50, r3.best.finish_tick)
    candidates = [(r1.best.finish_tick, 0), (35, 1), (r3.best.finish_tick, 2)]
    assert got.best_shared is not None
    assert got.best_shared.robot_id == f"r{min(candidates)[1] + 1}"
    # the other robot's timed-out entry keeps its tick (T_max), noise or not
    got0, _ = deliver(board, 0, k, BoardDelivery(tick_noise=sd), seed, 1000)
    assert got0 is not None and got0.entries[1].finish_tick == 1000


def test_tick_noise_clamps_to_one_and_t_max() -> None:
    huge = 1e6  # every draw with |z| > 1e-5 leaves [1, T_max]: clamped to whichever end
    board = build_board(1, [entry("r1", 1, True, 5, (1, 5)), entry("r2", 1, True, 95, (1, 95))])
    z = np.random.default_rng([9, 0, 1, 2102]).standard_normal((2, 2))
    got, _ = deliver(board, 0, 1, BoardDelivery(tick_noise=huge), 9, 100)
    assert got is not None
    assert got.entries[1].finish_tick == (100 if z[1, 0] > 0 else 1)
    assert got.entries[0].finish_tick == 5  # own entry exact


def test_rounding_is_python_round_half_to_even() -> None:
    from shared.robot import board as board_mod

    assert board_mod._noisy(10, 0.5, 100) == 10 and board_mod._noisy(11, 0.5, 100) == 12
    assert board_mod._noisy(3, -10.0, 100) == 1 and board_mod._noisy(99, 7.4, 100) == 100


def test_best_shared_recomputed_from_a_lossy_noisy_view() -> None:
    """Lossy and noisy together: the best shared is the rule applied to the received bests."""
    board = board3(3)
    delivery = BoardDelivery(loss=0.4, tick_noise=30.0)
    for seed in range(6):
        for reader in range(3):
            got, view = deliver(board, reader, 3, delivery, seed, 1000)
            assert got is not None
            u = np.random.default_rng([seed, reader, 3, 2101]).random(3)
            z = np.random.default_rng([seed, reader, 3, 2102]).standard_normal((3, 2))
            bests = []
            for j, (rnd, tick, true_best_round, true_best) in enumerate(
                [(3, 40, 3, 40), (3, None, 1, 35), (3, 60, 1, 50)]
            ):
                if j != reader and u[j] < 0.4:
                    continue
                if j == reader:
                    b = true_best
                elif true_best_round == rnd and tick is not None:
                    b = min(max(round(tick + 30.0 * z[j, 0]), 1), 1000)
                else:
                    b = min(max(round(true_best + 30.0 * z[j, 1]), 1), 1000)
                bests.append((b, j))
            want = min(bests)  # lowest tick, ties to the lowest slot
            assert got.best_shared is not None
            assert (got.best_shared.finish_tick, got.best_shared.robot_id) == (want[0], f"r{want[1] + 1}")
            assert got.best_shared.policy.step_size == float([40, 35, 50][want[1]])  # policy untouched
            assert view.best_shared == got.best_shared
            assert best_shared_policy([e.best for e in got.entries]) == got.best_shared


def test_streams_are_per_reader_and_round() -> None:
    board = board3(2)
    d = BoardDelivery(loss=0.5, tick_noise=10.0)
    a, _ = deliver(board, 0, 2, d, 1, 1000)
    b, _ = deliver(board, 0, 2, d, 1, 1000)
    assert a == b  # stateless: the same inputs give the same view (a restarted robot recomputes it)
    views = {deliver(board, 0, 2, d, s, 1000)[1].finish_ticks.get("r3") for s in range(8)}
    assert len(views) > 1


def test_board_view_rows_cover_every_robot_and_non_final_round() -> None:
    boards = {1: board3(1), 2: board3(2)}
    rows = board_view_rows(
        "run", boards, 3, 3, BoardDelivery(delay_rounds=1, loss=0.3), 0, 1000, ["r1", "r2", "r3"]
    )
    assert [(r["after_round"], r["robot_id"]) for r in rows] == [
        (1, "r1"), (1, "r2"), (1, "r3"), (2, "r1"), (2, "r2"), (2, "r3"),
    ]  # fmt: skip
    assert rows[0]["source_round"] is None and rows[0]["received"] == [] and rows[0]["best_shared"] is None
    assert all(r["source_round"] == 1 for r in rows[3:])
    assert all(r["run_id"] == "run" for r in rows)


def test_lossy_preset() -> None:
    cfg = resolve_config("C4-lossy-board", {}, [], where="test")
    assert cfg.board_delivery == BoardDelivery(loss=0.3, delay_rounds=1, tick_noise=25.0)
    assert not cfg.board_delivery.perfect
    plain = resolve_config("C4", {}, [], where="test")
    assert plain.board_delivery.perfect
    assert cfg.model_dump(exclude={"board_delivery", "config"}) == plain.model_dump(
        exclude={"board_delivery", "config"}
    )


def test_the_oracle_rederives_board_views_and_can_fail(tmp_path: Path) -> None:
    """An in-process C4-lossy-board run: the oracle's own re-derivation agrees line for line, and
    a received tick changed by one in board_views.jsonl is a problem it names."""
    import json

    from services.run_dir import write_run
    from shared.experiment import run_experiment
    from shared.llm.writers import StubPolicyWriter
    from tests.oracle import check_run

    cfg = resolve_config("C4-lossy-board", {}, [("rounds", 4), ("max_ticks", 300), ("seed", 1)], where="test")
    write_run(tmp_path, run_experiment(cfg, StubPolicyWriter(cfg.seed), "view"))
    verdict = check_run(tmp_path)
    assert not verdict.problems, verdict.text()
    assert verdict.checked["board views"] == 9
    lines = (tmp_path / "board_views.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    n, row = next((n, r) for n, r in enumerate(rows) if r["finish_ticks"])
    rid = next(iter(row["finish_ticks"]))
    row["finish_ticks"][rid][1] += 1
    lines[n] = json.dumps(row, separators=(",", ":"))
    (tmp_path / "board_views.jsonl").write_text("\n".join(lines) + "\n")
    problems = check_run(tmp_path).problems
    assert len(problems) == 1 and problems[0].startswith(f"board_views.jsonl line {n + 1}:")
    (tmp_path / "board_views.jsonl").unlink()
    assert any("cannot read" in p for p in check_run(tmp_path).problems)


def test_perfect_board_runs_write_no_board_views(tmp_path: Path) -> None:
    from services.run_dir import write_run
    from shared.experiment import run_experiment
    from shared.llm.writers import StubPolicyWriter
    from tests.oracle import check_run

    cfg = resolve_config("C4", {}, [("rounds", 3), ("max_ticks", 200)], where="test")
    write_run(tmp_path, run_experiment(cfg, StubPolicyWriter(cfg.seed), "plain"))
    assert not (tmp_path / "board_views.jsonl").exists()
    (tmp_path / "board_views.jsonl").write_text("{}\n")
    assert any("written for a perfect board" in p for p in check_run(tmp_path).problems)
