"""The nemesis' edge faults (issue #21): the attacks and accidents at the run's edges, each with
the outcome it must have, against the same short distributed run as every kind.

- `forge:board`: an anonymous Zenoh client (no run key), subscribed to `world/round_end`, publishes
  a forged B^1 on `board/round` the instant round 1's RoundEnd arrives (`FORGERIES` times).
  Expected: exports equal; the forgeries counted `unsigned` in the rejection reports
  (rejections.json, and the same number in the services' exit reports in their logs: metrics takes
  the last reports of the services as they exit, services/metrics.py LATE_REPORTS_S).
- `stop:outside`: an anonymous StopRequest on `world/stop` at the trigger. Expected: no accepting
  reply; the run exits 0, exports equal.
- `launch:twice`: a second `crossllm run` of the same command into the live run's `--out`, then a
  `crossllm run --resume` of it, the live run's launcher held (SIGSTOP, its services carry on) until
  they are done, so that the run is still live when they look. Expected: each exits 2 within
  `REFUSED_S` (or half a start-up, on a busy machine) of what `crossllm run --help` takes just
  before, naming the owner's pid; the first run's exports equal.
- `corrupt:checkpoint`: as round 1 starts, the StopRequest the launcher's Ctrl-C sends (sent from
  here: the launcher's helper is a new interpreter, seconds on a busy machine, which land after this
  short run's end); the run stops at the next commit, exit 3; one robot's newest checkpoint (the
  one a resume restores: `policy-NNNN.ckpt` or `round-NNNN.ckpt`) truncated to half (even fault
  index) or one bit flipped (odd); then `--resume`. Expected: exit 3, then exit 0, exports equal.
- `freeze:robot`: SIGSTOP of one robot for `FREEZE_S`, past the world's 60 s vanish timeout, then
  SIGCONT. Expected: the supervisor kills and restarts it: exit 0, exports equal, services.json
  shows restarts for that robot only.
- `disk:full`: `--out` on a `TMPFS_SIZE` tmpfs (RUN_DIR/out; the launcher's own output stays in
  RUN_DIR/crossllm-run.log); after round k's commit a ballast file fills it. Expected: exit 1 with
  one line naming the folder; the ballast freed, `--resume` exits 0, exports equal. The tmpfs is
  copied into RUN_DIR and unmounted whatever happens.

Each edge fix is another engineer's (issue #21): until it is merged, its kind fails here, which is
how the injection is seen to bite (a forged board, for one, wins today).
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import orjson

from contracts import keys
from contracts import messages as m
from crossllm.launch.stop import ask_world_to_stop, stop_key
from crossllm.testing.nemesis.flood.examples import example
from crossllm.testing.nemesis.observe import ROLLOUT_DONE, ROUND_STARTS, LogTail, service_pids, signal_all
from services.bus import BusError, query_typed
from services.bus.zenoh_bus import ZenohBus

if TYPE_CHECKING:
    from crossllm.testing.nemesis.suite import Fault, RunResult, Workload

EDGE_KINDS = (
    "forge:board",
    "stop:outside",
    "launch:twice",
    "corrupt:checkpoint",
    "freeze:robot",
    "disk:full",
)
COMMITTED = re.compile(r"\bround (\d+) committed\b")
CKPT = re.compile(r"(policy|round)-(\d{4,})\.ckpt")  # as services/robot/recovery.py names them
FORGERIES = 3
REFUSED_S = 1.0  # a second launcher is refused within this of a start-up (`crossllm run --help`)
REFUSED_WALL_S = 20.0  # the bound on the whole second command, interpreter start-up included
FREEZE_S = 75.0  # > the world's vanish timeout (services/world/state.py recover_s = 60 s)
TMPFS_SIZE = "48m"
CONNECT_S = 20.0
EXTRA_S = {"freeze:robot": FREEZE_S + 30.0, "corrupt:checkpoint": 60.0, "disk:full": 60.0,
           "launch:twice": 2 * REFUSED_WALL_S}  # fmt: skip


def forged_board(run_id: str, robot_ids: tuple[str, ...], round_k: int) -> m.BoardMsg:
    """A well-formed B^k no robot wrote: every entry claims success at tick 1 with made-up numbers."""
    entries = []
    for slot, rid in enumerate(robot_ids):
        summary = example(m.RoundSummaryMsg, run_id, rid, round_k)
        assert isinstance(summary, m.RoundSummaryMsg)
        entries.append(summary.model_copy(update={"slot": slot, "success": True, "finish_tick": 1}))
    return m.BoardMsg(round=round_k, entries=entries, best_shared=entries[0].best)


def rejected(out: Path, reason: str) -> int:
    """How many messages the run's services counted rejected for `reason` (rejections.json)."""
    try:
        doc = orjson.loads((out / "rejections.json").read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return 0
    services = doc.get("services", {}) if isinstance(doc, dict) else {}
    return sum(
        int(c.get("count", 0))
        for s in services.values() for c in s.get("counts", []) if c.get("reason") == reason
    )  # fmt: skip


def _ckpt_order(path: Path) -> tuple[int, int]:
    """policy-k (installed before round k) < round-k (its end) < policy-(k+1)."""
    found = CKPT.fullmatch(path.name)
    return (int(found[2]), found[1] == "round") if found else (-1, 0)


EXIT_REPORT = re.compile(r"rejected \d+ message\(s\) in all: (.*)$")


def logged_rejections(out: Path, reason: str) -> int:
    """The same count from each service's last report in its log (`services.runtime` logs its
    totals at exit: "... rejected N message(s) in all: board/round unsigned x3, ...")."""
    total = 0
    for log in (out / "logs").glob("*.log"):
        with contextlib.suppress(OSError):
            found = [EXIT_REPORT.search(line) for line in log.read_text(errors="replace").splitlines()]
            last = [f for f in found if f is not None][-1:]
            for item in last[0][1].split(", ") if last else []:
                words = item.rsplit(" ", 2)
                if len(words) == 3 and words[1] == reason and words[2].startswith("x"):
                    total += int(words[2][1:])
    return total


def corrupt_newest(out: Path, run_id: str, robot_id: str, truncate: bool) -> str:
    """Truncate to half, or flip one bit in the middle of, the robot's newest checkpoint, the one
    a resume restores (`policy-NNNN.ckpt` or `round-NNNN.ckpt`; the largest file inside it, when a
    checkpoint is a directory); what was done."""
    folder = out / "checkpoints" / run_id / robot_id
    found = [p for p in folder.glob("*.ckpt") if CKPT.fullmatch(p.name)]
    newest = max(found, key=_ckpt_order, default=None)
    if newest is None:
        raise FileNotFoundError(f"no policy-/round-NNNN.ckpt in {folder}")
    target = newest
    if newest.is_dir():
        target = max((p for p in newest.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(target.read_bytes())
    if truncate:
        target.write_bytes(bytes(data[: len(data) // 2]))
        return f"{target.relative_to(out)} truncated to {len(data) // 2} of {len(data)} bytes"
    data[len(data) // 2] ^= 0x01
    target.write_bytes(bytes(data))
    return f"{target.relative_to(out)}: one bit flipped at byte {len(data) // 2}"


def fill(path: Path, limit_bytes: int = 1 << 30) -> int:
    """Write zeros to `path` until the file system is full (or `limit_bytes`); the bytes written."""
    written = 0
    block = b"\0" * (1 << 20)
    with path.open("wb") as handle:
        try:
            while written < limit_bytes:
                handle.write(block)
                handle.flush()
                written += len(block)
        except OSError:
            pass
    with contextlib.suppress(OSError), path.open("ab") as handle:  # the last bytes, in smaller writes
        for size in (1 << 16, 1 << 12, 1 << 8, 1):
            with contextlib.suppress(OSError):
                while True:
                    handle.write(b"\0" * size)
                    handle.flush()
                    written += size
    return written


class EdgeInjector:
    """The nemesis of an edge-fault run: stepped by the run's poll loop like `Injector`; `relaunch`
    is asked what to start when the launcher exits (a `--resume`, or nothing)."""

    def __init__(self, fault: Fault, workload: Workload, run_id: str, out: Path, endpoint: str,
                 env: dict[str, str], result: RunResult) -> None:  # fmt: skip
        self.fault, self.workload, self.run_id, self.out = fault, workload, run_id, out
        self.endpoint, self.env, self.result = endpoint, env, result
        self.robot = workload.robot_ids[fault.slot]
        self.round = fault.round  # a fault that stops the run needs a round after it to resume into
        if fault.kind == "disk:full":
            self.round = min(fault.round, workload.rounds - 1)
        if fault.kind == "forge:board":  # early: the robots' rejection reports reach metrics in time
            self.round = 1
        if fault.kind == "corrupt:checkpoint":  # asked as round 1 starts, the stop lands in time
            self.round = 1
        who = f" {self.robot}" if fault.role in ("robot", "checkpoint") else ""
        when = {"forge:board": f"on round {self.round}'s RoundEnd", "corrupt:checkpoint": "as round 1 starts",
                "disk:full": f"after round {self.round}'s commit"}  # fmt: skip
        if fault.kind in when:  # these fire at their own moment, whatever the schedule's timing
            result.label = f"{fault.kind}{who} {when[fault.kind]}"
        self.launcher: subprocess.Popen[bytes] | None = None  # set by the poll loop
        self.fire_at: float | None = None
        self.resume_at: float | None = None  # freeze:robot's SIGCONT
        self.exits: list[int] = []
        self.threads: list[threading.Thread] = []
        self.stop = threading.Event()
        self.mounted = False
        self.ballast: Path | None = None

    # -- before and after the run --------------------------------------------------------------------
    def setup(self) -> None:
        if self.fault.kind == "disk:full":
            self.out.mkdir(parents=True, exist_ok=True)
            subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "tmpfs", str(self.out)],
                           check=True, capture_output=True, timeout=10)  # fmt: skip
            self.mounted = True
        if self.fault.kind == "forge:board":  # subscribed before round k ends
            self._thread(self._forge)

    def teardown(self, keep: Path) -> None:
        """Stop the helper threads; for disk:full copy the tmpfs into `keep` and unmount it."""
        self.stop.set()
        for thread in self.threads:
            thread.join(CONNECT_S + 5)
        if self.mounted:
            if self.ballast is not None:
                self.ballast.unlink(missing_ok=True)
            stash = keep.with_name(keep.name + ".tmpfs")
            shutil.copytree(self.out, stash, dirs_exist_ok=True)
            subprocess.run(["umount", "-l", str(self.out)], check=False, capture_output=True, timeout=30)
            self.mounted = False
            shutil.copytree(stash, keep, dirs_exist_ok=True)
            shutil.rmtree(stash, ignore_errors=True)

    # -- during the run ------------------------------------------------------------------------------
    def step(self, tail: LogTail) -> None:
        now = time.time()
        if self.fire_at is None:
            if self.fault.kind == "disk:full":
                pattern = COMMITTED
            elif self.fault.kind == "corrupt:checkpoint" or self.fault.timing == "tick":
                pattern = ROUND_STARTS
            else:
                pattern = ROLLOUT_DONE
            seen = tail.first(pattern, group=str(self.round))
            if seen is not None:
                self.fire_at = seen + (self.fault.delay_s if pattern is ROUND_STARTS else 0.0)
        elif not self.result.injected and not self.result.note and now >= self.fire_at:
            if self.fault.kind != "forge:board":  # that one fires on the RoundEnd itself
                tail.poll()
                self.result.landed = tail.where()
                self._fire()
        elif self.resume_at is not None and now >= self.resume_at:
            signal_all(self.result.targets, signal.SIGCONT)
            self.resume_at = None

    def _fire(self) -> None:
        kind = self.fault.kind
        if kind == "stop:outside":
            self.result.injected = True
            self._thread(self._stop_outside)
        elif kind == "launch:twice" and self.launcher is not None:
            # the owner held (SIGSTOP) while the second ones start, however slowly: the run is still
            # live when they look (its services carry on; the held launcher only supervises)
            self.result.injected, self.result.targets = True, [self.launcher.pid]
            signal_all(self.result.targets, signal.SIGSTOP)
            self._thread(self._launch_twice)
        elif kind == "corrupt:checkpoint":
            self.result.injected = True
            self._thread(self._stop_at_commit)
        elif kind == "freeze:robot":
            pids = service_pids(self.out, self.run_id, f"robot-{self.robot}", "robot", self.fault.slot)
            if not pids:
                self.result.note = f"no robot-{self.robot} process found at {self.result.landed}"
                return
            self.result.injected, self.result.targets = True, pids
            signal_all(pids, signal.SIGSTOP)
            self.resume_at = time.time() + FREEZE_S
        elif kind == "disk:full":
            self.ballast = self.out / "ballast"
            self.result.injected = True
            self.result.detail = (
                f"ballast of {fill(self.ballast) / 2**20:.1f} MiB filled the {TMPFS_SIZE} tmpfs"
            )

    def relaunch(self, exit_code: int) -> list[str] | None:
        """After the launcher exited with `exit_code`: the `--resume` to run next, or None."""
        self.exits.append(exit_code)
        if len(self.exits) > 1 or not self.result.injected:
            return None
        kind = self.fault.kind
        if kind == "corrupt:checkpoint":
            if exit_code != 3:
                self.result.problems.append(
                    f"the SIGINT'd launcher exited {exit_code}, not 3 (stopped at a commit)"
                )
                return None
            truncate = self.fault.index % 2 == 0
            try:
                self.result.detail = corrupt_newest(self.out, self.run_id, self.robot, truncate)
            except (OSError, ValueError) as exc:
                self.result.problems.append(f"could not corrupt a checkpoint: {exc}")
                return None
            return self.workload.resume_argv(self.out, self.endpoint)
        if kind == "disk:full":
            said = _last_lines(self.out.parent / "crossllm-run.log")
            if exit_code != 1:
                self.result.problems.append(f"the launcher on a full disk exited {exit_code}, not 1")
            elif any("Traceback" in line for line in said):
                self.result.problems.append("a traceback at the end of the launcher's output")
            elif not any(str(self.out) in line for line in said[-3:]):
                self.result.problems.append(f"no line naming {self.out} at the end of the launcher's output")
            if self.ballast is not None:
                self.ballast.unlink(missing_ok=True)
            return self.workload.resume_argv(self.out, self.endpoint)
        return None

    def finish(self, exit_code: int | None) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(CONNECT_S + 5)
        if self.resume_at is not None or self.fault.kind == "launch:twice":  # nothing stays stopped
            signal_all(self.result.targets, signal.SIGCONT)
            self.resume_at = None
        if len(self.exits) > 1:
            self.result.detail += (
                f"{'; ' if self.result.detail else ''}exits {' then '.join(map(str, self.exits))}"
            )
        if exit_code != 0 or not self.result.injected:
            return
        if self.fault.kind == "forge:board":
            count, logged = rejected(self.out, "unsigned"), logged_rejections(self.out, "unsigned")
            self.result.detail += f"; {count} counted unsigned in rejections.json, {logged} in the logs"
            if count < 1:
                self.result.problems.append(
                    "no forged board counted as rejected (unsigned) in rejections.json"
                )
            elif count != logged:  # metrics waits for every service's last report (LATE_REPORTS_S)
                self.result.problems.append(
                    f"rejections.json counts {count} unsigned, the services' exit reports {logged}"
                )
        elif self.fault.kind == "freeze:robot":
            self._check_restarts()

    def _check_restarts(self) -> None:
        try:
            status = orjson.loads((self.out / "logs" / "services.json").read_bytes())
        except (OSError, orjson.JSONDecodeError) as exc:
            self.result.problems.append(f"no services.json: {exc}")
            return
        restarted = sorted(name for name, s in status.items() if int(s.get("restarts", 0)) > 0)
        self.result.detail = f"restarted: {', '.join(restarted) or 'none'}"
        if restarted != [f"robot-{self.robot}"]:
            self.result.problems.append(
                f"services.json shows restarts of {restarted}, not robot-{self.robot} only"
            )

    # -- the helpers' threads ------------------------------------------------------------------------
    def _thread(self, body: Callable[[], Any]) -> None:
        thread = threading.Thread(target=body, name=f"nemesis-{self.fault.kind}", daemon=True)
        self.threads.append(thread)
        thread.start()

    def _forge(self) -> None:
        asyncio.run(self._forge_async())

    async def _forge_async(self) -> None:
        """Anonymous (this process holds no run key): wait for round k's RoundEnd, then publish."""
        try:
            bus = await ZenohBus.connect([self.endpoint], wait_s=CONNECT_S, run_key=None)  # anonymous
        except BusError as exc:
            self.result.note = f"the forger could not connect: {exc}"
            return
        try:
            sub = bus.subscribe(keys.world_round_end(self.run_id))
            board = forged_board(self.run_id, self.workload.robot_ids, self.round)
            while not self.stop.is_set():
                try:
                    sample = await sub.get(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(sample.message, m.RoundEnd) and sample.message.round == self.round:
                    for _ in range(FORGERIES):
                        await bus.publish(keys.board_round(self.run_id), board)
                    self.result.injected = True
                    self.result.landed = f"round {self.round}'s RoundEnd"
                    self.result.detail = f"{FORGERIES} forged boards published"
                    return
        finally:
            await bus.close()

    def _stop_outside(self) -> None:
        asyncio.run(self._stop_async())

    async def _stop_async(self) -> None:
        try:
            bus = await ZenohBus.connect([self.endpoint], wait_s=CONNECT_S, run_key=None)  # anonymous
        except BusError as exc:
            self.result.problems.append(f"the outsider could not connect: {exc}")
            return
        try:
            request = m.StopRequest(requester="nemesis-outsider", reason="stop:outside")
            replies = await query_typed(bus, keys.world_stop(self.run_id), request, m.StopReply, timeout=3.0)
        finally:
            await bus.close()
        accepted = [r for r in replies if r.accepted]
        self.result.detail = f"{len(replies)} replies, {len(accepted)} accepting"
        if accepted:
            self.result.problems.append(f"an anonymous stop was accepted: {accepted[0].message!r}")

    def _stop_at_commit(self) -> None:
        """What the launcher's first Ctrl-C sends (crossllm.launch.stop), from this process: the
        launcher's own helper is a new interpreter, which on a busy machine starts after this short
        run has ended."""
        key = stop_key(self.run_id, self.out)  # signed like `crossllm stop --run-dir` (a keyed run)
        reply = asyncio.run(ask_world_to_stop([self.endpoint], self.run_id, "nemesis", self.fault.kind,
                                              CONNECT_S, run_key=key))  # fmt: skip
        if reply is None or not reply.accepted:
            self.result.problems.append(f"the world did not accept the stop: {reply}")

    def _launch_twice(self) -> None:
        try:
            self._second_launches(self.result.targets[0])
        finally:
            signal_all(self.result.targets, signal.SIGCONT)

    def _second_launches(self, owner: int) -> None:
        started = time.monotonic()  # an interpreter and `crossllm run`'s imports, here and now
        subprocess.run([sys.executable, "-m", "crossllm", "run", "--help"], env=self.env, capture_output=True,
                       timeout=REFUSED_WALL_S, check=False)  # fmt: skip
        startup_s = time.monotonic() - started
        allowed = startup_s + max(REFUSED_S, startup_s / 2)  # a busy machine's start-up varies that much
        notes = [f"`crossllm run --help` {startup_s:.2f} s"]
        for what, argv in (("run", self.workload.argv(self.run_id, self.out, self.endpoint)),
                           ("--resume", self.workload.resume_argv(self.out, self.endpoint))):  # fmt: skip
            started = time.monotonic()
            try:
                done = subprocess.run(argv, env=self.env, capture_output=True, text=True,
                                      timeout=REFUSED_WALL_S, check=False)  # fmt: skip
            except subprocess.TimeoutExpired:
                self.result.problems.append(
                    f"the second `crossllm {what}` still ran after {REFUSED_WALL_S:.0f} s"
                )
                continue
            took = time.monotonic() - started
            notes.append(f"second {what}: exit {done.returncode} in {took:.2f} s")
            if took > allowed:
                self.result.problems.append(f"the second `crossllm {what}` took {took:.2f} s to be refused")
            if done.returncode != 2:
                self.result.problems.append(f"the second `crossllm {what}` exited {done.returncode}, not 2")
            if str(owner) not in done.stderr:
                self.result.problems.append(
                    f"the second `crossllm {what}` did not name the owner's pid {owner}"
                )
        self.result.detail = "; ".join(notes)


def _last_lines(path: Path, count: int = 5) -> list[str]:
    with contextlib.suppress(OSError):
        return path.read_text(errors="replace").strip().splitlines()[-count:]
    return []
