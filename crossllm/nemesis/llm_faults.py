"""The LLM fault campaign (issue #9, item 3): hostile LLM replies at volume.

    python -m crossllm.nemesis.llm_faults --faults 1000 --seed 0 --out runs/llm-faults-s0

Workload: short in-process experiments (C3 by default: the board, UCB and the paper's LLM schedule,
no DQN to wait for) whose every robot calls the hostile server (`services.llm_stub.hostile`)
over loopback HTTP through the real client (`SyncHttpPolicyWriter`), with small timeouts. Each
experiment has its own seed, so its requests draw their own faults; experiments run until the
server has injected `--faults` faults (or the experiment / time limit is reached).

Checker: every llm_calls.jsonl row is matched to the attempts the server logged for that request
(by the request key: seed, model, messages) and held to what the client must make of them:
- the attempts the client made are exactly the attempts the server saw (retries + 1);
- a call whose last attempt met a transport fault (timeout, reset, 5xx, 429, a truncated, huge,
  dribbled, non-UTF-8, NaN, too deep or non-completion body) had exhausted its retries, recorded
  parsed=false, the stage's fallback (init: default, refine: previous) and an error naming the cause;
- a call whose last attempt delivered a completion is parsed or not as the policy parser must
  (SPEC section 2: a dict without policy fields is parsed, every field defaulted); an unparseable
  one falls back with an `unparseable reply: ...` error;
- every wait between attempts is the server's Retry-After (429, 503) or the backoff, capped by
  max_backoff_s; every attempt ends within timeout_s (plus scheduling slack) and reads at most
  max_response_bytes (plus one chunk).
A crash is an exception out of an experiment or a writer, or an error of the hostile server itself:
there must be none. Exits 1 on any crash or mismatch, or when fewer faults than asked were injected.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
import traceback
import unicodedata
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import httpx

from crossllm.launch import free_port, spawn, stop_processes
from services.llm_client import AttemptRecord, SyncHttpPolicyWriter
from services.run_dir import write_run
from shared.config import ExperimentConfig, LlmEndpoint, generated_roster, resolve_config
from shared.experiment import run_experiment
from shared.llm.hostile import (
    CHUNK,
    HOSTILE_KINDS,
    STATUS_5XX,
    FaultEvent,
    FaultPlan,
    event_from_dict,
    request_key,
)
from shared.llm.writers import LlmRequest, LlmResponse, PolicyWriter, RoutedPolicyWriter

SERVER_START_S = 30.0
ATTEMPT_SLACK_S = 0.5
"""Scheduling slack allowed on top of timeout_s for one attempt (two busy cores)."""

# What the error of a call that ended on a transport fault must start with.
EXPECTED_ERROR: Mapping[str, str] = {
    "timeout": "timeout", "reset": "connection error", "http_429": "HTTP 429", "truncated": "malformed",
    "huge_body": "response too large", "dribble": "timeout", "non_utf8": "malformed", "nan": "malformed",
    "deep": "malformed", "not_policy": "malformed",
}  # fmt: skip


@dataclass(frozen=True)
class Campaign:
    """The workload, the client's caps and the fault plan of one campaign."""

    faults: int = 1000
    seed: int = 0
    rates: str = "all=0.06"
    config: str = "C3"
    robots: int = 6
    rounds: int = 10
    max_ticks: int = 30
    jobs: int = 3
    max_experiments: int = 60
    deadline_s: float = 300.0
    timeout_s: float = 1.0
    max_retries: int = 2
    backoff_s: float = 0.01
    max_backoff_s: float = 0.05
    max_response_bytes: int = 1 << 20
    stall_s: float = 3.0
    dribble_gap_s: float = 0.1

    def endpoint(self, base_url: str) -> LlmEndpoint:
        return LlmEndpoint(
            base_url=base_url,
            timeout_s=self.timeout_s,
            max_retries=self.max_retries,
            backoff_s=self.backoff_s,
            max_backoff_s=self.max_backoff_s,
            max_response_bytes=self.max_response_bytes,
            unreachable_s=0.0,
        )

    def plan(self) -> FaultPlan:
        return FaultPlan.parse(
            self.rates, seed=self.seed, stall_s=self.stall_s, dribble_gap_s=self.dribble_gap_s
        )

    def experiment_config(self, index: int, base_url: str) -> ExperimentConfig:
        roster = [slot.model_dump(mode="json") for slot in generated_roster(self.robots)]
        overrides = [
            ("seed", self.seed * 100_000 + index),
            ("rounds", self.rounds),
            ("max_ticks", self.max_ticks),
            ("roster", roster),
            ("llm.backend", "http"),
            ("llm.endpoint", self.endpoint(base_url).model_dump(mode="json")),
        ]
        return resolve_config(self.config, overrides=overrides, where="llm fault campaign")


