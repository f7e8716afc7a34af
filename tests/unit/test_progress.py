"""The live progress of `crossllm run` (issue #10, item 5): state, texts and the three modes."""

from __future__ import annotations

import io

from contracts import messages as m
from crossllm.progress import (
    Outcome,
    ProgressDisplay,
    RunProgress,
    choose_mode,
    feed,
    format_duration,
)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _progress(rounds: int = 4) -> tuple[RunProgress, Clock]:
    clock = Clock()
    return RunProgress("C4", rounds, ["r1", "r2", "r3"], clock=clock), clock


def test_modes_quiet_wins_a_terminal_gets_the_bar_anything_else_lines() -> None:
    assert choose_mode(True, Tty()) == "quiet"
    assert choose_mode(False, Tty()) == "bar"
    assert choose_mode(False, io.StringIO()) == "lines"


def test_durations() -> None:
    assert [format_duration(s) for s in (None, -1.0, 0.4, 42.0, 187.0, 3720.0)] == [
        "?", "?", "0 s", "42 s", "3m07s", "1h02m",
    ]  # fmt: skip


def test_a_boundary_counts_its_pending_calls_down() -> None:
    p, _ = _progress()
    assert p.on_status("running", 0)
    assert p.on_boundary(1)
    assert p.status_text() == "boundary 1: 3 of 3 LLM calls pending"
    assert not p.on_boundary(1), "the world repeats a boundary while it waits: nothing changes"
    assert p.on_policy_ready("r2", 1)
    assert not p.on_policy_ready("r2", 1), "a repeated PolicyReady"
    assert not p.on_policy_ready("r1", 2), "another boundary's"
    assert not p.on_policy_ready("r9", 1), "not in the roster"
    assert p.status_text() == "boundary 1: 2 of 3 LLM calls pending"
    p.on_policy_ready("r1", 1)
    assert p.status_text() == "boundary 1: 1 of 3 LLM call pending"
    p.on_policy_ready("r3", 1)
    p.on_status("running", 1)
    assert p.status_text() == "round 1/4"


def test_eta_after_one_round_counts_from_the_first_event_not_the_launch() -> None:
    p, clock = _progress(rounds=4)
    assert p.eta_s() is None
    clock.now = 160.0  # 60 s of start-up (services, a local model) before anything is heard
    p.on_boundary(1)
    clock.now = 190.0  # round 1 (its initialisation included) took 30 s from there
    assert p.on_round_end(1, [Outcome("r1", True, 41), Outcome("r2", False, 1000), Outcome("r3", True, 7)])
    assert p.eta_s() == 90.0  # 3 rounds left at 30 s each (the launch-time pace would say 270)
    clock.now = 200.0
    assert p.eta_s() == 80.0  # 10 s into round 2 already


def test_in_process_the_first_round_counts_from_the_start() -> None:
    """The in-process runner reports "running" only with a round's end: the first round is timed
    from the display's start, not from that report (which would make it 0 s long)."""
    p, clock = _progress(rounds=3)
    display = ProgressDisplay(p, "quiet", io.StringIO())
    clock.now = 125.0
    display.on_round(1, [])
    assert p.eta_s() == 50.0  # 25 s from the start at 100, 2 rounds left
    clock.now = 135.0
    display.on_round(2, [])
    assert p.eta_s() == 10.0  # round 2 measured: 10 s


def test_eta_is_the_moving_median_of_the_measured_rounds() -> None:
    p, clock = _progress(rounds=10)
    for k, t in enumerate((110.0, 130.0, 140.0, 190.0), start=1):  # rounds 2-4: 20, 10, 50 s
        clock.now = t
        assert p.on_round_end(k, [])
    assert p.round_times == [20.0, 10.0, 50.0]
    assert p.eta_s() == 6 * 20.0  # median(20, 10, 50) = 20, 6 rounds left
    assert not p.on_round_end(4, []), "a re-sent RoundEnd"
    for k, t in enumerate((200.0, 210.0, 220.0, 230.0), start=5):  # four 10 s rounds
        clock.now = t
        p.on_round_end(k, [])
    # the last 5 measured: 10 50 10 10 10 -> 10; 2 rounds left
    assert p.eta_s() == 20.0


