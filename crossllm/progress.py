"""Progress of a long run, as `crossllm run` shows it (issue #10, item 5).

`RunProgress` is the state, fed by events (the world's status, boundary starts, each robot's
PolicyReady, round ends) and read by a display:

- on a terminal a live tqdm bar per configuration: rounds done of K, the phase ("round 3/30",
  "boundary 4: 2 LLM calls pending"), elapsed and ETA (`eta_s`: from measured round and
  boundary times, see there);
- elsewhere (a log file, CI) one plain line per round, with elapsed and ETA;
- nothing with `--quiet`.

A distributed run feeds it from Zenoh (`RunFollower`, a thread with its own asyncio loop and
session, subscribed to the run's world/status, world/boundary, world/round_end and robot/*/policy);
an in-process run from `run_experiment`'s per-round callback. The display never decides anything
about the run: a follower that cannot connect leaves the bar at its last state, and the launcher
carries on.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import IO, Any, Literal

from contracts import keys
from contracts import messages as m

log = logging.getLogger("crossllm.progress")

ETA_WINDOW = 5
"""The ETA's moving median: over the last this many measured rounds (and boundaries)."""


def moving_median(values: Sequence[float], window: int = ETA_WINDOW) -> float | None:
    """The median of the last `window` values; None without any."""
    return statistics.median(values[-window:]) if values else None


Mode = Literal["bar", "lines", "quiet"]


def choose_mode(quiet: bool, stream: IO[str] | None = None) -> Mode:
    """quiet wins; a terminal gets the bar; anything else one line per round."""
    if quiet:
        return "quiet"
    stream = stream if stream is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    return "bar" if callable(isatty) and isatty() else "lines"


def format_duration(seconds: float | None) -> str:
    """`42 s`, `3m07s`, `1h02m`; `?` while unknown."""
    if seconds is None or seconds != seconds or seconds < 0:
        return "?"
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


@dataclass
class Outcome:
    robot_id: str
    success: bool
    finish_tick: int