class HostileProcess:
    """The hostile server as its own process (`python -m services.llm_stub.hostile`) on a
    free loopback port, its output in `log_path`; its counts and events read over HTTP."""

    def __init__(self, campaign: Campaign, log_path: Path) -> None:
        campaign.plan()  # a bad plan fails here, naming the bad part
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}/v1"
        self.argv = [
            sys.executable, "-m", "services.llm_stub.hostile", "--faults", campaign.rates,
            "--seed", str(campaign.seed), "--stub-seed", str(campaign.seed), "--port", str(self.port),
            "--stall-s", str(campaign.stall_s), "--dribble-gap-s", str(campaign.dribble_gap_s),
        ]  # fmt: skip
        self.log_path = log_path
        self._proc: Any = None

    def __enter__(self) -> HostileProcess:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("wb") as log:
            self._proc = spawn(self.argv, {**os.environ, "PYTHONUNBUFFERED": "1"}, log)
        deadline = time.monotonic() + SERVER_START_S
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{self.port}/health", timeout=2.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"the hostile LLM server did not start (see {self.log_path})")
            time.sleep(0.05)

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None:
            stop_processes([self._proc])

    def _get(self, path: str) -> Any:
        response = httpx.get(f"http://127.0.0.1:{self.port}{path}", timeout=30.0)
        response.raise_for_status()
        return json.loads(response.content)  # stdlib json: Infinity is a Retry-After of 1e999

    def counts(self) -> dict[str, Any]:
        counts: dict[str, Any] = self._get("/faults")
        return counts

    def events(self) -> list[FaultEvent]:
        return [event_from_dict(e) for e in self._get("/faults/events")]


@dataclass
class CallTrace:
    """One call as the client saw it: its attempts, the waits between them, its wall time."""

    request: LlmRequest
    response: LlmResponse
    attempts: list[AttemptRecord]
    sleeps: list[float]
    seconds: float


class ObservedWriter:
    """A robot's real HTTP writer, with every attempt and wait of every call recorded. A robot
    makes one call at a time, so the attempts and sleeps between two calls belong to one call."""

    def __init__(self, endpoint: LlmEndpoint, seed: int) -> None:
        self._attempts: list[AttemptRecord] = []
        self._sleeps: list[float] = []
        self.calls: list[CallTrace] = []
        self.crashes: list[str] = []
        self._inner = SyncHttpPolicyWriter(
            endpoint, seed, sleep=self._sleep, on_attempt=self._attempts.append
        )

    def _sleep(self, seconds: float) -> None:
        self._sleeps.append(seconds)
        time.sleep(seconds)

    def complete(self, request: LlmRequest) -> LlmResponse:
        self._attempts.clear()
        self._sleeps.clear()
        start = time.monotonic()
        try:
            response = self._inner.complete(request)
        except Exception:
            self.crashes.append(traceback.format_exc(limit=8))
            raise
        trace = CallTrace(
            request, response, list(self._attempts), list(self._sleeps), time.monotonic() - start
        )
        self.calls.append(trace)
        return response


