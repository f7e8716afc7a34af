"""The LLM fault campaign, small (issue #9, item 3): >= 200 hostile faults across every kind, 0
crashes, every fallback accounted for in llm_calls.jsonl.

The campaign's own checker matches each call to the server's log; this test recounts the headline
numbers a second way, from the exported files (llm_calls.jsonl, llm_transcripts.jsonl, config.json)
and the server's event log alone.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

from crossllm.testing.hostile import CHUNK, HOSTILE_KINDS, FaultEvent, request_key
from crossllm.testing.nemesis.llm_faults import Campaign, Report, run_campaign, table

CAMPAIGN = Campaign(faults=200, seed=7, robots=4, rounds=6, max_ticks=20, jobs=3, deadline_s=150.0)


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Report, Path]:
    out = tmp_path_factory.mktemp("llm-faults")
    return run_campaign(CAMPAIGN, out), out


def _jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


def _exported_calls(out: Path) -> list[tuple[dict[str, Any], str]]:
    """Every llm_calls.jsonl row of the campaign with its request key (from the transcript)."""
    calls = []
    for run_dir in sorted(p for p in out.iterdir() if p.is_dir()):
        seed = json.loads((run_dir / "config.json").read_text())["seed"]
        rows = _jsonl(run_dir / "llm_calls.jsonl")
        transcripts = _jsonl(run_dir / "llm_transcripts.jsonl")
        assert len(rows) == len(transcripts)
        for row, transcript in zip(rows, transcripts, strict=True):
            assert (row["robot_id"], row["round"]) == (transcript["robot_id"], transcript["round"])
            calls.append((row, request_key(seed, row["model"], transcript["messages"])))
    return calls


def test_no_crash_no_mismatch_and_enough_faults_of_every_kind(report: tuple[Report, Path]) -> None:
    result, _ = report
    assert result.crashes == [] and result.server_errors == []
    assert result.mismatches == 0, [v.problems for v in result.verdicts if v.problems][:5]
    assert result.counts["faults"] >= 200
    assert all(result.counts["by_kind"][kind] >= 3 for kind in HOSTILE_KINDS), result.counts["by_kind"]
    assert result.ok
    text = table(result)
    assert "crashes 0, hostile-server errors 0, mismatches 0" in text


def test_every_fallback_is_a_call_that_ran_out_of_retries_or_an_unparseable_reply(
    report: tuple[Report, Path],
) -> None:
    result, out = report
    events: dict[str, list[FaultEvent]] = defaultdict(list)
    for event in result.events:
        events[event.key].append(event)
    calls = _exported_calls(out)
    assert len(calls) == len(result.rows) == 4 * 6 * result.experiments
    exhausted = unparseable = 0
    for row, key in calls:
        attempts = sorted(events[key], key=lambda e: e.attempt)
        assert len(attempts) == row["retries"] + 1  # no attempt lost, none invented
        last = attempts[-1]
        if last.layer == "transport":
            assert len(attempts) == CAMPAIGN.max_retries + 1 and all(e.layer == "transport" for e in attempts)
            exhausted += 1
        elif last.layer == "content" and last.parsed is False:
            unparseable += 1
    fallbacks = [row for row, _ in calls if row["fallback"] != "none"]
    assert exhausted > 10 and unparseable > 5  # the campaign exercised both
    assert len(fallbacks) == exhausted + unparseable
    assert all(not row["parsed"] for row in fallbacks)
    assert all(row["error"] for row in fallbacks)
    assert sum(row["error"].startswith("unparseable reply") for row in fallbacks) == unparseable
    stage_fallback = {"init": "default", "refine": "previous"}
    assert all(row["fallback"] == stage_fallback[row["stage"]] for row in fallbacks)
    assert sum(not row["parsed"] for row, _ in calls) == len(fallbacks)  # parsed=false <=> a fallback


def test_bytes_time_and_waits_stay_within_the_caps(report: tuple[Report, Path]) -> None:
    result, _ = report
    assert result.max_bytes <= CAMPAIGN.max_response_bytes + CHUNK
    assert result.max_bytes > CAMPAIGN.max_response_bytes // 2  # a 10 MB body was met, and cut
    assert result.max_attempt_s < CAMPAIGN.timeout_s + 0.5
    assert result.max_attempt_s >= CAMPAIGN.timeout_s  # a stall or a dribble was met, and cut
    assert result.max_wait_s <= CAMPAIGN.max_backoff_s
    assert result.honoured_waits > 0
    budget = (CAMPAIGN.max_retries + 1) * (
        CAMPAIGN.timeout_s + 0.5
    ) + CAMPAIGN.max_retries * CAMPAIGN.max_backoff_s
    assert result.max_call_s < budget
    assert result.unsanitized_prompts == 0
