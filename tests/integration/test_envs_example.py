"""examples/train_sb3_dqn.py runs end to end with a small budget and reports before/after numbers."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.helpers import REPO

EXAMPLE = REPO / "examples" / "train_sb3_dqn.py"
SMALL = ("--steps", "500", "--eval-episodes", "4")


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(EXAMPLE), *args], capture_output=True, text=True, timeout=120, cwd=REPO
    )


def test_example_trains_and_reports_before_and_after() -> None:
    out = _run(*SMALL, "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["steps"] == 500 and report["train_s"] > 0
    for name in ("before", "after", "rule"):
        r = report[name]
        assert 0.0 <= r["success_rate"] <= 1.0, name
        assert 1.0 <= r["mean_length"] <= 200.0, name  # finish ticks, T_max = 200 on a timeout
    # the paper's regional rule under DEFAULT_POLICY reaches the goal from every evaluation start
    # (it turns toward the goal every tick it is misaligned; 200 ticks cover any start)
    assert report["rule"]["success_rate"] == 1.0

    # the text report of a second run prints the same numbers: training and evaluation are seeded
    text = _run(*SMALL)
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    assert lines[0].startswith("SB3 DQN on GoalNavEnv") and "500 steps" in lines[0]
    for name, key in (("before", "before"), ("after", "after"), ("regional rule", "rule")):
        r = report[key]
        expected = f"{name}: success rate {r['success_rate']:.2f}, mean episode length {r['mean_length']:.1f}"
        assert expected in [line.strip() for line in lines], text.stdout


def test_example_refuses_bad_arguments() -> None:
    bad = _run("--steps", "0")
    assert bad.returncode == 2 and "--steps and --eval-episodes must be at least 1" in bad.stderr
