"""The shared text board B^k (SPEC section 3, paper section III-B).

After every non-final round each robot publishes a summary of its completed round; B^k aggregates
them, every robot reads the same board and loads only its own policy. [decision] The best shared
policy is the one behind the lowest best-so-far successful finish tick over all robots, ties won
by the lowest robot index (roster order).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from contracts import messages as m

if TYPE_CHECKING:
    from shared.config import BoardDelivery


# One robot's completed round as it goes onto the board is contracts' RoundSummaryMsg itself (built
# once by the robot, `RobotAgent.end_round`, then sent, stored and read back as it is); a robot's
# best-so-far successful round (`best-tick`, `best-policy`) is its BestRecordMsg.
_PLAIN_BEST: dict[str, Any] = {"schema_version": True, "policy": {"schema_version"}}
_PLAIN_SUMMARY: dict[str, Any] = {"schema_version": True, "slot": True, "policy": {"schema_version"},
                                  "best": _PLAIN_BEST}  # fmt: skip


def summary_dict(summary: m.RoundSummaryMsg) -> dict[str, Any]:
    """A summary as the prompts show it: every field but the slot and the wire's schema_version."""
    return summary.model_dump(exclude=_PLAIN_SUMMARY)


def best_dict(best: m.BestRecordMsg | None) -> dict[str, Any] | None:
    """A best record as the prompts show it (None stays None)."""
    return None if best is None else best.model_dump(exclude=_PLAIN_BEST)


@dataclass(frozen=True)
class Board:
    """B^k: every robot's summary of round k plus the best shared policy so far."""

    round: int
    entries: tuple[m.RoundSummaryMsg, ...]
    best_shared: m.BestRecordMsg | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "round": self.round,
            "entries": [summary_dict(e) for e in self.entries],
            "best_shared": best_dict(self.best_shared),
        }


def best_shared_policy(bests: Sequence[m.BestRecordMsg | None]) -> m.BestRecordMsg | None:
    """Lowest best-so-far successful finish tick over all robots; ties: the earliest in order."""
    best: m.BestRecordMsg | None = None
    for record in bests:
        if record is not None and (best is None or record.finish_tick < best.finish_tick):
            best = record
    return best


def build_board(round_index: int, summaries: Sequence[m.RoundSummaryMsg]) -> Board:
    """B^k from all robots' summaries, in roster order (the order given)."""
    ordered = tuple(summaries)
    if any(s.round != round_index for s in ordered):
        rounds = sorted({s.round for s in ordered})
        raise ValueError(f"board for round {round_index} got summaries of rounds {rounds}")
    return Board(round_index, ordered, best_shared_policy([s.best for s in ordered]))


# -- communication quality (issue #11): what one robot receives of the board ------------------------
#
# [decision] A pure function of (the true boards, the reading robot's slot, the round k after which
# it reads, the delivery settings, the seed); nothing is stored, so a restarted robot recomputes
# exactly the view it had (from the board service's history). Per reading robot i and round k:
# - delay d: the board read after round k is B^(k-d); none at all while k <= d.
# - loss p: each other robot's entry of B^(k-d) is lost independently; the draws are
#   u = default_rng([seed, i, k, LOSS_STREAM]).random(N), entry j lost iff j != i and u[j] < p.
#   A robot never loses its own entry (it knows its own round).
# - tick noise sd: z = default_rng([seed, i, k, NOISE_STREAM]).standard_normal((N, 2)); a received
#   successful entry j reports round(finish_tick + sd * z[j, 0]) and its best-so-far record reports
#   round(best.finish_tick + sd * z[j, 1]) (Python's round, half to even), both clamped to
#   [1, T_max]; a best record of the entry's own round reports the entry's (noisy) tick, the same
#   fact told once. Timed-out entries keep their tick (T_max); the own entry is exact.
# - the best shared policy is recomputed from the received entries' (noisy) best records, by the
#   same rule (lowest tick, ties to the lowest slot): a lost robot's best is not known to the reader.
# All draws are made whatever p and sd are (and whether an entry is lost), so the pattern of one
# factor does not depend on the other; with BoardDelivery().perfect the true board is returned.

LOSS_STREAM = 2101
NOISE_STREAM = 2102


@dataclass(frozen=True)
class BoardView:
    """What one robot received after round `after_round` (one line of board_views.jsonl)."""

    robot_id: str
    after_round: int
    source_round: int | None  # k - d; None while k <= d (no board yet)
    received: tuple[str, ...]
    lost: tuple[str, ...]
    finish_ticks: Mapping[str, tuple[int, int]]  # received robot -> (true, received) entry tick
    best_ticks: Mapping[str, tuple[int, int]]  # received robot -> (true, received) best-record tick
    best_shared: m.BestRecordMsg | None  # as recomputed from the received view

    def row(self, run_id: str) -> dict[str, Any]:
        best = self.best_shared
        return {
            "run_id": run_id,
            "robot_id": self.robot_id,
            "after_round": self.after_round,
            "source_round": self.source_round,
            "received": list(self.received),
            "lost": list(self.lost),
            "finish_ticks": {rid: list(ticks) for rid, ticks in self.finish_ticks.items()},
            "best_ticks": {rid: list(ticks) for rid, ticks in self.best_ticks.items()},
            "best_shared": None
            if best is None
            else {"robot_id": best.robot_id, "round": best.round, "finish_tick": best.finish_tick},
        }


