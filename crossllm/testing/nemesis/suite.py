"""The nemesis suite (issue #8, item 7): Jepsen's workload + fault injector + checker, for crossllm.

    python -m crossllm.testing.nemesis --faults 50 --seed 0 --out runs/nemesis

Workload: one short distributed run on the stub LLM (`crossllm run --distributed` in a subprocess,
C4, 4 rounds of T_max = 40, 3 robots, its own Zenoh port and run id), once uninterrupted (the
reference) and once per fault. Every run uses the same workload seed, so one reference serves all.

Nemesis: one fault per run, drawn from `random.Random(seed)` (`fault_schedule`): `kill9:<role>`
(SIGKILL of the robot, world, board, metrics, llm-stub or router process), `sigstop:robot` (SIGSTOP
for `SIGSTOP_HOLD_S`, past the Zenoh lease of 10 s, then SIGCONT) and `restart:router` (the harness
owns that run's router: SIGKILL and start it again on the same endpoint). For `kill9:router` the
launcher owns the router, so restarting it is the supervisor's job. The network kinds
(`netfaults`: delay, partitions of one robot or of all, a reset) go through a fault proxy in front
of a harness-owned router; the edge kinds (`edges`: a forged board, an outside stop, a second
launcher, a corrupt checkpoint, a frozen robot, a full disk) each check their own expected outcome
(`RunResult.problems`) besides the exports. `--kinds` defaults to the process and network kinds.
Timing: `tick` fires a random delay after world.log says "round k starts" (mid-rollout);
`boundary` fires as soon as it says "round k rollout done" (round end, board, LLM calls, commit).

Checker (`check_run`): records.csv, ticks.csv and llm_calls.jsonl against the reference, row by row
by key, `latency_ms` ignored and the run id column mapped to the reference's. A row of llm_calls
that differs only in `retries` / `http_status` is a "retried call" (the stub was down and the robot
retried; the reply is the same), counted in its own column, not as a differing row.

Recover time: from the end of the fault (the SIGKILL; the SIGCONT; the restarted router reachable)
to the world's next progress, the first later world.log line "round N starts" or "run ID done"
(by the line's own timestamp), or the run's successful exit. It bounds the stall from above: it
includes the rest of the rollout or boundary that was in progress (`reference_round_s` is an
uninterrupted round, for scale).
"""

from __future__ import annotations

import itertools
import json
import os
import random
import signal
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import click

from crossllm.launch import free_port, spawn, stop_processes
from crossllm.testing.nemesis.checker import FileDiff, check_run
from crossllm.testing.nemesis.edges import EDGE_KINDS, EdgeInjector
from crossllm.testing.nemesis.edges import EXTRA_S as EDGE_EXTRA_S
from crossllm.testing.nemesis.netfaults import NET_FAULTS, NET_KINDS, HarnessRouter, NetInjector, start_proxy
from crossllm.testing.nemesis.observe import (
    ROLLOUT_DONE,
    ROUND_STARTS,
    LogTail,
    pids_of_run,
    progress_after,
    reap,
    service_pids,
    signal_all,
)
from crossllm.testing.nemesis.proxy import FaultProxy
from services.options import CONTEXT

ROLES = ("robot", "world", "board", "metrics", "llm-stub", "router")
PROCESS_KINDS = (*(f"kill9:{role}" for role in ROLES), "sigstop:robot", "restart:router")
KINDS = (*PROCESS_KINDS, *NET_KINDS, *EDGE_KINDS)
GROUPS = {"process": PROCESS_KINDS, "network": NET_KINDS, "edges": EDGE_KINDS, "all": KINDS}
TIMINGS = ("tick", "boundary")
SIGSTOP_HOLD_S = 12.0  # > the Zenoh lease (10 s): the stopped robot's liveliness token expires
TICK_DELAY_S = 0.2  # `tick` timing: a uniform delay in [0, this] after the round starts (< a rollout)
POLL_S = 0.02
ORPHAN_GRACE_S = 3.0
FIND_S = 2.0  # how long the nemesis looks for its target once the trigger fired


