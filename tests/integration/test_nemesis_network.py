"""The nemesis' network faults, each once against a short distributed run through the fault proxy.

One uninterrupted run is the reference; then one run per network kind (`NET_KINDS`), its router
owned by the harness and the fault proxy in front of it: delay on every connection, a partition of
one robot shorter and longer than the Zenoh lease, a partition of everyone, a reset of one robot's
connection. Each must complete with exports equal to the reference's and leave no process behind.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from crossllm.testing.nemesis import Fault, RunResult, Workload, check_against, run_line, run_workload
from crossllm.testing.nemesis.netfaults import NET_KINDS
from tests.helpers import REPO, run_logs

WORKLOAD = Workload(rounds=4, max_ticks=40, seed=3)
DEADLINE_S = 120.0  # the fault's hold is added by run_workload
NETWORK = [  # (kind, timing, round, delay s, robot slot)
    Fault(0, "delay:all", "tick", 2, 0.05),
    Fault(1, "partition:robot", "tick", 2, 0.05, 1),
    Fault(2, "partition-long:robot", "tick", 2, 0.05, 2),
    Fault(3, "partition:all", "boundary", 2),
    Fault(4, "reset:robot", "tick", 3, 0.05, 0),
]


def test_every_network_kind_is_tested() -> None:
    assert sorted(f.kind for f in NETWORK) == sorted(NET_KINDS)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    run_id = f"net-ref-{os.getpid()}"
    result = run_workload(WORKLOAD, run_id, tmp_path_factory.mktemp("network") / "ref", None, 60.0)
    assert result.completed and not result.orphans, run_line(result)
    return result


@pytest.mark.parametrize("fault", NETWORK, ids=[f.kind for f in NETWORK])
def test_a_network_fault_changes_no_row(fault: Fault, reference: RunResult, tmp_path: Path) -> None:
    result = run_workload(WORKLOAD, f"net-f{fault.index}-{os.getpid()}", tmp_path, fault, DEADLINE_S)
    check_against(result, reference)
    report = run_line(result) + "".join(f"\n  {e}" for d in result.files for e in d.examples)
    print(report)
    assert result.injected, report
    assert result.completed, report + run_logs(tmp_path)
    assert not result.orphans, report
    assert all(d.ok for d in result.files), report
    assert result.recover_s is not None, report
    world = (tmp_path / "logs" / "world.log").read_text()
    if fault.kind == "partition-long:robot":  # past the lease: the session really dropped and came back
        robot = WORKLOAD.robot_ids[fault.slot]
        assert f"robot/{robot} disappeared" in world and f"robot/{robot} is back" in world, report
        assert "0 opened after" not in result.detail, report
    if fault.kind == "reset:robot":  # the robot re-connected through the proxy
        assert "0 opened after" not in result.detail, report
    if fault.kind in ("partition:robot", "partition:all", "delay:all"):  # within the lease: nobody left
        assert "disappeared" not in world, report


def test_the_suite_command_runs_a_network_kind(tmp_path: Path) -> None:
    """`python -m crossllm.testing.nemesis --kinds reset:robot --faults 1`, as the docs show it."""
    out = tmp_path / "suite"
    argv = [sys.executable, "-m", "crossllm.testing.nemesis", "--kinds", "reset:robot", "--faults", "1",
            "--seed", "3", "--out", str(out)]  # fmt: skip
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "reset:robot | 1 | 1 | 1 | 0 | 0 | 0" in done.stdout, done.stdout
    doc = json.loads((out / "nemesis.json").read_text())
    assert [r["fault"]["kind"] for r in doc["runs"]] == ["reset:robot"]