def test_eta_splits_rounds_into_ticks_and_measured_boundaries() -> None:
    """A distributed run hears every PolicyReady: round 2's 40 s were a 30 s boundary (LLM calls)
    and 10 s of ticks; with 2 rounds left, 2 x (10 + 30) s, then the boundary already over in the
    current round is not counted again."""
    p, clock = _progress(rounds=4)
    clock.now = 100.0
    p.on_round_end(1, [])  # opens boundary 2
    clock.now = 130.0
    for rid in ("r1", "r2", "r3"):
        p.on_policy_ready(rid, 2)  # boundary 2 took 30 s
    assert p.boundary_times == [30.0]
    clock.now = 140.0
    p.on_round_end(2, [])  # 40 s: 30 s boundary + 10 s ticks
    assert (p.round_times, p.tick_times) == ([40.0], [10.0])
    assert p.eta_s() == 2 * 10.0 + 2 * 30.0
    clock.now = 150.0
    for rid in ("r1", "r2", "r3"):
        p.on_policy_ready(rid, 3)  # this time 10 s: boundary median(30, 10) = 20
    assert p.eta_s() == 2 * 10.0 + 1 * 20.0  # round 3's boundary is over and took no tick time yet


def test_a_resumed_run_counts_its_pace_from_the_first_round_it_saw() -> None:
    p, clock = _progress(rounds=10)
    clock.now = 110.0
    p.on_round_end(7, [])  # resumed after round 6: one round watched in 10 s
    assert p.eta_s() == 30.0


def test_a_round_end_opens_the_next_refinement_boundary() -> None:
    """After round k every robot writes its policy of round k + 1 (the world sends BoundaryStart
    only for round 1): the round end opens boundary k + 1; after the last round none opens."""
    p, _ = _progress(rounds=2)
    p.on_boundary(1)
    for rid in ("r1", "r2", "r3"):
        p.on_policy_ready(rid, 1)
    p.on_status("running", 1)
    p.on_policy_ready("r3", 2)  # heard before the round end that opens its boundary
    assert p.on_round_end(1, [])
    assert (p.boundary_round, p.pending) == (2, {"r1", "r2"})
    assert p.status_text() == "boundary 2: 2 of 3 LLM calls pending"
    assert not p.on_boundary(2), "a repeat of a boundary already open"
    p.on_policy_ready("r1", 2)
    p.on_policy_ready("r2", 2)
    assert p.pending == set() and p.status_text() == "round 1/2"
    p.on_status("running", 2)
    # a (repeated) BoundaryStart of round 2 heard before round 1's end: the round end keeps it
    p3, _ = _progress(rounds=3)
    p3.on_boundary(1)
    for rid in ("r1", "r2", "r3"):
        p3.on_policy_ready(rid, 1)
    assert p3.on_boundary(2)
    p3.on_policy_ready("r1", 2)
    assert p3.on_round_end(1, [])
    assert (p3.boundary_round, p3.pending) == (2, {"r2", "r3"})
    assert p.on_round_end(2, [])
    assert p.boundary_round is None and p.pending == set()
    assert not p.on_boundary(2), "a boundary of a round already done"


def test_lines_mode_prints_one_line_per_round_with_elapsed_and_eta() -> None:
    p, clock = _progress(rounds=3)
    out = io.StringIO()
    display = ProgressDisplay(p, "lines", out)
    feed(p, display, m.RunStatus(phase="running", round=1))
    feed(p, display, m.BoundaryStart(policy_round=2, stage="refine"))
    clock.now = 112.0
    outcomes = [
        m.OutcomeMsg(robot_id="r1", success=True, finish_tick=41, final_x=0, final_y=0, final_heading=0,
                     final_distance=0),
        m.OutcomeMsg(robot_id="r2", success=False, finish_tick=1000, final_x=1, final_y=1, final_heading=0,
                     final_distance=2),
    ]  # fmt: skip
    feed(p, display, m.RoundEnd(round=1, outcomes=outcomes))
    feed(p, display, m.RoundEnd(round=1, outcomes=outcomes))  # re-sent: no second line
    display.close()
    assert out.getvalue() == "  C4 round   1/3: r1 ok   41  r2 TO 1000  [12 s elapsed, ETA 24 s]\n"


def test_quiet_prints_nothing_and_the_bar_shows_the_phase() -> None:
    p, _ = _progress()
    quiet = io.StringIO()
    d = ProgressDisplay(p, "quiet", quiet)
    feed(p, d, m.BoundaryStart(policy_round=1))
    d.on_round(1, [])
    d.close()
    assert quiet.getvalue() == ""

    p, _ = _progress()
    tty = Tty()
    bar = ProgressDisplay(p, "bar", tty)
    feed(p, bar, m.BoundaryStart(policy_round=1))
    screen = tty.getvalue()
    assert "C4" in screen and "0/4 rounds" in screen and "boundary 1: 3 of 3 LLM calls pending" in screen
    bar.write("crossllm: a note")
    bar.on_round(1, [])
    bar.close()
    screen = tty.getvalue()
    assert "crossllm: a note\n" in screen and "1/4 rounds" in screen