# -- the workload and the fault schedule ------------------------------------------------------------
@dataclass(frozen=True)
class Workload:
    """One short distributed run on the stub LLM; the same for the reference and every fault."""

    config: str = "C4"
    rounds: int = 4
    max_ticks: int = 40
    seed: int = 0
    robot_ids: tuple[str, ...] = ("r1", "r2", "r3")  # C4's roster: slot i runs robot_ids[i]

    def argv(self, run_id: str, out: Path, endpoint: str) -> list[str]:
        return [
            sys.executable, "-m", "crossllm", "run", "--config", self.config,
            "--rounds", str(self.rounds), "--max-ticks", str(self.max_ticks), "--seed", str(self.seed),
            "--run-id", run_id, "--out", str(out), "--endpoint", endpoint, "--llm", "stub",
            "--no-report", "--quiet",
        ]  # fmt: skip

    def resume_argv(self, out: Path, endpoint: str) -> list[str]:
        """`crossllm run --resume OUT`: the run id and configuration come from OUT/run.json."""
        return [sys.executable, "-m", "crossllm", "run", "--resume", str(out), "--endpoint", endpoint,
                "--no-report", "--quiet"]  # fmt: skip


@dataclass(frozen=True)
class Fault:
    """One injected fault: what, when (`timing` in round `round`, after `delay_s`), which robot."""

    index: int
    kind: str
    timing: str
    round: int
    delay_s: float = 0.0
    slot: int = 0

    @property
    def action(self) -> str:
        return self.kind.split(":")[0]

    @property
    def role(self) -> str:
        return self.kind.split(":")[1]

    def label(self, workload: Workload) -> str:
        who = f" {workload.robot_ids[self.slot]}" if self.role == "robot" else ""
        when = f"+{self.delay_s:.2f} s into round {self.round}" if self.timing == "tick" else ""
        return f"{self.kind}{who} at " + (when or f"the boundary after round {self.round}")


def parse_kinds(text: str) -> tuple[str, ...]:
    """`robot,world,sigstop,restart:router` -> full kinds; a bare role means `kill9:<role>`, and
    `process`, `network`, `edges` and `all` stand for their groups (`GROUPS`)."""
    aliases = {"sigstop": "sigstop:robot", "restart": "restart:router", "restart-router": "restart:router"}
    kinds: list[str] = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        if item in GROUPS:
            kinds += GROUPS[item]
            continue
        kind = aliases.get(item, item if ":" in item else f"kill9:{item}")
        if kind not in KINDS:
            raise ValueError(
                f"no fault kind {item!r}: choose from {', '.join(KINDS)} (or a bare role, or a group: "
                f"{', '.join(GROUPS)})"
            )
        kinds.append(kind)
    return tuple(dict.fromkeys(kinds))


def fault_schedule(count: int, seed: int, kinds: Sequence[str], workload: Workload) -> list[Fault]:
    """`count` faults, deterministic for `seed`: the kinds in shuffled cycles (each kind as often as
    the others, give or take one), then a timing, a round, a delay and a robot for each."""
    rng = random.Random(seed)
    order: list[str] = []
    while len(order) < count:
        cycle = list(kinds)
        rng.shuffle(cycle)
        order += cycle
    faults = []
    for index, kind in enumerate(order[:count]):
        timing = rng.choice(TIMINGS)
        round_k = rng.randint(1, workload.rounds)
        delay = round(rng.uniform(0.0, TICK_DELAY_S), 3) if timing == "tick" else 0.0
        faults.append(Fault(index, kind, timing, round_k, delay, rng.randrange(len(workload.robot_ids))))
    return faults


