"""The nemesis' edge faults, each once against a short distributed run (issue #21).

One uninterrupted run is the reference; then one run per edge kind (`EDGE_KINDS`): a forged board
raced against the real one, an outside stop, a second launcher on the run's directory, a corrupt
checkpoint under a resume, a robot frozen past the vanish timeout, a full disk. Each must complete
with exports equal to the reference's, pass its kind's own check (`RunResult.problems`: the
forgeries counted unsigned, the stop refused, the second launcher refused naming the owner, the
stop at a commit and the full disk's exit codes, restarts of the frozen robot only) and leave no
process behind.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from crossllm.testing.nemesis import Fault, RunResult, Workload, check_against, run_line, run_workload
from crossllm.testing.nemesis.edges import EDGE_KINDS

WORKLOAD = Workload(rounds=4, max_ticks=40, seed=3)
DEADLINE_S = 120.0  # each kind's own extra time is added by run_workload
EDGES = [  # (kind, timing, round, delay s, robot slot)
    Fault(0, "forge:board", "boundary", 2),
    Fault(1, "stop:outside", "tick", 2, 0.05),
    Fault(2, "launch:twice", "tick", 1, 0.05),
    Fault(3, "corrupt:checkpoint", "boundary", 1, slot=1),  # odd index: one bit flipped
    Fault(4, "freeze:robot", "tick", 2, 0.05, 2),
    Fault(5, "disk:full", "boundary", 2),
]


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="disk:full mounts a small tmpfs: root only")


def _param(fault: Fault) -> object:
    marks = [needs_root] if fault.kind == "disk:full" else []
    return pytest.param(fault, marks=marks, id=fault.kind)


def test_every_edge_kind_is_tested() -> None:
    assert sorted(f.kind for f in EDGES) == sorted(EDGE_KINDS)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    result = run_workload(
        WORKLOAD, f"edge-ref-{os.getpid()}", tmp_path_factory.mktemp("edges") / "ref", None, 60.0
    )
    assert result.completed and not result.orphans, run_line(result)
    return result


@pytest.mark.parametrize("fault", [_param(f) for f in EDGES])
def test_an_edge_fault_has_its_expected_outcome(fault: Fault, reference: RunResult, tmp_path: Path) -> None:
    result = run_workload(WORKLOAD, f"edge-f{fault.index}-{os.getpid()}", tmp_path, fault, DEADLINE_S)
    check_against(result, reference)
    report = run_line(result) + "".join(f"\n  {e}" for d in result.files for e in d.examples)
    print(report)
    assert result.injected, report
    assert not result.problems, report
    assert result.completed, report
    assert not result.orphans, report
    assert all(d.ok for d in result.files), report
    if fault.kind == "disk:full":  # whatever happened, the tmpfs is gone and the run was kept
        mounts = subprocess.run(["mount"], capture_output=True, text=True, check=True).stdout
        assert str(tmp_path / "out") not in mounts
        assert (tmp_path / "summary.json").is_file()