@dataclass
class RunProgress:
    """One configuration's progress: K rounds of N robots."""

    name: str
    rounds: int
    robots: Sequence[str]
    clock: Callable[[], float] = time.monotonic
    phase: str = "starting"
    round: int = 0
    rounds_done: int = 0
    boundary_round: int | None = None
    pending: set[str] = field(default_factory=set)
    early: set[tuple[str, int]] = field(default_factory=set)
    """PolicyReady heard before its boundary opened here (messages of two publishers may cross)."""
    started: float | None = None
    last_outcomes: list[Outcome] = field(default_factory=list)
    counted_from: int | None = None
    """The round before the first round end seen (0 in a fresh run, k - 1 when resumed at k): the
    ETA's pace counts only the rounds this process watched."""
    first_event: float | None = None
    """When the run was first heard doing something (a boundary or a running status): the
    first round's time is counted from there, not from the launch (services and model start-up)."""
    last_end: float | None = None
    round_times: list[float] = field(default_factory=list)
    """Measured durations of the rounds watched from one round end to the next (boundary included)."""
    tick_times: list[float] = field(default_factory=list)
    """The same rounds without their measured boundary: the time the world spent ticking."""
    boundary_times: list[float] = field(default_factory=list)
    """Measured durations of the refinement boundaries: opened until the last robot's PolicyReady."""
    boundary_opened: float | None = None
    boundary_in_round: float = 0.0
    """Boundary time measured since the last round end (subtracted from that round's tick time)."""

    def __post_init__(self) -> None:
        self.started = self.clock()

    def _heard(self) -> None:
        if self.first_event is None:
            self.first_event = self.clock()

    # -- events ---------------------------------------------------------------------------
    def on_status(self, phase: str, round_index: int, heard: bool = True) -> bool:
        """The world's status; `heard` False when it is not news of the run starting (the
        in-process runner reports "running" only with each round's end)."""
        if phase == "running" and heard:
            self._heard()
        changed = (phase, round_index) != (self.phase, self.round)
        self.phase = phase
        self.round = max(self.round, round_index)
        return changed

    def on_boundary(self, policy_round: int) -> bool:
        """The world's BoundaryStart: round 1's initialisation (and a repeat while the world waits,
        which changes nothing). Refinement boundaries open at the round end before them."""
        if self.boundary_round == policy_round or policy_round <= self.rounds_done:
            return False
        self._heard()
        self._open(policy_round)
        return True

    def _open(self, policy_round: int) -> None:
        self.boundary_round = policy_round
        self.pending = {r for r in self.robots if (r, policy_round) not in self.early}
        self.early = {(r, k) for r, k in self.early if k > policy_round}
        self.boundary_opened = self.clock() if self.pending else None

    def _close_boundary(self) -> None:
        """The last PolicyReady of an open refinement boundary: its time is measured (round 1's
        initialisation is not: it is no refinement, and start-up may be in it)."""
        if self.boundary_opened is not None and self.boundary_round is not None and self.boundary_round > 1:
            took = self.clock() - self.boundary_opened
            self.boundary_times.append(took)
            self.boundary_in_round += took
        self.boundary_opened = None

    def on_policy_ready(self, robot_id: str, round_index: int) -> bool:
        if round_index == self.boundary_round and robot_id in self.pending:
            self.pending.discard(robot_id)
            if not self.pending:
                self._close_boundary()
            return True
        if round_index > (self.boundary_round or self.rounds_done) and robot_id in self.robots:
            self.early.add((robot_id, round_index))
        return False

    def on_round_end(self, round_index: int, outcomes: Sequence[Outcome]) -> bool:
        """True the first time round `round_index` is reported (a re-sent RoundEnd is ignored)."""
        if round_index <= self.rounds_done:
            return False
        now = self.clock()
        if self.counted_from is None:
            self.counted_from = round_index - 1
        elif self.last_end is not None and round_index == self.rounds_done + 1:
            self.round_times.append(now - self.last_end)
            self.tick_times.append(max(0.0, now - self.last_end - self.boundary_in_round))
        self.last_end = now
        self.boundary_in_round = 0.0
        self.rounds_done = round_index
        self.round = max(self.round, round_index)
        self.last_outcomes = list(outcomes)
        if self.boundary_round is not None and self.boundary_round <= round_index:
            self.boundary_round, self.pending = None, set()
        # every robot now writes its policy of the next round (unless a repeated BoundaryStart of
        # that round, heard first, already opened it: its PolicyReadies are counted there)
        if round_index < self.rounds and self.boundary_round != round_index + 1:
            self._open(round_index + 1)
        return True

    # -- reading --------------------------------------------------------------------------
    def elapsed_s(self) -> float:
        return self.clock() - (self.started if self.started is not None else self.clock())

    def eta_s(self) -> float | None:
        """Remaining time from measured times (None before the first round end).

        With two or more round ends watched: each remaining round costs the moving median of the
        measured round times; when refinement boundaries were measured (a distributed run hears
        each robot's PolicyReady), a round is split into its tick time (round time minus its
        boundary) and its boundary (the LLM calls), each with its own moving median, and a
        boundary already over in the current round is not counted again. The time already spent
        in the current round is taken off (never below 0). After the first round end only: that
        round's time, counted from the first event heard (a boundary or the running status), so
        the services' and a local model's start-up are not taken for the pace of every round.
        """
        remaining = self.rounds - self.rounds_done
        if self.rounds_done - (self.counted_from or 0) <= 0:
            return None
        if remaining <= 0:
            return 0.0
        now = self.clock()
        if not self.round_times:
            origin = self.first_event if self.first_event is not None else self.started
            first = (self.last_end or now) - (origin if origin is not None else now)
            return max(0.0, first * remaining - (now - (self.last_end or now)))
        per_round = moving_median(self.round_times) or 0.0
        boundaries = remaining
        per_boundary = moving_median(self.boundary_times)
        if per_boundary is not None:
            per_tick = moving_median(self.tick_times) or 0.0
            if self.boundary_round == self.rounds_done + 1 and not self.pending:
                boundaries -= 1  # this round's boundary is over
            total = per_tick * remaining + per_boundary * boundaries
            into = now - (self.last_end or now) - self.boundary_in_round
        else:
            total = per_round * remaining
            into = now - (self.last_end or now)
        return max(0.0, total - max(0.0, into))

    def status_text(self) -> str:
        """What the run is doing now: `boundary 4: 2 of 3 LLM calls pending`, `round 3/30`."""
        if self.phase in ("done", "failed", "stopped"):
            return self.phase
        if self.boundary_round is not None and self.pending:
            n = len(self.pending)
            return (
                f"boundary {self.boundary_round}: {n} of {len(self.robots)} LLM "
                f"call{'s' if n != 1 else ''} pending"
            )
        if self.phase == "running" and self.round:
            return f"round {self.round}/{self.rounds}"
        return self.phase

    def round_line(self) -> str:
        """The plain line after round `rounds_done` ended."""
        parts = [f"{o.robot_id} {'ok' if o.success else 'TO'} {o.finish_tick:>4}" for o in self.last_outcomes]
        return (
            f"  {self.name} round {self.rounds_done:>3}/{self.rounds}: {'  '.join(parts)}"
            f"  [{format_duration(self.elapsed_s())} elapsed, ETA {format_duration(self.eta_s())}]"
        )