def source_round(after_round: int, delay_rounds: int) -> int | None:
    """The board a robot reads after round k: B^(k-d), or None while k <= d."""
    if after_round < 1:
        raise ValueError(f"after_round must be >= 1, got {after_round}")
    source = after_round - delay_rounds
    return source if source >= 1 else None


def _noisy(tick: int, noise: float, max_ticks: int) -> int:
    return min(max(round(tick + noise), 1), max_ticks)


def deliver(
    board: Board | None,
    reader: int,
    after_round: int,
    delivery: BoardDelivery,
    seed: int,
    max_ticks: int,
) -> tuple[Board | None, BoardView]:
    """Robot `reader` (roster slot) reading, after round k = `after_round`, the true board
    `board` = B^(k-d) (None while k <= d): its received board and the record of what it saw."""
    expected = source_round(after_round, delivery.delay_rounds)
    if (board.round if board is not None else None) != expected:
        got = "no board" if board is None else f"B^{board.round}"
        raise ValueError(f"robot slot {reader} after round {after_round} reads B^{expected}, got {got}")
    if board is None:
        return None, BoardView("", after_round, None, (), (), {}, {}, None)
    n = len(board.entries)
    if not 0 <= reader < n:
        raise ValueError(f"reader slot {reader} is not on the board of {n} robots")
    reader_id = board.entries[reader].robot_id
    if delivery.perfect:
        view = BoardView(
            reader_id, after_round, board.round, tuple(e.robot_id for e in board.entries), (),
            {e.robot_id: (e.finish_tick, e.finish_tick) for e in board.entries if e.success},
            {e.robot_id: (e.best.finish_tick,) * 2 for e in board.entries if e.best is not None},
            board.best_shared,
        )  # fmt: skip
        return board, view
    u = np.random.default_rng([seed, reader, after_round, LOSS_STREAM]).random(n)
    z = np.random.default_rng([seed, reader, after_round, NOISE_STREAM]).standard_normal((n, 2))
    sd = float(delivery.tick_noise)
    kept: list[m.RoundSummaryMsg] = []
    lost: list[str] = []
    ticks: dict[str, tuple[int, int]] = {}
    best_ticks: dict[str, tuple[int, int]] = {}
    for j, entry in enumerate(board.entries):
        if j != reader and float(u[j]) < delivery.loss:
            lost.append(entry.robot_id)
            continue
        exact = j == reader or sd == 0.0
        tick = entry.finish_tick
        if entry.success:
            tick = entry.finish_tick if exact else _noisy(entry.finish_tick, sd * float(z[j, 0]), max_ticks)
            ticks[entry.robot_id] = (entry.finish_tick, tick)
        best = entry.best
        if best is not None:
            if exact:
                best_tick = best.finish_tick
            elif best.round == entry.round and entry.success:
                best_tick = tick
            else:
                best_tick = _noisy(best.finish_tick, sd * float(z[j, 1]), max_ticks)
            best_ticks[entry.robot_id] = (best.finish_tick, best_tick)
            best = best.model_copy(update={"finish_tick": best_tick})
        kept.append(entry.model_copy(update={"finish_tick": tick, "best": best}))
    received = Board(board.round, tuple(kept), best_shared_policy([e.best for e in kept]))
    view = BoardView(
        reader_id, after_round, board.round, tuple(e.robot_id for e in kept), tuple(lost), ticks, best_ticks,
        received.best_shared,
    )  # fmt: skip
    return received, view


def received_board(
    boards: Mapping[int, Board],
    reader: int,
    after_round: int,
    delivery: BoardDelivery,
    seed: int,
    max_ticks: int,
) -> tuple[Board | None, BoardView]:
    """`deliver` with the true boards by round (only B^(k-d) is looked at)."""
    source = source_round(after_round, delivery.delay_rounds)
    if source is not None and source not in boards:
        raise ValueError(f"robot slot {reader} after round {after_round} needs B^{source}, which is missing")
    return deliver(boards[source] if source is not None else None, reader, after_round, delivery, seed,
                   max_ticks)  # fmt: skip


def board_view_rows(
    run_id: str,
    boards: Mapping[int, Board],
    n_robots: int,
    rounds: int,
    delivery: BoardDelivery,
    seed: int,
    max_ticks: int,
    robot_ids: Sequence[str],
) -> list[dict[str, Any]]:
    """board_views.jsonl: every robot's view after every non-final round, by round then slot."""
    rows = []
    for k in range(1, rounds):
        for i in range(n_robots):
            _, view = received_board(boards, i, k, delivery, seed, max_ticks)
            if not view.robot_id:
                view = replace(view, robot_id=robot_ids[i])
            rows.append(view.row(run_id))
    return rows