@dataclass
class ExperimentOutcome:
    index: int
    run_dir: Path
    config: ExperimentConfig
    calls: list[CallTrace] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    crashes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    unsanitized_prompts: int = 0  # prompts carrying a control character an LLM reply put there


def run_one(campaign: Campaign, index: int, base_url: str, out: Path) -> ExperimentOutcome:
    """One experiment against the hostile server; its exports written, its calls traced."""
    cfg = campaign.experiment_config(index, base_url)
    run_id = f"llm-faults-s{campaign.seed}-{index:03d}"
    outcome = ExperimentOutcome(index, out / run_id, cfg)
    start = time.monotonic()
    endpoint = cfg.llm.endpoint
    assert endpoint is not None
    writers = {slot.robot_id: ObservedWriter(endpoint, cfg.seed) for slot in cfg.robots}
    routed: dict[str, PolicyWriter] = dict(writers)
    try:
        result = run_experiment(cfg, RoutedPolicyWriter(routed), run_id)
        write_run(outcome.run_dir, result)
        lines = (outcome.run_dir / "llm_calls.jsonl").read_text(encoding="utf-8").splitlines()
        outcome.rows = [json.loads(line) for line in lines]
        outcome.unsanitized_prompts = sum(1 for t in result.transcripts if _has_control(t["messages"]))
    except Exception:
        outcome.crashes.append(f"experiment {index}: {traceback.format_exc(limit=12)}")
    for writer in writers.values():
        outcome.calls += writer.calls
        outcome.crashes += [f"writer of experiment {index}: {c}" for c in writer.crashes]
    outcome.seconds = time.monotonic() - start
    return outcome


def _has_control(messages: Sequence[Mapping[str, str]]) -> bool:
    """Whether a prompt holds a control character other than newline and tab: the sanitizer strips
    them from every text field an LLM wrote before the field reaches any prompt (SPEC 2)."""
    return any(unicodedata.category(ch) == "Cc" and ch not in "\n\t" for m in messages for ch in m["content"])


# -- the checker --------------------------------------------------------------------------------
@dataclass
class CallVerdict:
    robot_id: str
    round: int
    stage: str
    final_kind: str  # the fault of the last attempt, or "none"
    kinds: list[str]  # the fault of every attempt ("none" for a clean one)
    row: dict[str, Any]
    problems: list[str]


def _fault_name(event: FaultEvent) -> str:
    return event.kind if event.kind is not None else "none"


def _expected_error(event: FaultEvent) -> str:
    if event.kind == "http_5xx":
        return f"HTTP {STATUS_5XX[event.variant]}"
    return EXPECTED_ERROR[str(event.kind)]


def _expected_wait(campaign: Campaign, event: FaultEvent, retry_index: int) -> float:
    honoured = event.kind == "http_429" or (event.kind == "http_5xx" and STATUS_5XX[event.variant] == 503)
    if honoured and event.retry_after_s is not None:
        return min(event.retry_after_s, campaign.max_backoff_s)
    return min(campaign.backoff_s * 2.0**retry_index, campaign.max_backoff_s)


