"""The nemesis finds a run's processes in /proc and reaps them (a real child process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from crossllm.testing.nemesis import (
    observe,
    service_pids,
)


# -- finding processes ------------------------------------------------------------------------------
@pytest.fixture
def fake_robot() -> Iterator[subprocess.Popen[bytes]]:
    """A sleeping process that looks like slot 1's robot of run `fake-run` in /proc."""
    env = {**os.environ, "CROSSLLM_RUN_ID": "fake-run", "ROBOT_SLOT": "1"}
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "services.robot"], env=env)
    deadline = time.monotonic() + 5
    while not observe.pids_of_run("fake-run") and time.monotonic() < deadline:
        time.sleep(0.02)  # until exec replaced the forked environment
    yield proc
    proc.kill()
    proc.wait()


def test_service_pids_from_services_json_or_from_proc(
    tmp_path: Path, fake_robot: subprocess.Popen[bytes]
) -> None:
    assert observe.pids_of_run("fake-run") == [fake_robot.pid]
    assert service_pids(tmp_path, "fake-run", "robot-r2", "robot", 1) == [fake_robot.pid]  # no services.json
    assert service_pids(tmp_path, "fake-run", "robot-r1", "robot", 0) == []  # another slot
    assert service_pids(tmp_path, "fake-run", "world", "world", None) == []  # another role
    assert service_pids(tmp_path, "other-run", "robot-r2", "robot", 1) == []
    (tmp_path / "logs").mkdir()
    status = tmp_path / "logs" / "services.json"
    status.write_text(json.dumps({"robot-r2": {"pid": os.getpid(), "restarts": 1, "exit_codes": [-9]}}))
    assert service_pids(tmp_path, "fake-run", "robot-r2", "robot", 1) == [fake_robot.pid]  # stale: scanned
    status.write_text(json.dumps({"robot-r2": {"pid": fake_robot.pid, "restarts": 0, "exit_codes": []}}))
    assert service_pids(tmp_path, "fake-run", "robot-r2", "robot", 1) == [fake_robot.pid]
    assert observe.reap("fake-run") == [fake_robot.pid]
    assert fake_robot.wait(5) == -9
