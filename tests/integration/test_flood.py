"""A live distributed run flooded with hostile messages (issue #9, item 2): the exports do not change.

A real Zenoh router, the launcher's topology (stub LLM over HTTP, board, metrics, world, one robot
process per slot), and the flood nemesis as a separate Zenoh client (`python -m
crossllm.testing.nemesis.flood`) sending >= 10,000 hostile messages once round 1 runs and through several
rounds. The flooder holds the run key (`--run-key-file`, an insider): its messages pass the
signature check and reach the decoders and the services' protocol checks, the edge under test
(an anonymous flood is dropped before decoding: tests/integration/test_signed_runs.py).
The run completes, records.csv and ticks.csv are byte-identical to an undisturbed
in-process run of the same seed, the services' rejection counters (rejections.json) show the
rejections, and no log grows with the flood.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from crossllm.launch import launch_distributed
from crossllm.testing.nemesis.flood import INVALID_KINDS
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import REPO, pids_with_env
from tests.oracle import check_run

RunIds = Callable[[str], str]
MESSAGES = 10_500
RATE = 2500.0
MAX_LOG_LINES = 2000
IN_ALL = re.compile(r"rejected (\d+) message\(s\) in all")


def _flooder(run_id: str, router: str, out: Path, key_file: Path) -> subprocess.Popen[str]:
    """The flood tool against the run, as a user would point it at theirs; it waits for round 1."""
    args = ["--run-id", run_id, "--connect", router, "--messages", str(MESSAGES), "--seed", "0",
            "--rate", str(RATE), "--wait-running", "120", "--run-key-file", str(key_file),
            "--json"]  # fmt: skip
    return subprocess.Popen(
        [sys.executable, "-m", "crossllm.testing.nemesis.flood", *args],
        cwd=REPO,
        stdout=out.open("w"),
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_a_flooded_distributed_run_ends_with_the_undisturbed_exports(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    # The run must outlast the flood (~9 s of sending from round 1 on, CPU-bound; 23 s at a load
    # average of 13 on 2 cores): each boundary's stub reply takes 2.5 s (wall time that no CPU load
    # shortens), about 17 s over 7 boundaries.
    # The latency shows only in llm_calls.csv, not in the records and ticks compared below.
    overrides = [("rounds", 6), ("max_ticks", 300), ("seed", 3), ("llm.stub_latency_ms", 2500.0)]
    cfg = resolve_config("C4", overrides=overrides)
    calm_id = unique_run_id("calm")
    started = time.monotonic()
    launch_distributed(cfg, calm_id, tmp_path / "calm", zenoh_router, timeout_s=300)
    calm_s = time.monotonic() - started

    run_id = unique_run_id("flood")
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    flood_out = tmp_path / "flood.json"
    dist = tmp_path / "dist"
    done: dict[str, float] = {}

    def launch() -> None:  # the flooder needs the key, which the launch creates
        launch_distributed(cfg, run_id, dist, zenoh_router, timeout_s=600)
        done["ended_at"] = time.time()

    started, started_at = time.monotonic(), time.time()
    runner = threading.Thread(target=launch, daemon=True)
    runner.start()
    deadline = time.monotonic() + 60
    while not (dist / "run.key").exists():
        assert time.monotonic() < deadline and runner.is_alive(), "the launch created no run key"
        time.sleep(0.05)
    flooder = _flooder(run_id, zenoh_router, flood_out, dist / "run.key")
    try:
        runner.join(600)
        assert "ended_at" in done, "the flooded run did not finish"
        flooded_s, ended_at = time.monotonic() - started, done["ended_at"]
        flooder.wait(timeout=60)
    finally:
        flooder.kill()
        flooder.wait(10)
    text = flood_out.read_text()
    report = json.loads(text[text.index("{") :])
    rejections = (
        json.loads((dist / "rejections.json").read_text()) if (dist / "rejections.json").exists() else {}
    )
    services = rejections.get("services", {})
    by_reason: dict[str, int] = {}
    for counts in services.values():
        for row in counts.get("counts", []):
            by_reason[row["reason"]] = by_reason.get(row["reason"], 0) + row["count"]
    in_all = {}  # each service's last words: "<service> rejected N message(s) in all: ..."
    for path in (dist / "logs").glob("*.log"):
        found = IN_ALL.findall(path.read_text(errors="replace"))
        if found:
            in_all[path.stem] = int(found[-1])
    logs = {p.name: len(p.read_text(errors="replace").splitlines()) for p in (dist / "logs").glob("*.log")}
    print(
        f"\nwall time: {calm_s:.1f} s undisturbed, {flooded_s:.1f} s flooded"
        f"\nsent {report['sent']} ({report['bytes_sent'] / 2**20:.1f} MB) in {report['elapsed_s']:.1f} s"
        f" by kind {report['by_kind']}\nmutations {report['by_mutation']}"
        f"\nquery replies ok {report['query_ok']}, errors {report['query_err']}"
        f"\nrejected {rejections.get('total')} by service "
        f"{ {name: c.get('total') for name, c in services.items()} } by reason {by_reason}"
        f"\nrejected according to the logs' last lines {sum(in_all.values())}: {in_all}\nlog lines {logs}"
    )

    # the run completed, with the undisturbed exports, and nothing of it is left running
    for name in ("records.csv", "ticks.csv"):
        assert (dist / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    verdict = check_run(dist)  # and the undisturbed exports follow the paper's rules
    assert not verdict.problems, verdict.text()
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
    # the flood ran during the run: every message sent between its start and its end
    assert report["sent"] == MESSAGES
    assert started_at < report["started_at"] and report["finished_at"] < ended_at, (
        started_at,
        report,
        ended_at,
    )
    assert len(report["by_pattern"]) >= 23 and set(INVALID_KINDS) <= set(report["by_kind"])
    # the services counted what they rejected: at least half of the never-valid payloads
    invalid = sum(report["by_kind"][k] for k in INVALID_KINDS)
    assert rejections, "no rejections.json in the run directory"
    assert {"world", "board", "metrics"} <= set(services), services.keys()
    assert rejections["total"] >= 0.5 * invalid, (rejections["total"], invalid)
    assert not {"unsigned", "forged", "replayed"} & set(by_reason), by_reason  # an insider's: decoded
    # and no log grew with the flood (a summary line at most every 10 s per service)
    assert logs and all(n < MAX_LOG_LINES for n in logs.values()), logs
    assert flooded_s < 10 * calm_s + 60, (flooded_s, calm_s)