def _terminal_columns(stream: IO[str]) -> int:
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        return 0


class ProgressDisplay:
    """Shows a RunProgress: a tqdm bar (mode `bar`), plain round lines (`lines`) or nothing.
    Thread-safe: the follower's thread and the main thread may both call it."""

    def __init__(self, progress: RunProgress, mode: Mode, stream: IO[str] | None = None) -> None:
        self.progress = progress
        self.mode = mode
        self.stream = stream if stream is not None else sys.stderr
        self._lock = threading.Lock()
        self._bar: Any = None
        if mode == "bar":
            from tqdm import tqdm

            sized = _terminal_columns(self.stream) > 0  # a terminal of no size (a bare pty): 100 columns
            self._bar = tqdm(
                total=progress.rounds, desc=progress.name, unit="round", file=self.stream,
                dynamic_ncols=sized, ncols=None if sized else 100, leave=True,
                bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} rounds "
                "[{elapsed}{postfix}]",
            )  # fmt: skip
            self._bar.set_postfix_str(self._postfix(), refresh=True)

    def _postfix(self) -> str:
        """`ETA 3m44s, boundary 11: 2 of 3 LLM calls pending`: the ETA at the pace of the rounds
        watched (tqdm's own would count a resumed run's earlier rounds as done in no time)."""
        return f"ETA {format_duration(self.progress.eta_s())}, {self.progress.status_text()}"

    def changed(self, round_ended: bool = False) -> None:
        """Redraw after an event (`round_ended`: a new round finished)."""
        with self._lock:
            if self.mode == "bar" and self._bar is not None:
                self._bar.n = self.progress.rounds_done
                self._bar.set_postfix_str(self._postfix(), refresh=True)
            elif self.mode == "lines" and round_ended:
                print(self.progress.round_line(), file=self.stream, flush=True)

    def write(self, line: str) -> None:
        """A message line (the launcher's notes) that does not tear the bar."""
        with self._lock:
            if self._bar is not None:
                self._bar.write(line, file=self.stream)
            else:
                print(line, file=self.stream, flush=True)

    def close(self) -> None:
        with self._lock:
            if self._bar is not None:
                self._bar.n = self.progress.rounds_done
                self._bar.set_postfix_str(self._postfix(), refresh=False)
                self._bar.close()
                self._bar = None

    # the in-process runner's per-round callback: run_experiment(..., progress=display.on_round)
    def on_round(self, k: int, summaries: Sequence[Any]) -> None:
        outcomes = [Outcome(s.robot_id, bool(s.success), int(s.finish_tick)) for s in summaries]
        with self._lock:
            self.progress.on_status("running", k, heard=False)  # at the round's end: no start time
            ended = self.progress.on_round_end(k, outcomes)
            # in one process nothing reports a boundary's calls: show none pending
            self.progress.boundary_round, self.progress.pending = None, set()
        self.changed(round_ended=ended)


