"""`crossllm run --replay-llm RUN_DIR`: a recorded run re-executed with no LLM at all."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.run_dir import write_run
from shared.config import ConfigError, resolve_config
from shared.experiment import run_experiment
from shared.llm.recorded import RecordedPolicyWriter, RecordingMismatch


@dataclass(frozen=True)
class ReplayOutcome:
    source: Path
    target: Path
    identical: dict[str, bool]  # export file -> byte-identical to the recording
    calls_replayed: int


def recorded_runs(run_dir: Path) -> list[Path]:
    """The run directory itself, or the configuration directories inside it (`--config all`)."""
    if (run_dir / "config.json").is_file():
        return [run_dir]
    runs = sorted(p.parent for p in run_dir.glob("*/config.json"))
    if not runs:
        raise FileNotFoundError(
            f"{run_dir}: no config.json here or in its subdirectories: not a run directory"
        )
    return runs


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; the run cannot be replayed without its LLM transcripts")
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def replay(source: Path, target: Path) -> ReplayOutcome:
    config = json.loads((source / "config.json").read_text(encoding="utf-8"))
    run_id = config.pop("run_id")
    config.pop("provenance", None)
    cfg = resolve_config(file_values=config, where=str(source / "config.json"))
    writer = RecordedPolicyWriter.from_rows(
        _jsonl(source / "llm_transcripts.jsonl"), _jsonl(source / "llm_calls.jsonl")
    )
    write_run(target, run_experiment(cfg, writer, run_id))
    identical = {
        name: (source / name).read_bytes() == (target / name).read_bytes()
        for name in ("records.csv", "ticks.csv")
    }
    return ReplayOutcome(source, target, identical, len(writer.used))


def replay_all(
    replay_dir: Path, out: Path | None, say: Callable[[str], None], warn: Callable[[str], None]
) -> bool:
    """Replay every recorded run in `replay_dir` (`recorded_runs`; FileNotFoundError when it holds
    none) into `out` [replay_dir/replay], a subdirectory each when there are several; `say` gets a
    line per run, `warn` each run that could not be replayed. True when every replay reproduced its
    records and ticks byte for byte."""
    sources = recorded_runs(replay_dir)
    target_root = out or replay_dir / "replay"
    ok = True
    for source in sources:
        target = target_root / source.name if len(sources) > 1 else target_root
        try:
            outcome = replay(source, target)
        except (RecordingMismatch, FileNotFoundError, ConfigError) as exc:
            warn(f"{source}: replay failed: {exc}")
            ok = False
            continue
        same = all(outcome.identical.values())
        ok = ok and same
        verdict = (
            "identical"
            if same
            else "DIFFERENT: " + ", ".join(k for k, v in outcome.identical.items() if not v)
        )
        replayed = f"{outcome.calls_replayed} LLM replies replayed"
        say(f"{source} -> {target}: {replayed}, records and ticks {verdict}")
    return ok