# -- one run ----------------------------------------------------------------------------------------
@dataclass
class RunResult:
    """One workload run (the reference when `fault` is None): outcome, fault, check, recovery."""

    run_id: str
    run_dir: str
    fault: Fault | None
    label: str = "uninterrupted"
    exit_code: int | None = None
    completed: bool = False
    timed_out: bool = False
    injected: bool = False
    landed: str = ""
    targets: list[int] = field(default_factory=list)
    recover_s: float | None = None
    wall_s: float = 0.0
    orphans: list[int] = field(default_factory=list)
    files: list[FileDiff] = field(default_factory=list)
    note: str = ""
    detail: str = ""  # what the fault did beyond landing (connections re-opened through the proxy, ...)
    problems: list[str] = field(default_factory=list)  # an expected outcome of the kind that failed

    def count(self, what: str) -> int:
        return sum(getattr(f, what) for f in self.files)

    @property
    def ok(self) -> bool:
        return self.completed and not self.orphans and not self.problems and all(f.ok for f in self.files)


class Injector:
    """The nemesis of one run, stepped by the run's poll loop: waits for its trigger in world.log,
    fires, (for SIGSTOP) holds and resumes, then notes when the world progressed again."""

    def __init__(self, fault: Fault, workload: Workload, run_id: str, run_dir: Path,
                 router: HarnessRouter | None, result: RunResult) -> None:  # fmt: skip
        self.fault, self.run_id, self.run_dir = fault, run_id, run_dir
        self.router, self.result = router, result
        self.name = f"robot-{workload.robot_ids[fault.slot]}" if fault.role == "robot" else fault.role
        self.fire_at: float | None = None  # wall time
        self.resume_at: float | None = None
        self.ended_at: float | None = None  # the end of the fault, where recovery is measured from

    def step(self, tail: LogTail) -> None:
        now = time.time()
        if self.fire_at is None:
            pattern = ROUND_STARTS if self.fault.timing == "tick" else ROLLOUT_DONE
            seen = tail.first(pattern, group=str(self.fault.round))
            if seen is not None:
                self.fire_at = seen + self.fault.delay_s
        elif not self.result.injected and not self.result.note and now >= self.fire_at:
            self._fire(tail)
        elif self.resume_at is not None and now >= self.resume_at:
            signal_all(self.result.targets, signal.SIGCONT)
            self.resume_at, self.ended_at = None, time.time()
        elif self.ended_at is not None and self.result.recover_s is None:
            progressed = progress_after(tail, self.ended_at)
            if progressed is not None:
                self.result.recover_s = round(max(0.0, progressed - self.ended_at), 3)

    def _fire(self, tail: LogTail) -> None:
        tail.poll()
        self.result.landed = tail.where()
        role, slot = self.fault.role, self.fault.slot if self.fault.role == "robot" else None
        pids = service_pids(self.run_dir, self.run_id, self.name, role, slot)
        if self.fault.kind == "restart:router" and self.router is not None and self.router.proc is not None:
            pids = [self.router.proc.pid]
        if not pids:  # between a crash and its restart, say: look again for a while
            if self.fire_at is not None and time.time() > self.fire_at + FIND_S:
                self.result.note = f"no {self.name} process found at {self.result.landed}"
            return
        self.result.targets, self.result.injected = pids, True
        if self.fault.action == "sigstop":
            signal_all(pids, signal.SIGSTOP)
            self.resume_at = time.time() + SIGSTOP_HOLD_S
        elif self.fault.kind == "restart:router" and self.router is not None:
            self.router.kill()
            self.router.start()
            self.ended_at = time.time()
        else:
            signal_all(pids, signal.SIGKILL)
            self.ended_at = time.time()

    def finish(self, exit_code: int | None) -> None:
        if self.resume_at is not None:  # never leave a stopped process behind
            signal_all(self.result.targets, signal.SIGCONT)
        if self.ended_at is not None and self.result.recover_s is None and exit_code == 0:
            self.result.recover_s = round(max(0.0, time.time() - self.ended_at), 3)


Nemesis = Injector | NetInjector | EdgeInjector


