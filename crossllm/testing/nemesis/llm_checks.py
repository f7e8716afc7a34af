"""The LLM fault campaign's checker: every llm_calls.jsonl row held to the attempts the hostile server
logged for its request (see llm_faults.py's docstring for the rules), and the tables of the result."""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from crossllm.testing.hostile import (
    CHUNK,
    HOSTILE_KINDS,
    STATUS_5XX,
    FaultEvent,
    request_key,
)
from crossllm.testing.nemesis.llm_workload import CallTrace, Campaign, ExperimentOutcome

ATTEMPT_SLACK_S = 0.5
"""Scheduling slack allowed on top of timeout_s for one attempt (two busy cores)."""

# What the error of a call that ended on a transport fault must start with.
EXPECTED_ERROR: Mapping[str, str] = {
    "timeout": "timeout", "reset": "connection error", "http_429": "HTTP 429", "truncated": "malformed",
    "huge_body": "response too large", "dribble": "timeout", "non_utf8": "malformed", "nan": "malformed",
    "deep": "malformed", "not_policy": "malformed",
}  # fmt: skip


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