def check_call(
    campaign: Campaign, trace: CallTrace, row: dict[str, Any], events: Sequence[FaultEvent]
) -> CallVerdict:
    """What the client did with one call against what the server did to its attempts."""
    problems: list[str] = []
    request = trace.request
    retries = int(row["retries"])
    if len(events) != retries + 1:
        problems.append(f"server saw {len(events)} attempts, the row says retries={retries}")
    if [e.attempt for e in events] != list(range(len(events))):
        problems.append(f"attempt numbers {[e.attempt for e in events]}")
    if len(trace.attempts) != retries + 1:
        problems.append(f"client observed {len(trace.attempts)} attempts for retries={retries}")
    kinds = [_fault_name(e) for e in events]
    verdict = CallVerdict(request.robot_id, request.policy_round, request.stage, "none", kinds, row, problems)
    if not events:
        problems.append("the server logged no attempt of this call")
        return verdict
    last = events[-1]
    verdict.final_kind = _fault_name(last)
    for event in events[:-1]:
        if event.layer != "transport":
            problems.append(f"attempt {event.attempt} met {_fault_name(event)} but was retried")
    fallback = "default" if request.stage == "init" else "previous"
    error = row["error"] or ""
    if last.kind is None or last.layer == "content":
        parsed = True if last.kind is None else bool(last.parsed)
        if row["parsed"] is not parsed:
            problems.append(
                f"parsed={row['parsed']} after {verdict.final_kind}/{last.variant}, expected {parsed}"
            )
        if parsed and (row["fallback"] != "none" or row["error"] is not None):
            problems.append(f"parsed reply recorded fallback={row['fallback']} error={row['error']!r}")
        if not parsed and (row["fallback"] != fallback or not error.startswith("unparseable reply")):
            problems.append(f"unparseable reply recorded fallback={row['fallback']} error={row['error']!r}")
        if row["http_status"] != 200:
            problems.append(f"a completion was delivered but http_status={row['http_status']}")
    else:
        if retries != campaign.max_retries:
            problems.append(
                f"ended on {verdict.final_kind} after {retries} of {campaign.max_retries} retries"
            )
        if row["parsed"] is not False or row["fallback"] != fallback:
            problems.append(f"failed call recorded parsed={row['parsed']} fallback={row['fallback']}")
        want = _expected_error(last)
        if not error.startswith(want):
            problems.append(f"error {error!r} does not name {want!r} ({verdict.final_kind}/{last.variant})")
    if len(trace.sleeps) != retries:
        problems.append(f"{len(trace.sleeps)} waits for {retries} retries")
    for i, (event, slept) in enumerate(zip(events[:-1], trace.sleeps, strict=False)):
        want_s = _expected_wait(campaign, event, i)
        if abs(slept - want_s) > 1e-3:
            problems.append(
                f"waited {slept:.4f} s after {_fault_name(event)}/{event.variant}, expected {want_s:.4f}"
            )
    for attempt in trace.attempts:
        if attempt.seconds > campaign.timeout_s + ATTEMPT_SLACK_S:
            problems.append(
                f"attempt {attempt.attempt} took {attempt.seconds:.2f} s (timeout_s {campaign.timeout_s})"
            )
        if attempt.bytes_read > campaign.max_response_bytes + CHUNK:
            problems.append(f"attempt {attempt.attempt} read {attempt.bytes_read} bytes")
    return verdict


@dataclass
class Report:
    campaign: Campaign
    experiments: int
    seconds: float
    counts: dict[str, Any]
    verdicts: list[CallVerdict]
    crashes: list[str]
    server_errors: list[str]
    rows: list[dict[str, Any]]
    unmatched: list[str]
    max_bytes: int
    max_attempt_s: float
    max_call_s: float
    max_wait_s: float
    waits: int
    honoured_waits: int
    events: list[FaultEvent]
    unsanitized_prompts: int

    @property
    def mismatches(self) -> int:
        return sum(1 for v in self.verdicts if v.problems) + len(self.unmatched) + self.unsanitized_prompts

    @property
    def ok(self) -> bool:
        enough = self.counts["faults"] >= self.campaign.faults
        return enough and not self.crashes and not self.server_errors and self.mismatches == 0


