"""Reproducibility, baselines and ablations: provenance, replay without an LLM, token budget,
the RL-only baseline and the single-factor presets."""

from __future__ import annotations

import asyncio
import json
import subprocess
from pathlib import Path

import pytest

from services.in_memory import run_in_memory
from services.run_dir import write_run
from shared.config import ABLATIONS, PRESETS, resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import BUDGET_ERROR, StubPolicyWriter
from tests.helpers import run_cli


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return run_cli(*args, timeout=300)


def _jsonl(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_config_json_records_provenance_without_secrets(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MY_SECRET_KEY", "sk-do-not-leak")
    cfg = resolve_config("C3", overrides=[("rounds", 1), ("max_ticks", 200)])
    write_run(tmp_path, run_experiment(cfg, StubPolicyWriter(cfg.seed), "prov"))
    prov = json.loads((tmp_path / "config.json").read_text())["provenance"]
    assert set(prov) == {"code", "python", "packages", "robots", "seeds"}
    assert prov["packages"]["numpy"] and prov["packages"]["torch"].startswith("2.13.0")
    assert [r["model"] for r in prov["robots"]] == [
        "Llama-3.3-70B-Instruct",
        "Phi-4",
        "Llama-3.1-70B-Instruct",
    ]
    assert prov["robots"][1]["seed_sequence"] == [0, 1] and prov["seeds"]["master"] == 0
    http = resolve_config(
        "C3",
        overrides=[("llm.backend", "http"),
                   ("llm.endpoint", {"base_url": "http://127.0.0.1:9/v1", "api_key_env": "MY_SECRET_KEY"})],
    )  # fmt: skip
    from services.provenance import provenance

    text = json.dumps(provenance(http))
    assert "MY_SECRET_KEY" in text and "sk-do-not-leak" not in text and "127.0.0.1:9" in text


def test_replay_reproduces_a_run_exactly_with_no_llm(tmp_path: Path) -> None:
    run = _cli("run", "--config", "C4", "--rounds", "4", "--max-ticks", "400", "--in-process", "-q",
               "--stub-faults", "all=0.3", "--out", str(tmp_path / "orig"))  # fmt: skip
    assert run.returncode == 0, run.stderr
    replayed = _cli("run", "--replay-llm", str(tmp_path / "orig"), "--out", str(tmp_path / "again"))
    assert replayed.returncode == 0, replayed.stderr
    assert "12 LLM replies replayed, records and ticks identical" in replayed.stdout
    for name in ("records.csv", "ticks.csv", "llm_transcripts.jsonl"):
        assert (tmp_path / "orig" / name).read_bytes() == (tmp_path / "again" / name).read_bytes()


def test_replay_refuses_a_run_whose_prompts_changed(tmp_path: Path) -> None:
    cfg = resolve_config("C3", overrides=[("rounds", 3), ("max_ticks", 300)])
    write_run(tmp_path / "orig", run_experiment(cfg, StubPolicyWriter(cfg.seed), "orig"))
    path = tmp_path / "orig" / "llm_transcripts.jsonl"
    rows = _jsonl(path)
    rows[4]["messages"][1]["content"] += " (edited)"  # type: ignore[index]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    replayed = _cli("run", "--replay-llm", str(tmp_path / "orig"), "--out", str(tmp_path / "again"))
    assert replayed.returncode == 1
    assert "message 1 differs from the recorded prompt" in replayed.stderr


def test_token_budget_stops_calls_and_the_robots_fall_back(tmp_path: Path) -> None:
    # the init boundary spends roughly 3 x 900 tokens: a budget of 3000 allows the next boundary
    # only if the first spent less; from then on every call is refused and falls back
    cfg = resolve_config("C4", overrides=[("rounds", 5), ("max_ticks", 300), ("llm.token_budget", 3000)])
    result = run_experiment(cfg, StubPolicyWriter(cfg.seed), "budget")
    write_run(tmp_path / "inproc", result)
    calls = _jsonl(tmp_path / "inproc" / "llm_calls.jsonl")
    refused = [c for c in calls if c["error"] and BUDGET_ERROR in str(c["error"])]
    made = [c for c in calls if not c["error"]]
    assert made and refused and len(made) + len(refused) == 15
    spent_before_refusal = sum(int(c["prompt_tokens"]) + int(c["completion_tokens"]) for c in made)  # type: ignore[call-overload]
    assert spent_before_refusal >= 3000  # calls stop only once the budget is spent
    assert all(c["fallback"] == "previous" and c["prompt_tokens"] is None for c in refused)
    # the services honour the same budget the same way
    asyncio.run(run_in_memory(cfg, "budget", tmp_path / "bus"))
    for name in ("records.csv", "ticks.csv", "llm_calls.jsonl"):
        assert (tmp_path / "bus" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name


def test_rl_only_baseline_makes_no_llm_call(tmp_path: Path) -> None:
    cfg = resolve_config("RL-only", overrides=[("rounds", 4), ("max_ticks", 300)])
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), "rl"))
    assert (tmp_path / "inproc" / "llm_calls.jsonl").read_text() == ""
    records = (tmp_path / "inproc" / "records.csv").read_text().splitlines()[1:]
    assert len(records) == 12 and all(",default," in line for line in records)
    asyncio.run(run_in_memory(cfg, "rl", tmp_path / "bus"))
    for name in ("records.csv", "ticks.csv"):
        assert (tmp_path / "bus" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes()


@pytest.mark.parametrize("name", ABLATIONS)
def test_each_ablation_changes_one_factor_of_c4_and_runs(name: str) -> None:
    base, variant = resolve_config("C4").model_dump(), resolve_config(name).model_dump()
    changed = {k for k in base if k != "config" and base[k] != variant[k]}
    assert len(changed) <= 1, changed  # C4-ucb-c1.4 equals C4 itself: the sensitivity reference
    assert len(changed) == 1 or name == "C4-ucb-c1.4"
    cfg = resolve_config(name, overrides=[("rounds", 2), ("max_ticks", 200)])
    assert len(run_experiment(cfg, StubPolicyWriter(cfg.seed), "abl").records) == 6


def test_presets_are_not_mutated_by_overrides() -> None:
    before = json.dumps(PRESETS["RL-only"], sort_keys=True, default=str)
    resolve_config("RL-only", overrides=[("llm.stub_faults", "all=0.5")])
    assert json.dumps(PRESETS["RL-only"], sort_keys=True, default=str) == before


@pytest.mark.parametrize(
    ("text", "action"),
    [('{"action": "TURN_ONLY"}', "TURN_ONLY"), ("```json\n{'action': 'forward_small'}\n```", "FORWARD_SMALL"),
     ("I would go TURN_AND_FORWARD_SMALL here.", "TURN_AND_FORWARD_SMALL"), ("FORWARD", "FORWARD"),
     ('{"action": "JUMP"}', None), ("no idea", None), ("", None), (None, None)],
)  # fmt: skip
def test_tick_replies_name_one_action(text: str | None, action: str | None) -> None:
    from shared.control.tick_llm import parse_tick_reply

    parsed = parse_tick_reply(text)
    assert (parsed.value if parsed else None) == action


def test_llm_per_tick_baseline_counts_and_caps_calls(tmp_path: Path) -> None:
    cfg = resolve_config(
        "LLM-per-tick", overrides=[("rounds", 3), ("max_ticks", 300), ("llm.tick_call_cap", 25)]
    )
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), "tick"))
    calls = _jsonl(tmp_path / "inproc" / "llm_calls.jsonl")
    ticks = (tmp_path / "inproc" / "ticks.csv").read_text().splitlines()[1:]
    tick_calls = [c for c in calls if c["stage"] == "tick"]
    assert len([c for c in calls if c["stage"] != "tick"]) == 9  # still K boundary calls per robot
    assert len(tick_calls) == len(ticks)  # one tick-level entry per executed action
    for rid in ("r1", "r2", "r3"):
        mine = [c for c in tick_calls if c["robot_id"] == rid]
        made = [c for c in mine if c["error"] != "tick call cap reached"]
        assert len(made) == min(25, len(mine))  # capped per robot
        assert all(c["fallback"] == "rule" for c in mine[25:])
    # the services and a replay without any LLM give the same run
    asyncio.run(run_in_memory(cfg, "tick", tmp_path / "bus"))
    for name in ("records.csv", "ticks.csv", "llm_calls.jsonl"):
        assert (tmp_path / "bus" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    replayed = _cli("run", "--replay-llm", str(tmp_path / "inproc"), "--out", str(tmp_path / "again"))
    assert replayed.returncode == 0 and "identical" in replayed.stdout, replayed.stderr
