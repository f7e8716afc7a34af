"""C4-obstacles and C4-hetero (issue #11) in-process and as real processes over Zenoh: identical
exports, accepted by the independent oracle, which in turn rejects the same rows under the wrong
world (obstacles or noise removed from config.json)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from crossllm.launch import launch_distributed
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import pids_with_env
from tests.oracle import check_run

RunIds = Callable[[str], str]


def _retell(src: Path, dst: Path, change: Callable[[dict[str, object]], None]) -> Path:
    """A copy of a run directory whose config.json says something else."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("checkpoints", "metrics.sqlite*"))
    cfg = json.loads((dst / "config.json").read_text())
    change(cfg)
    (dst / "config.json").write_text(json.dumps(cfg))
    return dst


@pytest.mark.parametrize("preset", ["C4-obstacles", "C4-hetero"])
def test_variant_runs_distributed_exactly_as_in_process(
    preset: str, tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id(preset.lower())
    cfg = resolve_config(preset, overrides=[("rounds", 3), ("max_ticks", 250), ("seed", 4)])
    launch_distributed(cfg, run_id, tmp_path / "dist", zenoh_router, timeout_s=300)
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv", "summary.json", "config.json"):
        assert (tmp_path / "dist" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    verdict = check_run(tmp_path / "dist")
    assert not verdict.problems, verdict.text()
    assert verdict.checked["tick rows"] > 100
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")

    if preset == "C4-obstacles":
        # the same rows in an open world: some robot walked into where a block is, or was stopped
        # by nothing -> the oracle's motion differs
        def open_world(c: dict[str, object]) -> None:
            c["world"] = {**c["world"], "obstacles": []}  # type: ignore[dict-item]

        wrong = check_run(_retell(tmp_path / "dist", tmp_path / "open", open_world))
        assert any("next pose" in p for p in wrong.problems), wrong.text()
    else:
        # without r3's noise the executed poses are not the commanded ones; without r2's platform
        # its lower bound is 20, not 60
        def no_platforms(c: dict[str, object]) -> None:
            for slot in c["roster"]:  # type: ignore[attr-defined]
                slot["platform"] = None

        wrong = check_run(_retell(tmp_path / "dist", tmp_path / "paper", no_platforms))
        assert any("r3" in p and "next pose" in p for p in wrong.problems), wrong.text()
        assert any("r2" in p and "lower_bound = 60, oracle L = 20" in p for p in wrong.problems), wrong.text()
        records = (tmp_path / "dist" / "records.csv").read_text().splitlines()
        assert all(",60," in line for line in records[1:] if ",r2," in line)  # L = ceil(59.55 / 1.0)


def test_the_cli_lists_and_shows_the_variants() -> None:
    import subprocess
    import sys

    def cli(*args: str) -> str:
        done = subprocess.run(
            [sys.executable, "-m", "crossllm", *args], capture_output=True, text=True, timeout=60
        )
        assert done.returncode == 0, done.stderr
        return done.stdout

    names = [line.split(":")[0] for line in cli("presets").splitlines()]
    assert {"C4-obstacles", "C4-hetero"} <= set(names)
    shown = json.loads(cli("config", "--config", "C4-obstacles"))
    assert shown["world"]["obstacles"][0] == {"x0": 42, "y0": 32, "x1": 46, "y1": 36}
    assert [s["heading"] for s in shown["roster"]] == [310.9, 229.1, 130.9]
    hetero = json.loads(cli("config", "--config", "C4-hetero"))
    assert hetero["roster"][1]["platform"] == {"max_step": 1.0, "max_turn_deg": 30.0, "step_noise": 0.0,
                                               "turn_noise_deg": 0.0}  # fmt: skip