def check(
    campaign: Campaign,
    outcomes: Sequence[ExperimentOutcome],
    counts: dict[str, Any],
    events: Sequence[FaultEvent],
    seconds: float,
) -> Report:
    events_by_key: dict[str, list[FaultEvent]] = defaultdict(list)
    for event in events:
        events_by_key[event.key].append(event)
    for attempts_of_one in events_by_key.values():
        attempts_of_one.sort(key=lambda e: e.attempt)
    verdicts: list[CallVerdict] = []
    unmatched: list[str] = []
    crashes: list[str] = []
    rows: list[dict[str, Any]] = []
    waits = honoured = 0
    for outcome in outcomes:
        crashes += outcome.crashes
        rows += outcome.rows
        by_id = {(r["robot_id"], int(r["round"]), r["stage"]): r for r in outcome.rows}
        if len(by_id) != len(outcome.rows) or len(outcome.calls) != len(outcome.rows):
            unmatched.append(
                f"experiment {outcome.index}: {len(outcome.calls)} calls, {len(outcome.rows)} rows"
            )
        for trace in outcome.calls:
            req = trace.request
            row = by_id.get((req.robot_id, req.policy_round, req.stage))
            if row is None:
                unmatched.append(
                    f"experiment {outcome.index}: no row for {req.robot_id} {req.stage} {req.policy_round}"
                )
                continue
            logged = events_by_key.get(request_key(outcome.config.seed, req.model, req.messages), [])
            verdicts.append(check_call(campaign, trace, row, logged))
            for event, _ in zip(logged[:-1], trace.sleeps, strict=False):
                waits += 1
                honoured += event.retry_after_s is not None
    traces = [t for o in outcomes for t in o.calls]
    attempts = [a for t in traces for a in t.attempts]
    return Report(
        campaign=campaign,
        experiments=len(outcomes),
        seconds=seconds,
        counts=counts,
        verdicts=verdicts,
        crashes=crashes,
        server_errors=list(counts.get("server_error_messages", [])),
        rows=rows,
        unmatched=unmatched,
        max_bytes=max((a.bytes_read for a in attempts), default=0),
        max_attempt_s=max((a.seconds for a in attempts), default=0.0),
        max_call_s=max((t.seconds for t in traces), default=0.0),
        max_wait_s=max((s for t in traces for s in t.sleeps), default=0.0),
        waits=waits,
        honoured_waits=honoured,
        events=list(events),
        unsanitized_prompts=sum(o.unsanitized_prompts for o in outcomes),
    )


# -- the tables ---------------------------------------------------------------------------------
KIND_COLUMNS = ("fault kind", "injected", "calls hit", "calls ended by it", "fallback default",
                "fallback previous", "parsed", "mismatches")  # fmt: skip


def _error_cause(error: str | None) -> str:
    if error is None:
        return "-"
    text = error.split(":", 1)[0]
    return text.split(" after ", 1)[0]


