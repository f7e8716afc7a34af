"""Metrics' count of the services still exiting at the end of a run (services/metrics.py Leaving)."""

from __future__ import annotations

from services.bus.core import Presence
from services.metrics import Leaving

ME, WORLD, R1 = "alive/metrics", "alive/world", "alive/robot/r1"


def test_the_snapshot_without_its_own_token_is_who_it_waits_for_and_a_delete_takes_one_off() -> None:
    leaving = Leaving(ME, {ME, WORLD, R1})
    assert leaving.alive == {WORLD, R1}
    leaving.note(Presence(R1, False))
    leaving.note(Presence(R1, False))  # the same DELETE from two sources
    assert leaving.alive == {WORLD}
    leaving.note(Presence(WORLD, False))
    assert leaving.alive == set()


def test_a_put_never_counts_a_late_history_put_of_a_token_gone_nor_one_not_in_the_snapshot() -> None:
    leaving = Leaving(ME, {WORLD})
    leaving.note(Presence(R1, True))  # r1 had exited before the snapshot: its history PUT comes late
    leaving.note(Presence(WORLD, False))
    leaving.note(Presence(WORLD, True))  # the world's history PUT after its DELETE: still gone
    assert leaving.alive == set()
