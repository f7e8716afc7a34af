"""The forked start-up (services/zygote.py, crossllm/launch/forkserver.py): a service forked by the
zygote is what `python -m` would start (environment, /proc, log, process group, exit code), a
crashed one is restarted through the zygote, and none outlives a SIGKILLed launcher.

The services here are a probe (tests/integration/zygote_probe.py) the zygote preloads through
CROSSLLM_ZYGOTE_EXTRA; every wait is bounded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from crossllm.launch.forkserver import ForkedProcess, Forkserver
from crossllm.launch.processes import RestartPolicy, Supervisor
from tests.helpers import REPO, pids_of_run, wait_for

PROBE = "tests.integration.zygote_probe"
GONE_S = 30.0  # after a SIGKILL of the launcher, the zygote and its children are gone within this


def _env(run_id: str) -> dict[str, str]:
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path, "CROSSLLM_ZYGOTE_EXTRA": PROBE, "CROSSLLM_RUN_ID": run_id}


@pytest.fixture
def forkserver(tmp_path: Path) -> Iterator[Forkserver]:
    server = Forkserver(tmp_path / "zygote.log", _env("zygote-test"), adopt=False)
    server.start()
    try:
        yield server
    finally:
        server.close()


def _reports(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


def _probe(report: Path, mode: str) -> list[str]:
    return [sys.executable, "-m", PROBE, str(report), mode]


def _exited(sup: Supervisor, name: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while sup.children[name].exit_code is None:
        assert time.monotonic() < deadline, f"{name} did not exit within {timeout_s:.0f} s"
        sup.poll()
        time.sleep(0.05)


def test_a_forked_service_is_what_python_m_would_start(tmp_path: Path, forkserver: Forkserver) -> None:
    sup = Supervisor(
        tmp_path / "logs", spawner=forkserver.spawn, status_file=tmp_path / "logs" / "services.json"
    )
    report = tmp_path / "report.jsonl"
    env = {**_env("run-a"), "ROBOT_SLOT": "4", "PROBE_ONLY": "mine"}
    env.pop("CROSSLLM_ZYGOTE_EXTRA")
    first = sup.start("probe", _probe(report, "exit:0"), env)
    second = sup.start("probe2", _probe(report, "exit:7"), env)
    assert isinstance(first.popen, ForkedProcess) and isinstance(second.popen, ForkedProcess)
    _exited(sup, "probe")
    assert second.popen.wait(60) == 7  # a code restarted by the policy (not final) propagates as such
    a, b = sorted(_reports(report), key=lambda d: str(d["argv"]))
    assert a["ppid"] == forkserver.proc.pid  # type: ignore[union-attr]  # forked by the zygote
    assert a["pgid"] == a["pid"] == a["sid"]  # its own session and group: the stop ladder's
    assert a["env"] == env  # exactly its environment, nothing of the zygote's
    assert a["cmdline"] == _probe(report, "exit:0")  # /proc shows its command line ...
    environ = a["proc_environ"]
    assert isinstance(environ, list) and environ[:2] == ["CROSSLLM_RUN_ID=run-a", "ROBOT_SLOT=4"]
    assert "PROBE_ONLY=mine" in environ and not any(e.startswith("CROSSLLM_ZYGOTE") for e in environ)
    assert a["sigterm_default"] and a["random"] != b["random"]  # signals and random state reset
    assert a["cwd"] == os.getcwd()
    log = (tmp_path / "logs" / "probe.log").read_text(encoding="utf-8")
    assert "probe stdout line" in log and "probe stderr line" in log
    assert json.loads((tmp_path / "logs" / "services.json").read_text())["probe"]["pid"] == a["pid"]


def test_a_crashed_service_is_restarted_through_the_zygote(tmp_path: Path, forkserver: Forkserver) -> None:
    sup = Supervisor(tmp_path / "logs", RestartPolicy(first_backoff_s=0.05), spawner=forkserver.spawn)
    report = tmp_path / "report.jsonl"
    child = sup.start("probe", _probe(report, f"fail-once:{tmp_path / 'marker'}"), _env("run-b"))
    _exited(sup, "probe")
    assert child.exit_codes == [1, 0] and child.restarts == 1
    runs = _reports(report)
    assert len(runs) == 2 and {r["ppid"] for r in runs} == {forkserver.proc.pid}  # type: ignore[union-attr]
    assert "restart 1/5 of probe" in (tmp_path / "logs" / "probe.log").read_text(encoding="utf-8")


def test_a_killed_forked_service_reports_the_signal(tmp_path: Path, forkserver: Forkserver) -> None:
    report = tmp_path / "report.jsonl"
    with (tmp_path / "probe.log").open("wb") as log:
        proc = forkserver.spawn(_probe(report, "sleep"), _env("run-c"), log)
    wait_for(lambda: report.exists(), 60, "the probe's report")
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(30) == -signal.SIGKILL


def test_no_forked_service_outlives_a_sigkilled_launcher(tmp_path: Path) -> None:
    run_id = f"zygote-kill-{os.getpid()}"
    report = tmp_path / "report.jsonl"
    launcher = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from crossllm.launch.forkserver import Forkserver\n"
        "from tests.integration.test_zygote import _env, _probe\n"
        f"server = Forkserver(Path({str(tmp_path / 'zygote.log')!r}), _env({run_id!r}), adopt=False)\n"
        "server.start()\n"
        "with open(sys.argv[1], 'wb') as log:\n"
        f"    probe = _probe(Path({str(report)!r}), 'sleep')\n"
        f"    procs = [server.spawn(probe, _env({run_id!r}), log) for _ in range(2)]\n"
        "print(server.proc.pid, *(p.pid for p in procs), flush=True)\n"
        "time.sleep(120)\n"
    )  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", launcher, str(tmp_path / "probe.log")], cwd=REPO,
                            env=_env(run_id), stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout is not None
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 3, "the launcher did not start its zygote and two probes"
        wait_for(lambda: report.exists() and len(_reports(report)) == 2, 60, "both probes' reports")
        assert set(pids) <= set(pids_of_run(run_id))  # /proc finds them by the run id
        proc.kill()
        proc.wait(10)
        wait_for(
            lambda: not set(pids) & set(pids_of_run(run_id)), GONE_S, "the zygote and its children to die"
        )
    finally:
        if proc.poll() is None:
            proc.kill()
