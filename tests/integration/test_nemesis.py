"""The nemesis' representative subset: each fault kind once against a short distributed run.

One uninterrupted run is the reference (and itself equals an in-process run: the bus changes
nothing); then one run per kind, each with its own router port and run id, checked row by row
against it: completed, 0 rows differing, missing or extra, no process of the run left behind.
`make chaos` (`python -m crossllm.testing.nemesis`) runs the seeded schedule of 50 or more faults.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from crossllm.testing.nemesis import Fault, RunResult, Workload, check_against, run_line, run_workload
from crossllm.testing.nemesis.checker import check_run
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import run_logs

WORKLOAD = Workload(rounds=4, max_ticks=40, seed=3)
DEADLINE_S = 120.0  # an uninterrupted run takes ~8-12 s here (both cores busy: ~30 s); a SIGSTOP run
# gets its hold on top
SUBSET = [  # (kind, timing, round, delay s, robot slot): each kind once, mid-rollout or at a boundary
    Fault(0, "kill9:robot", "tick", 2, 0.1, 1),
    Fault(1, "kill9:world", "boundary", 2),
    Fault(2, "kill9:board", "boundary", 2),
    Fault(3, "kill9:metrics", "boundary", 2),
    Fault(4, "kill9:llm-stub", "boundary", 1),  # the round-2 policies are being written
    Fault(5, "kill9:router", "tick", 2, 0.1),
    Fault(6, "sigstop:robot", "tick", 2, 0.05, 0),
    Fault(7, "restart:router", "tick", 3, 0.05),
    # the robot's checkpoints are written in a thread while its loop goes on (issue #22): killed
    # at a boundary, it restores one the world can replay (each is durable before it is published)
    Fault(8, "kill9:robot", "boundary", 2, 0.0, 2),
]


def _run_id(tag: str) -> str:
    return f"nem-{tag}-{os.getpid()}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    result = run_workload(WORKLOAD, _run_id("ref"), tmp_path_factory.mktemp("nemesis") / "ref", None, 60.0)
    assert result.completed and not result.orphans, run_line(result) + run_logs(Path(result.run_dir))
    return result


def test_the_reference_equals_an_in_process_run(reference: RunResult, tmp_path: Path) -> None:
    cfg = resolve_config(
        WORKLOAD.config,
        overrides=[("rounds", WORKLOAD.rounds), ("max_ticks", WORKLOAD.max_ticks), ("seed", WORKLOAD.seed)],
    )
    assert tuple(slot.robot_id for slot in cfg.robots) == WORKLOAD.robot_ids
    write_run(tmp_path, run_experiment(cfg, StubPolicyWriter(cfg.seed), reference.run_id))
    diffs = {d.name: d for d in check_run(tmp_path, Path(reference.run_dir))}
    assert diffs["records.csv"].ok and diffs["ticks.csv"].ok, diffs
    assert diffs["ticks.csv"].rows > 100


@pytest.mark.parametrize(
    "fault", SUBSET, ids=[f.kind if f.index < 8 else f"{f.kind}-{f.timing}" for f in SUBSET]
)
def test_a_fault_changes_no_row(fault: Fault, reference: RunResult, tmp_path: Path) -> None:
    result = run_workload(WORKLOAD, _run_id(f"f{fault.index}"), tmp_path, fault, DEADLINE_S)
    check_against(result, reference)
    report = run_line(result) + "".join(f"\n  {e}" for d in result.files for e in d.examples)
    print(report)  # pytest -rP shows the recover time of each kind
    assert result.injected, report
    assert result.completed, report + run_logs(tmp_path)
    assert not result.orphans, report
    assert all(d.ok for d in result.files), report
    assert result.recover_s is not None, report