def feed(progress: RunProgress, display: ProgressDisplay, msg: m.Message) -> None:
    """Apply one of the run's messages (of any kind: others are ignored) and redraw."""
    ended = False
    if isinstance(msg, m.RunStatus):
        changed = progress.on_status(msg.phase, msg.round)
    elif isinstance(msg, m.BoundaryStart):
        changed = progress.on_boundary(msg.policy_round)
    elif isinstance(msg, m.PolicyReady):
        changed = progress.on_policy_ready(msg.robot_id, msg.round)
    elif isinstance(msg, m.RoundEnd):
        outcomes = [Outcome(o.robot_id, o.success, o.finish_tick) for o in msg.outcomes]
        changed = ended = progress.on_round_end(msg.round, outcomes)
    else:
        return
    if changed:
        display.changed(round_ended=ended)


def follow_patterns(run_id: str) -> tuple[str, ...]:
    return (
        keys.world_status(run_id),
        keys.world_boundary(run_id),
        keys.world_round_end(run_id),
        keys.robot_policy_all(run_id),
    )


class RunFollower:
    """Feeds a display from the run's Zenoh traffic, in a thread with its own asyncio loop.

        with RunFollower(endpoint, run_id, progress, display, credentials):
            launcher.run(...)

    Leaving stops the thread (bounded: `stop_timeout_s`) and closes its session. A follower that
    cannot connect within `connect_s` logs why and stops: the run goes on without a live bar."""

    def __init__(
        self, endpoint: str, run_id: str, progress: RunProgress, display: ProgressDisplay,
        credentials: Any = None, connect_s: float = 30.0, stop_timeout_s: float = 10.0,
    ) -> None:  # fmt: skip
        self.endpoint = endpoint
        self.run_id = run_id
        self.progress = progress
        self.display = display
        self.credentials = credentials
        self.connect_s = connect_s
        self.stop_timeout_s = stop_timeout_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name=f"progress-{run_id}", daemon=True)
        self.error: str | None = None

    def __enter__(self) -> RunFollower:
        self._thread.start()
        self._ready.wait(5.0)
        return self

    def __exit__(self, *exc: object) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop already ended
                loop.call_soon_threadsafe(stop.set)
        self._thread.join(self.stop_timeout_s)
        if self._thread.is_alive():
            log.warning(
                "the progress follower of %s did not stop within %.0f s", self.run_id, self.stop_timeout_s
            )

    def _main(self) -> None:
        try:
            asyncio.run(self._follow())
        except Exception as exc:  # the bar is a view: its failure never fails the run
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("live progress of %s stopped: %s", self.run_id, self.error)
        finally:
            self._ready.set()

    async def _follow(self) -> None:
        from services.bus import Dispatch
        from services.bus.zenoh_bus import ZenohBus

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._ready.set()
        connecting = asyncio.ensure_future(
            ZenohBus.connect([self.endpoint], wait_s=self.connect_s, secure=self.credentials, reader=True)
        )
        stopping = asyncio.ensure_future(self._stop.wait())
        await asyncio.wait({connecting, stopping}, return_when=asyncio.FIRST_COMPLETED)
        if not connecting.done():
            connecting.cancel()
            await asyncio.gather(connecting, return_exceptions=True)
            return
        stopping_task = stopping
        bus = connecting.result()
        sub = bus.subscribe(*follow_patterns(self.run_id))

        async def apply(key: str, msg: Any) -> None:
            feed(self.progress, self.display, msg)

        dispatch = (
            Dispatch[None]("progress")
            .on(m.RunStatus, apply)
            .on(m.BoundaryStart, apply)
            .on(m.PolicyReady, apply)
            .on(m.RoundEnd, apply)
        )
        try:
            running = asyncio.ensure_future(dispatch.run(sub))
            await asyncio.wait({running, stopping_task}, return_when=asyncio.FIRST_COMPLETED)
            running.cancel()
            await asyncio.gather(running, return_exceptions=True)
        finally:
            sub.close()
            await bus.close()