def table(report: Report) -> str:
    c, counts = report.campaign, report.counts
    lines = [" | ".join(KIND_COLUMNS), " | ".join("-" * len(col) for col in KIND_COLUMNS)]
    for kind in (*HOSTILE_KINDS, "none", "total"):
        group = report.verdicts if kind == "total" else [v for v in report.verdicts if v.final_kind == kind]
        hit = len(report.verdicts) if kind == "total" else sum(1 for v in report.verdicts if kind in v.kinds)
        injected = counts["faults"] if kind == "total" else counts["by_kind"].get(kind, 0)
        if kind == "none":
            injected = counts["clean"]
        cells = [
            kind if kind != "none" else "none (clean reply)",
            injected,
            hit,
            len(group),
            sum(1 for v in group if v.row["fallback"] == "default"),
            sum(1 for v in group if v.row["fallback"] == "previous"),
            sum(1 for v in group if v.row["parsed"]),
            sum(1 for v in group if v.problems),
        ]
        lines.append(" | ".join(str(x) for x in cells))
    causes = Counter(_error_cause(r["error"]) for r in report.rows if r["fallback"] != "none")
    fallbacks = Counter(r["fallback"] for r in report.rows)
    exhausted = sum(1 for v in report.verdicts if v.final_kind != "none" and v.row["parsed"] is False
                    and v.row["error"] and not v.row["error"].startswith("unparseable"))  # fmt: skip
    unparseable = sum(1 for r in report.rows if (r["error"] or "").startswith("unparseable"))
    lines += [
        "",
        "fallbacks in llm_calls.jsonl by cause: "
        + (", ".join(f"{cause} {n}" for cause, n in causes.most_common()) or "none"),
        "",
        f"experiments {report.experiments} ({c.config}, N={c.robots}, K={c.rounds}, T_max={c.max_ticks}), "
        f"{report.seconds:.1f} s; plan {c.rates} seed {c.seed}",
        f"calls (llm_calls.jsonl rows) {len(report.rows)}, attempts {counts['requests']}, "
        f"faults injected {counts['faults']} (asked >= {c.faults}), clean attempts {counts['clean']}",
        f"fallbacks {fallbacks.get('default', 0) + fallbacks.get('previous', 0)} "
        f"(default {fallbacks.get('default', 0)}, previous {fallbacks.get('previous', 0)}) = "
        f"calls that exhausted their retries on a transport fault {exhausted} "
        f"+ unparseable replies {unparseable}",
        f"parsed=false rows {sum(1 for r in report.rows if not r['parsed'])}, "
        f"retries {sum(int(r['retries']) for r in report.rows)}",
        f"crashes {len(report.crashes)}, hostile-server errors {len(report.server_errors)}, "
        f"mismatches {report.mismatches}, prompts carrying a control character {report.unsanitized_prompts}",
        f"max bytes read in one attempt {report.max_bytes} "
        f"(cap {c.max_response_bytes} + one {CHUNK}-byte chunk)",
        f"max attempt time {report.max_attempt_s:.3f} s (timeout_s {c.timeout_s}), "
        f"max call time {report.max_call_s:.3f} s",
        f"waits between attempts {report.waits}, {report.honoured_waits} of them a Retry-After; "
        f"longest {report.max_wait_s:.3f} s (max_backoff_s {c.max_backoff_s})",
        "",
        "injected: attempts the server broke that way. calls hit: calls with at least one such attempt.",
        "calls ended by it: the call's last attempt met it (a transport fault there means the retries ran",
        "out; `none`: the last attempt got the normal stub reply). fallback default / previous: those calls'",
        "llm_calls.jsonl rows (SPEC 2: init falls back to DEFAULT_POLICY, a refinement keeps the previous",
        "policy). mismatches: calls whose row, attempts, waits, time or bytes differ from what the server",
        "log prescribes (see the module docstring); must be 0, as must crashes.",
    ]
    return "\n".join(lines)


def problems_text(report: Report, limit: int = 20) -> str:
    lines = [f"mismatch: {v.robot_id} {v.stage} round {v.round} {v.kinds}: {'; '.join(v.problems)}"
             for v in report.verdicts if v.problems]  # fmt: skip
    lines += [f"unmatched: {u}" for u in report.unmatched]
    lines += [f"crash: {c}" for c in report.crashes]
    lines += [f"hostile server error: {e}" for e in report.server_errors]
    return "\n".join(lines[:limit] + ([f"... and {len(lines) - limit} more"] if len(lines) > limit else []))


# -- the campaign -------------------------------------------------------------------------------
def run_campaign(campaign: Campaign, out: Path, emit: Callable[[str], None] = lambda _: None) -> Report:
    """Experiments against one hostile server until it injected `campaign.faults` faults."""
    client_log = logging.getLogger("services.llm_client")
    level = client_log.level
    client_log.setLevel(logging.ERROR)  # thousands of warnings; restored after (a caller's logs)
    try:
        return _run_campaign(campaign, out, emit)
    finally:
        client_log.setLevel(level)


def _run_campaign(campaign: Campaign, out: Path, emit: Callable[[str], None]) -> Report:
    out.mkdir(parents=True, exist_ok=True)
    outcomes: list[ExperimentOutcome] = []
    start = time.monotonic()
    stop = threading.Event()
    with HostileProcess(campaign, out / "hostile-llm.log") as server:

        def enough() -> bool:
            late = time.monotonic() - start > campaign.deadline_s
            return late or server.counts()["faults"] >= campaign.faults

        def job(index: int) -> ExperimentOutcome | None:
            if stop.is_set() or enough():
                stop.set()
                return None
            outcome = run_one(campaign, index, server.base_url, out)
            counts = server.counts()
            emit(f"experiment {index}: {len(outcome.calls)} calls, {outcome.seconds:.1f} s; "
                 f"{counts['faults']} faults injected so far")  # fmt: skip
            return outcome

        with ThreadPoolExecutor(max_workers=campaign.jobs, thread_name_prefix="experiment") as pool:
            for outcome in pool.map(job, range(campaign.max_experiments)):
                if outcome is not None:
                    outcomes.append(outcome)
        report = check(campaign, outcomes, server.counts(), server.events(), time.monotonic() - start)
    return report


