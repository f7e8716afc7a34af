"""The LLM fault campaign (issue #9, item 3): hostile LLM replies at volume.

    python -m crossllm.testing.nemesis.llm_faults --faults 1000 --seed 0 --out runs/llm-faults-s0

Workload: short in-process experiments (C3 by default: the board, UCB and the paper's LLM schedule,
no DQN to wait for) whose every robot calls the hostile server (`crossllm.testing.hostile_server`)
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
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import click

from crossllm.testing.nemesis.llm_checks import CallVerdict, Report, check, problems_text, table
from crossllm.testing.nemesis.llm_workload import Campaign, ExperimentOutcome, HostileProcess, run_one
from services.options import CONTEXT

__all__ = ["Campaign", "Report", "check", "main", "problems_text", "report_document", "run_campaign", "table"]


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


@click.command(context_settings=CONTEXT)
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
