"""Metrics' count of the services still exiting at the end of a run (services/metrics.py Leaving)."""

from __future__ import annotations

from services.bus.core import Presence
from services.metrics import Leaving

ME, WORLD, R1 = "alive/metrics", "alive/world", "alive/robot/r1"


def test_a_token_seen_gone_stays_gone_when_its_history_put_comes_late() -> None:
    leaving = Leaving(ME)
    leaving.note(Presence(WORLD, True))
    leaving.note(Presence(R1, False))  # r1's DELETE first (from the peer itself) ...
    leaving.note(Presence(R1, True))  # ... then its history PUT (from the router): still gone
    assert leaving.alive == {WORLD}
    leaving.note(Presence(WORLD, False))
    assert leaving.alive == set()


def test_its_own_token_never_counts_and_a_put_then_delete_empties() -> None:
    leaving = Leaving(ME)
    leaving.note(Presence(ME, True))
    assert leaving.alive == set()
    leaving.note(Presence(R1, True))
    leaving.note(Presence(R1, True))  # the same token from two sources
    assert leaving.alive == {R1}
    leaving.note(Presence(R1, False))
    assert leaving.alive == set()