def report_document(report: Report) -> dict[str, Any]:
    verdicts: Iterable[CallVerdict] = report.verdicts
    return {
        "campaign": report.campaign.__dict__,
        "server": report.counts,
        "experiments": report.experiments,
        "seconds": report.seconds,
        "crashes": report.crashes,
        "server_errors": report.server_errors,
        "mismatches": [
            {
                "robot_id": v.robot_id,
                "stage": v.stage,
                "round": v.round,
                "kinds": v.kinds,
                "problems": v.problems,
            }
            for v in verdicts
            if v.problems
        ],
        "unmatched": report.unmatched,
        "max_bytes_read": report.max_bytes,
        "max_attempt_s": report.max_attempt_s,
        "max_call_s": report.max_call_s,
        "max_wait_s": report.max_wait_s,
        "ok": report.ok,
    }


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--faults", type=click.IntRange(min=1), default=1000, show_default=True,
              help="Stop once the hostile server injected this many faults.")  # fmt: skip
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Seeds the fault plan and the experiments."
)
@click.option(
    "--rates", default=Campaign.rates, show_default=True, help="Fault plan: KIND=RATE,... or all=RATE."
)
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Campaign directory [runs/llm-faults-s<seed>].")  # fmt: skip
@click.option("--config", default=Campaign.config, show_default=True, help="Preset of every experiment.")
@click.option("--robots", type=click.IntRange(min=1, max=64), default=Campaign.robots, show_default=True)
@click.option("--rounds", type=click.IntRange(min=1), default=Campaign.rounds, show_default=True)
@click.option("--max-ticks", type=click.IntRange(min=1), default=Campaign.max_ticks, show_default=True)
@click.option("--jobs", type=click.IntRange(min=1), default=Campaign.jobs, show_default=True,
              help="Experiments at once (threads: most of their time is waiting on the server).")  # fmt: skip
@click.option("--deadline", "deadline_s", type=float, default=Campaign.deadline_s, show_default=True,
              help="Start no experiment after this many seconds.")  # fmt: skip
@click.option("--timeout-s", type=float, default=Campaign.timeout_s, show_default=True,
              help="The client's per-attempt time cap.")  # fmt: skip
def main(faults: int, seed: int, rates: str, out: Path | None, config: str, robots: int, rounds: int,
         max_ticks: int, jobs: int, deadline_s: float, timeout_s: float) -> None:  # fmt: skip
    """Hostile LLM replies at volume: print the fault table; exit 1 on a crash or a mismatch."""
    campaign = Campaign(
        faults=faults, seed=seed, rates=rates, config=config, robots=robots, rounds=rounds,
        max_ticks=max_ticks, jobs=jobs, deadline_s=deadline_s, timeout_s=timeout_s,
        stall_s=max(3.0, 3 * timeout_s),
    )  # fmt: skip
    out = out or Path("runs") / f"llm-faults-s{seed}"
    report = run_campaign(campaign, out, emit=lambda line: click.echo(line, err=True))
    text = table(report)
    (out / "table.txt").write_text(text + "\n", encoding="utf-8")
    (out / "llm_faults.json").write_text(json.dumps(report_document(report), indent=1), encoding="utf-8")
    click.echo(text)
    if not report.ok:
        click.echo("\n" + problems_text(report), err=True)
    sys.exit(0 if report.ok else 1)


if __name__ == "__main__":
    main()
