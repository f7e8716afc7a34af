"""bench/boundaries.py cuts each round boundary out of a world log: hand-written logs, hand-computed ms."""

from __future__ import annotations

from bench.boundaries import cut, goal_ms

LOG = """\
2026-12-25 05:49:14,900 crossllm.world INFO round 1 starts
2026-12-25 05:49:15,018 crossllm.world INFO round 1 rollout done after 100 ticks
2026-12-25 05:49:15,057 crossllm.world INFO round 1 committed, board 1 published
2026-12-25 05:49:15,078 crossllm.world INFO boundary 1 -> 2 took 59.8 ms
2026-12-25 05:49:15,078 crossllm.world INFO round 2 starts
2026-12-25 05:49:15,313 crossllm.world INFO round 2 rollout done after 216 ticks
2026-12-25 05:49:15,360 crossllm.world INFO round 2 committed, board 2 published
2026-12-25 05:49:15,400 crossllm.world INFO world of run C4-s0 finished: done
"""


def test_each_boundary_is_its_commit_then_its_policies_and_the_last_ends_at_the_finish() -> None:
    got = cut(LOG)
    # round 1: 15.018 -> 15.057 committed (39 ms) -> 15.078 round 2 starts (21 ms)
    # round 2: 15.313 -> 15.360 committed (47 ms) -> 15.400 the world finished (40 ms)
    assert [round(v, 3) for v in got["commit"]] == [39.0, 47.0]
    assert [round(v, 3) for v in got["policies"]] == [21.0, 40.0]
    assert [round(v, 3) for v in got["boundary"]] == [60.0, 87.0]


def test_a_round_not_committed_or_a_log_cut_short_gives_no_boundary() -> None:
    short = "\n".join(LOG.splitlines()[:2] + LOG.splitlines()[4:6])  # round 1 never committed
    assert cut(short) == {"commit": [], "policies": [], "boundary": []}
    unfinished = "\n".join(LOG.splitlines()[:-1])  # round 2 committed, no finish line yet
    assert [round(v, 3) for v in cut(unfinished)["boundary"]] == [60.0]


def test_the_goals_of_issue_22() -> None:
    assert goal_ms(3) == 15.0
    assert goal_ms(24) == 50.0 + 5.0 * 24 == 170.0
    assert goal_ms(48) == 290.0
