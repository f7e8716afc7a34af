"""The shared text board B^k (SPEC section 3, paper section III-B).

After every non-final round each robot publishes a summary of its completed round; B^k aggregates
them, every robot reads the same board and loads only its own policy. [decision] The best shared
policy is the one behind the lowest best-so-far successful finish tick over all robots, ties won
by the lowest robot index (roster order).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class BestRecord:
    """A robot's best-so-far successful round: `best-tick` and `best-policy`."""

    robot_id: str
    round: int
    finish_tick: int
    policy: Mapping[str, Any]


@dataclass(frozen=True)
class RoundSummary:
    """One robot's completed round as it goes onto the board."""

    robot_id: str
    model: str
    round: int
    success: bool
    finish_tick: int
    final_x: float
    final_y: float
    final_heading: float
    final_distance: float
    policy: Mapping[str, Any]
    policy_source: str
    mission: str
    rationale: str
    expected_dqn_improvement: str
    cross_llm_summary: str
    current_arm: str | None  # advice z^k that produced this round's policy
    next_arm: str | None  # advice z^{k+1}
    ucb_credit: float | None
    episode_reward: float | None  # DQN round feedback; None without a learner
    epsilon: float | None
    action_counts: Mapping[str, int]
    mean_loss: float | None
    best: BestRecord | None  # this robot's best-so-far after this round

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Board:
    """B^k: every robot's summary of round k plus the best shared policy so far."""

    round: int
    entries: tuple[RoundSummary, ...]
    best_shared: BestRecord | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "round": self.round,
            "entries": [e.as_dict() for e in self.entries],
            "best_shared": asdict(self.best_shared) if self.best_shared else None,
        }


def best_shared_policy(bests: Sequence[BestRecord | None]) -> BestRecord | None:
    """Lowest best-so-far successful finish tick over all robots; ties: the earliest in order."""
    best: BestRecord | None = None
    for record in bests:
        if record is not None and (best is None or record.finish_tick < best.finish_tick):
            best = record
    return best


def build_board(round_index: int, summaries: Sequence[RoundSummary]) -> Board:
    """B^k from all robots' summaries, in roster order (the order given)."""
    ordered = tuple(summaries)
    if any(s.round != round_index for s in ordered):
        rounds = sorted({s.round for s in ordered})
        raise ValueError(f"board for round {round_index} got summaries of rounds {rounds}")
    return Board(round_index, ordered, best_shared_policy([s.best for s in ordered]))
