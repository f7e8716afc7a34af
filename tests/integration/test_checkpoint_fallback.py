"""A real run resumed past damaged checkpoints (issue #21 item 3), as a user would meet it.

`crossllm run` (distributed, stub LLM, real processes over real Zenoh) is stopped with Ctrl-C at
a round commit (exit 3); r2's newest checkpoint is truncated, or its two newest are bit-flipped;
`crossllm run --resume DIR` exits 0 with the exports of an uninterrupted run of the same seed,
and r2's log names the bad files and why. Before issue #21 the robot crashed on a
`zipfile.BadZipFile` five times, 30 s apart, and the resume failed after 161 s.
"""

from __future__ import annotations

import json
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import pids_of_run, run_cli
from tests.integration.test_supervision import crossllm_run, stderr_of, wait_until_running

ROUNDS, TICKS, SEED = 14, 30, 5
RESUME_S = 90.0  # a bound for the resumed run (about 10 s here; the failure took 161 s before)


def _calls(path: Path, http_status: int | None) -> list[dict[str, Any]]:
    """llm_calls.jsonl without latency_ms (a wall-clock measurement) and http_status, once checked
    (200 over the stub's HTTP, none in process)."""
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    for row in rows:
        del row["latency_ms"]
        assert row.pop("http_status") == http_status, row
    return rows


def _stopped_run(tmp_path: Path, router: str, run_id: str) -> Path:
    out = tmp_path / "run"
    size = ["--rounds", str(ROUNDS), "--max-ticks", str(TICKS), "--seed", str(SEED)]
    with crossllm_run(out, run_id, router, "--config", "C4", *size) as proc:
        wait_until_running(proc, out, round_=2)
        proc.send_signal(signal.SIGINT)  # Ctrl-C once: stop at the next commit
        assert proc.wait(120) == 3, stderr_of(out, run_id)
    assert not pids_of_run(run_id)
    return out


def _newest(where: Path, n: int) -> list[Path]:
    def index(path: Path) -> int:
        stage, k = path.stem.split("-")
        return 2 * int(k) - (stage == "policy")

    return sorted(where.glob("*.ckpt"), key=index)[-n:]


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])


def _flip(path: Path) -> None:
    blob = bytearray(path.read_bytes())
    blob[len(blob) * 2 // 3] ^= 0x04
    path.write_bytes(bytes(blob))


@pytest.mark.parametrize(
    ("damaged", "damage"), [(1, _truncate), (2, _flip)], ids=["truncated-newest", "two-flipped"]
)
def test_a_resume_past_damaged_checkpoints_gives_the_uninterrupted_runs_exports(
    tmp_path: Path, zenoh_router: str, unique_run_id: Callable[[str], str], damaged: int,
    damage: Callable[[Path], None],
) -> None:  # fmt: skip
    run_id = unique_run_id("damaged")
    out = _stopped_run(tmp_path, zenoh_router, run_id)
    bad = _newest(out / "checkpoints" / run_id / "r2", damaged)
    for path in bad:
        damage(path)
    started = time.monotonic()
    resumed = run_cli("run", "--resume", str(out), "--endpoint", zenoh_router, "--no-report", timeout=300)
    took = time.monotonic() - started
    assert resumed.returncode == 0, resumed.stderr
    print(f"resume past {damaged} damaged checkpoint(s): {took:.1f} s")
    assert took < RESUME_S
    robot_log = (out / "logs" / "robot-r2.log").read_text(errors="replace")
    for path in bad:
        assert f"checkpoint {path} is unusable (" in robot_log, robot_log[-3000:]
        assert path.with_name(path.name + ".bad").exists() and not path.exists()
    world_log = (out / "logs" / "world.log").read_text(errors="replace")
    assert ("rolls back to the start of round" in world_log) == (damaged == 2)  # the oldest: a round start
    cfg = resolve_config("C4", overrides=[("rounds", ROUNDS), ("max_ticks", TICKS), ("seed", SEED)])
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    for name in ("records.csv", "ticks.csv", "llm_transcripts.jsonl"):
        assert (out / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    assert _calls(out / "llm_calls.jsonl", 200) == _calls(tmp_path / "inproc" / "llm_calls.jsonl", None)
    assert not pids_of_run(run_id)
    rejections = out / "rejections.json"  # the replayed rows are re-sent ones to metrics, not conflicts
    assert not rejections.exists() or '"conflict"' not in rejections.read_text(), rejections.read_text()


def test_a_resume_with_every_checkpoint_of_a_robot_damaged_fails_naming_the_files(
    tmp_path: Path, zenoh_router: str, unique_run_id: Callable[[str], str]
) -> None:
    """Nothing of r2 loads: the resume exits 1 with one message naming the files set aside (the
    world exits 5 on it, which the launcher does not restart), never a crash loop nor a traceback
    of the robot."""
    run_id = unique_run_id("all-damaged")
    out = _stopped_run(tmp_path, zenoh_router, run_id)
    where = out / "checkpoints" / run_id / "r2"
    names = sorted(p.name for p in where.glob("*.ckpt"))
    assert len(names) == 6  # KEEP_CHECKPOINTS
    for name in names:
        _truncate(where / name)
    resumed = run_cli("run", "--resume", str(out), "--endpoint", zenoh_router, "--no-report", timeout=400)
    assert resumed.returncode == 1, resumed.stderr
    # no crash loop: the services that saw the world fail first may have one restart scheduled
    assert not re.search(r"restart [2-9]/", resumed.stderr), resumed.stderr
    assert "world stopped the run (exit 5: a failure no restart mends; not restarted)" in resumed.stderr
    bad = ", ".join(f"{name}.bad" for name in names)
    assert "r2 has no usable checkpoint to resume from (needed: round " in resumed.stderr, resumed.stderr
    assert f"set aside as unusable: {bad} (see its log for why)" in resumed.stderr, resumed.stderr
    robot_log = (out / "logs" / "robot-r2.log").read_text(errors="replace")
    assert "Traceback" not in robot_log and "BadZipFile" not in robot_log, robot_log[-3000:]
    assert not pids_of_run(run_id)