def run_env(run_id: str, fault: Fault | None) -> dict[str, str]:
    """The environment of a workload's run: the run id marks every child; a network fault's run
    is all Zenoh clients, so that every link crosses the fault proxy (as peers, the default, the
    world and the robots would talk over direct links the proxy never sees: netfaults.py)."""
    env = {**os.environ, "CROSSLLM_RUN_ID": run_id, "PYTHONUNBUFFERED": "1"}
    if fault is not None and fault.kind in NET_KINDS:
        env["ZENOH_MODE"] = "client"
    return env


def run_workload(workload: Workload, run_id: str, run_dir: Path, fault: Fault | None = None,
                 deadline_s: float = 90.0) -> RunResult:  # fmt: skip
    """The workload once, with `fault` (or none), bounded by `deadline_s`; everything of the run id
    is gone when it returns (what outlived the launcher is reported in `orphans`, then killed). An
    edge fault may run the launcher again (`EdgeInjector.relaunch`: a `--resume`)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    result = RunResult(run_id, str(run_dir), fault, fault.label(workload) if fault else "uninterrupted")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = run_env(run_id, fault)
    out = run_dir / "out" if fault is not None and fault.kind == "disk:full" else run_dir  # the tmpfs
    router: HarnessRouter | None = None
    proxy: FaultProxy | None = None
    injector: Nemesis | None = None
    proc = None
    started = time.monotonic()
    try:
        if fault is not None and (fault.kind == "restart:router" or fault.kind in NET_KINDS):
            router = HarnessRouter(endpoint, run_dir / "harness-router.log", env)
            router.start()
        if fault is not None and fault.kind in NET_KINDS:
            proxy = start_proxy(endpoint, workload.seed)  # the run's endpoint: the proxy, the router behind
            endpoint = proxy.endpoint
            injector = NetInjector(fault, workload.robot_ids, run_id, run_dir, proxy, result)
            deadline_s += NET_FAULTS[fault.kind].hold_s
        elif fault is not None and fault.kind in EDGE_KINDS:
            injector = EdgeInjector(fault, workload, run_id, out, endpoint, env, result)
            injector.setup()
            deadline_s += EDGE_EXTRA_S.get(fault.kind, 0.0)
        elif fault is not None:
            injector = Injector(fault, workload, run_id, run_dir, router, result)
            deadline_s += SIGSTOP_HOLD_S if fault.action == "sigstop" else 0.0
        tail = LogTail(out / "logs" / "world.log")
        argv: list[str] | None = workload.argv(run_id, out, endpoint)
        while argv is not None:
            with (run_dir / "crossllm-run.log").open("ab") as log:
                proc = spawn(argv, env, log)
            if isinstance(injector, EdgeInjector):
                injector.launcher = proc
            while proc.poll() is None and time.monotonic() - started < deadline_s:
                tail.poll()
                if injector is not None:
                    injector.step(tail)
                time.sleep(POLL_S)
            argv = None
            if proc.poll() is None:
                result.timed_out = True
                result.note = f"not finished after {deadline_s:.0f} s: stopped"
            else:
                result.exit_code = proc.returncode
                if isinstance(injector, EdgeInjector):
                    argv = injector.relaunch(proc.returncode)
        tail.poll()
        if injector is not None:
            injector.step(tail)
            injector.finish(result.exit_code)
    finally:
        if proc is not None and proc.poll() is None:
            signal_all(pids_of_run(run_id), signal.SIGCONT)  # a stopped service cannot take the SIGTERM
            stop_processes([proc], grace_s=10.0)  # the launcher's own stop ladder first
        if proxy is not None:
            proxy.stop()
        if router is not None:
            router.stop()
        deadline = time.monotonic() + ORPHAN_GRACE_S
        while pids_of_run(run_id) and time.monotonic() < deadline:
            time.sleep(0.1)
        result.orphans = reap(run_id)
        if isinstance(injector, EdgeInjector):
            injector.teardown(run_dir)  # disk:full: the tmpfs copied into run_dir and unmounted
    result.wall_s = round(time.monotonic() - started, 2)
    result.completed = result.exit_code == 0 and (run_dir / "summary.json").exists()
    return result


def check_against(result: RunResult, reference: RunResult) -> RunResult:
    """Fill `result.files` from the checker. Retried calls are counted apart in every run, not only
    under kill9:llm-stub: any restart of the stub (the launcher's supervision restarts it whatever
    killed it) makes the robots retry, with the same replies."""
    result.files = check_run(
        Path(reference.run_dir), Path(result.run_dir), run_ids=(result.run_id, reference.run_id),
        tolerate_retries=True,
    )  # fmt: skip
    return result


def round_period_s(run_dir: Path) -> float | None:
    """The median time between round starts of a run, from its world.log (for scale)."""
    tail = LogTail(run_dir / "logs" / "world.log")
    tail.poll()
    starts = [t for t, text in tail.lines if ROUND_STARTS.search(text)]
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    return round(statistics.median(gaps), 3) if gaps else None


# -- the suite and its table ------------------------------------------------------------------------
def run_suite(workload: Workload, faults: Sequence[Fault], out: Path, *, jobs: int = 1,
              deadline_s: float = 90.0, emit: Callable[[str], None] = lambda _: None,
              ) -> tuple[RunResult, list[RunResult]]:  # fmt: skip
    """The reference, then one run per fault (`jobs` at once), each checked against the reference."""
    stem = f"nemesis-s{workload.seed}-{os.getpid()}"
    reference = run_workload(workload, f"{stem}-ref", out / "reference", None, deadline_s)
    verdict = "completed" if reference.completed else f"FAILED (exit {reference.exit_code}) {reference.note}"
    emit(f"reference: {verdict.strip()} in {reference.wall_s} s -> {reference.run_dir}")
    if not reference.completed:
        return reference, []

    def one(fault: Fault) -> RunResult:
        run_dir = out / "runs" / f"{fault.index:03d}-{fault.kind.replace(':', '-')}-{fault.timing}"
        result = check_against(
            run_workload(workload, f"{stem}-f{fault.index:03d}", run_dir, fault, deadline_s), reference
        )
        (run_dir / "nemesis.json").write_text(json.dumps(asdict(result), indent=1), encoding="utf-8")
        emit(run_line(result))
        return result

    # a spawned child dies with the thread that spawned it (PR_SET_PDEATHSIG, crossllm.launch.processes):
    # the pool's threads live until every run is done
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(one, faults))
    return reference, results


def run_line(r: RunResult) -> str:
    verdict = "ok" if r.ok else "FAILED"
    recover = f"recovered in {r.recover_s} s" if r.recover_s is not None else "no recovery seen"
    injected = f"hit {r.landed}" if r.injected else f"NOT INJECTED ({r.note})"
    rows = f"{r.count('differing')} differing, {r.count('missing')} missing, {r.count('extra')} extra"
    rows += f", {r.count('retried')} retried calls" if r.count("retried") else ""
    tail = f", orphans {r.orphans}" if r.orphans else ""
    code = f"exit {r.exit_code}" + (", timed out" if r.timed_out else "")
    tail += f" ({r.detail})" if r.detail else ""
    tail += "".join(f"; PROBLEM: {p}" for p in r.problems)
    return f"[{verdict}] {r.label}: {injected}, {code}, {rows}, {recover}{tail}"


TABLE_COLUMNS = ("fault kind", "faults", "injected", "runs completed", "rows differing", "missing",
                 "extra", "retried calls", "orphans", "checks failed", "median recover s")  # fmt: skip


def table(results: Sequence[RunResult], round_s: float | None = None) -> str:
    """The nemesis table, one line per fault kind plus a total, and its legend."""
    lines = [" | ".join(TABLE_COLUMNS), " | ".join("-" * len(c) for c in TABLE_COLUMNS)]
    groups = {kind: [r for r in results if r.fault and r.fault.kind == kind] for kind in KINDS}
    groups["total"] = list(results)
    for kind, group in groups.items():
        if not group:
            continue
        recovered = [r.recover_s for r in group if r.recover_s is not None]
        cells = [
            kind, len(group), sum(r.injected for r in group), sum(r.completed for r in group),
            sum(r.count("differing") for r in group), sum(r.count("missing") for r in group),
            sum(r.count("extra") for r in group), sum(r.count("retried") for r in group),
            sum(len(r.orphans) for r in group), sum(len(r.problems) for r in group),
            f"{statistics.median(recovered):.2f}" if recovered else "-",
        ]  # fmt: skip
        lines.append(" | ".join(str(c) for c in cells))
    scale = f" (an uninterrupted round takes {round_s:.2f} s here)" if round_s else ""
    lines += [
        "",
        "rows differing: rows of records.csv, ticks.csv and llm_calls.jsonl matched by key whose values",
        "differ from the uninterrupted reference (latency_ms ignored; must be 0). missing / extra: rows",
        "the reference has and the run lacks, and the reverse. retried calls: llm_calls rows differing in",
        "nothing but retries / http_status, a retried HTTP call after the stub went down (expected under",
        "kill9:llm-stub; not counted as differing). orphans: processes of the run id alive after the",
        "launcher exited. checks failed: an edge kind's own expected outcome that did not happen (the",
        "run's line says PROBLEM: what).",
        "recover s: from the end of the fault (the SIGKILL, the SIGCONT, the restarted router reachable,",
        "the proxy healed or the reset sent)",
        f"to the world's next round start or end of run{scale}.",
    ]
    return "\n".join(lines)


def suite_ok(reference: RunResult, results: Sequence[RunResult]) -> bool:
    return reference.completed and all(r.ok for r in results)


@click.command(context_settings=CONTEXT)
@click.option("--faults", "count", type=click.IntRange(min=1), default=50, show_default=True,
              help="Faults to inject, one per run.")  # fmt: skip
@click.option("--seed", type=int, default=0, show_default=True, help="Seeds the schedule and the workload.")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Suite directory [runs/nemesis-s<seed>].")  # fmt: skip
@click.option("--kinds", default="process,network", show_default=True,
              help="Fault kinds, comma-separated; a bare role means kill9:<role>; groups: process, "
                   "network, edges (disk:full needs root), all.")  # fmt: skip
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True, help="Runs at once.")
@click.option("--rounds", type=click.IntRange(min=2), default=4, show_default=True)
@click.option("--max-ticks", type=click.IntRange(min=10), default=40, show_default=True)
@click.option("--deadline", "deadline_s", type=float, default=90.0, show_default=True,
              help="Seconds a run may take (plus the SIGSTOP hold); then all of it is killed.")  # fmt: skip
def main(count: int, seed: int, out: Path | None, kinds: str, jobs: int, rounds: int, max_ticks: int,
         deadline_s: float) -> None:  # fmt: skip
    """Kill -9, SIGSTOP and restart services, delay, partition and reset their connections, and
    the edge faults, against short distributed runs; compare with an uninterrupted run; print the
    table. Exits 1 when a run did not complete, differs, failed its kind's check or left orphans."""
    try:
        chosen = parse_kinds(kinds)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--kinds") from None
    workload = Workload(rounds=rounds, max_ticks=max_ticks, seed=seed)
    out = out or Path("runs") / f"nemesis-s{seed}"
    faults = fault_schedule(count, seed, chosen, workload)
    reference, results = run_suite(workload, faults, out, jobs=jobs, deadline_s=deadline_s,
                                   emit=lambda line: click.echo(line, err=True))  # fmt: skip
    text = table(results, round_period_s(Path(reference.run_dir)))
    doc = {"reference": asdict(reference), "runs": [asdict(r) for r in results]}
    (out / "nemesis.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
    (out / "table.txt").write_text(text + "\n", encoding="utf-8")
    click.echo(text)
    sys.exit(0 if suite_ok(reference, results) else 1)
