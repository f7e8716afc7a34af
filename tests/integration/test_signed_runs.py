"""Authentic messages on a real distributed run (issue #21, item 1): the launcher's run key signs
every message, and what an outsider puts on the bus changes nothing.

An attacker beside the run (its own Zenoh clients on the run's router) answers every
`world/round_end` at once with a board of that round that fits the roster (before the genuine
one: the board waits for the robots' summaries), unsigned and signed with a wrong key, re-puts the
captured genuine RoundEnd (a replay), and asks the world to stop without the key. The run ends as
an undisturbed run of the same seed, and the services counted the `unsigned`, `forged` and
`replayed` messages. `crossllm watch` follows a signed run without any key; `crossllm stop` with
the run directory's key stops it.
"""

from __future__ import annotations

import asyncio
import os
import re
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from contracts import keys
from contracts import messages as m
from crossllm.launch import RunStopped, launch_distributed
from crossllm.launch.processes import LaunchFailed
from crossllm.testing.nemesis.flood.examples import example
from services.bus.signing import OPEN_QUERIES, load_key
from services.bus.zenoh_bus import ZenohBus
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.helpers import REPO, pids_with_env, run_cli

RunIds = Callable[[str], str]
ROBOTS = ["r1", "r2", "r3"]


def _forged_board(k: int) -> m.BoardMsg:
    """A board of round k listing the roster in order: what a robot would refine from unsigned."""
    entries = []
    for slot, rid in enumerate(ROBOTS):
        summary = example(m.RoundSummaryMsg, robot_id=rid, round_index=k)
        assert isinstance(summary, m.RoundSummaryMsg)
        entries.append(summary.model_copy(update={"slot": slot, "rationale": "FORGED: go west"}))
    return m.BoardMsg(round=k, entries=entries, best_shared=entries[0].best)


class Attacker:
    """Its own asyncio loop on a thread: an anonymous client, one with a wrong key."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.endpoint, self.run_id = endpoint, run_id
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.counts = {"unsigned_boards": 0, "forged_boards": 0, "replays": 0, "stop_replies": -1}
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            asyncio.run(self._attack())
        except BaseException as exc:  # reported by the test
            self.error = exc
        finally:
            self.ready.set()

    async def _attack(self) -> None:
        rid = self.run_id
        anon = await ZenohBus.connect([self.endpoint], run_key=None, reader=True)
        wrong = await ZenohBus.connect([self.endpoint], run_key=secrets.token_bytes(32), sender="board")
        captured: list[tuple[str, bytes, bytes | None]] = []
        lock = threading.Lock()

        def keep(key: str, payload: bytes, attachment: bytes | None) -> None:
            with lock:
                captured.append((key, payload, attachment))

        try:
            anon.capture(keys.world_round_end(rid), keep)
            ends = anon.subscribe(keys.world_round_end(rid))
            self.ready.set()
            seen: set[int] = set()
            while not self.stop.is_set():
                try:
                    sample = await ends.get(timeout=0.5)
                except TimeoutError:
                    continue
                end = sample.message
                if not isinstance(end, m.RoundEnd) or end.round in seen:
                    continue
                seen.add(end.round)
                await anon.publish(keys.board_round(rid), _forged_board(end.round))  # the instant it ends
                self.counts["unsigned_boards"] += 1
                await wrong.publish(keys.board_round(rid), _forged_board(end.round))
                self.counts["forged_boards"] += 1
                with lock:
                    genuine = [c for c in captured if c[2] is not None]
                for key, payload, attachment in genuine[-1:]:
                    anon.publish_raw(key, payload, attachment)  # the genuine sample, put again
                    self.counts["replays"] += 1
                if end.round == 1:
                    stop = m.StopRequest(requester="anonymous", reason="forged stop")
                    replies = await anon.query(keys.world_stop(rid), stop, timeout=2.0)
                    self.counts["stop_replies"] = len(replies)
        finally:
            await anon.close()
            await wrong.close()


IN_ALL = re.compile(r"rejected \d+ message\(s\) in all: (.*)$", re.MULTILINE)
COUNT = re.compile(r"(\S+) (\w+) x(\d+)")


def _counted(logs: Path) -> dict[tuple[str, str], int]:
    """(key pattern, reason) -> count, summed over every service's last words in its log ("<service>
    rejected N message(s) in all: board/round unsigned x3, ..."): rejections.json holds only what
    the reports of a run this short brought to metrics before it exited."""
    out: dict[tuple[str, str], int] = {}
    for log in logs.glob("*.log"):
        found = IN_ALL.findall(log.read_text(errors="replace"))
        for pattern, reason, n in COUNT.findall(found[-1] if found else ""):
            out[(pattern, reason)] = out.get((pattern, reason), 0) + int(n)
    return out


def test_forged_raced_replayed_and_anonymous_messages_change_nothing(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 30), ("seed", 5)])
    assert [s.robot_id for s in cfg.robots] == ROBOTS
    run_id = unique_run_id("signed")
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    attacker = Attacker(zenoh_router, run_id)
    attacker.thread.start()
    assert attacker.ready.wait(60) and attacker.error is None, attacker.error
    dist = tmp_path / "dist"
    try:
        launch_distributed(cfg, run_id, dist, zenoh_router, timeout_s=300)
    finally:
        attacker.stop.set()
        attacker.thread.join(30)
    assert attacker.error is None, attacker.error
    print(f"\nattacker: {attacker.counts}")
    assert attacker.counts["unsigned_boards"] == 3 and attacker.counts["forged_boards"] == 3
    assert attacker.counts["replays"] >= 2
    assert attacker.counts["stop_replies"] == 0  # the world did not answer the unsigned stop

    # the run ended as the undisturbed one: no forged board reached a robot's LLM
    for name in ("records.csv", "ticks.csv"):
        assert (dist / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    for name in ("llm_transcripts.jsonl", "llm_calls.jsonl"):
        assert "FORGED" not in (dist / name).read_text(), name
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
    # and counted what it dropped: the boards (robots, world), the replayed RoundEnd, the stop
    counts = _counted(dist / "logs")
    print(f"rejections: {counts}")
    assert counts.get(("board/round", "unsigned"), 0) >= 3, counts
    assert counts.get(("board/round", "forged"), 0) >= 3, counts
    assert counts.get(("world/round_end", "replayed"), 0) >= 3, counts
    assert counts.get(("world/stop", "unsigned"), 0) >= 1, counts
    assert not any(reason == "conflict" for _, reason in counts), counts
    # the key: 0600 in the run directory, never in a log
    key_file = dist / "run.key"
    assert key_file.stat().st_mode & 0o777 == 0o600 and len(key_file.read_bytes()) == 32
    key = key_file.read_bytes()
    for log in (dist / "logs").glob("*.log"):
        text = log.read_bytes()
        assert key not in text and key.hex().encode() not in text, log


def test_watch_reads_a_signed_run_without_a_key_and_only_the_keyed_stop_stops_it(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    overrides = [("rounds", 20), ("max_ticks", 30), ("seed", 2), ("llm.stub_latency_ms", 1000.0)]  # > 20 s
    cfg = resolve_config("C4", overrides=overrides)
    run_id = unique_run_id("signedstop")
    dist = tmp_path / "dist"
    outcome: dict[str, BaseException | None] = {}

    def launch() -> None:
        try:
            launch_distributed(cfg, run_id, dist, zenoh_router, timeout_s=300)
            outcome["error"] = None
        except BaseException as exc:
            outcome["error"] = exc

    runner = threading.Thread(target=launch, daemon=True)
    runner.start()
    watcher = subprocess.Popen(
        [sys.executable, "-m", "crossllm", "watch", "--run-id", run_id, "--connect", zenoh_router],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={k: v for k, v in os.environ.items() if k != "CROSSLLM_RUN_KEY_FILE"},
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        world_log = dist / "logs" / "world.log"
        while (
            not (dist / "run.key").exists()
            or not world_log.exists()
            or b"round 1" not in world_log.read_bytes()
        ):
            assert time.monotonic() < deadline and runner.is_alive(), "the run did not reach round 1"
            time.sleep(0.2)
        anonymous = run_cli("stop", "--run-id", run_id, "--connect", zenoh_router, "--timeout", "3")
        assert anonymous.returncode == 1 and "no world answered" in anonymous.stderr, anonymous
        keyed = run_cli("stop", "--run-id", run_id, "--connect", zenoh_router, "--run-dir", str(dist))
        assert keyed.returncode == 0, keyed
        runner.join(240)
        assert not runner.is_alive()
        assert isinstance(outcome["error"], RunStopped), outcome
        out, _ = watcher.communicate(timeout=60)
    finally:
        watcher.kill()
        watcher.wait(10)
    assert watcher.returncode == 3, out  # watch ends with the run's phase: stopped
    assert f"[{run_id}] running round" in out and f"[{run_id}] stopped" in out, out
    assert "Traceback" not in out


@pytest.mark.parametrize("bad", ["short", "shared"])
def test_a_service_with_a_bad_key_file_exits_2_naming_it(tmp_path: Path, bad: str) -> None:
    key = tmp_path / "run.key"
    key.write_bytes(b"x" * (5 if bad == "short" else 32))
    key.chmod(0o600 if bad == "short" else 0o644)
    env = {**os.environ, "CROSSLLM_RUN_KEY_FILE": str(key)}
    done = subprocess.run(
        [sys.executable, "-m", "services.board", "--run-id", "badkey", "--connect", "tcp/127.0.0.1:9"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2, done
    assert str(key) in done.stderr and ("holds 5 bytes" in done.stderr or "readable by others" in done.stderr)


def test_an_anonymous_flood_is_dropped_as_unsigned_before_any_decoder(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 30), ("seed", 7)])
    run_id = unique_run_id("signedflood")
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), run_id))
    args = ["--run-id", run_id, "--connect", zenoh_router, "--messages", "1500", "--seed", "1",
            "--rate", "1500", "--wait-running", "120", "--json"]  # fmt: skip
    out = tmp_path / "flood.json"
    flooder = subprocess.Popen(
        [sys.executable, "-m", "crossllm.testing.nemesis.flood", *args],
        cwd=REPO, stdout=out.open("w"), stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    dist = tmp_path / "dist"
    try:
        launch_distributed(cfg, run_id, dist, zenoh_router, timeout_s=300)
        flooder.wait(timeout=60)
    finally:
        flooder.kill()
        flooder.wait(10)
    for name in ("records.csv", "ticks.csv"):
        assert (dist / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    counts = _counted(dist / "logs")
    print(f"\n{out.read_text()[-400:]}\nrejections: {counts}")
    assert sum(n for (_, reason), n in counts.items() if reason == "unsigned") >= 200, counts
    # what got past the signature check: only requests to the read-only queries (answered unsigned)
    # (metrics' own signed report, which comes back to it as `unknown_service`, is a member's)
    member = {("telemetry/rejections/*", "unknown_service")}
    decoded = {
        pattern for (pattern, reason) in counts if reason != "unsigned" and (pattern, reason) not in member
    }
    assert decoded <= OPEN_QUERIES, decoded


class Insider(Attacker):
    """A client holding the run key (read from the run directory once the launch created it) that
    answers the first RoundEnd with a conflicting, authentic board."""

    def __init__(self, endpoint: str, run_id: str, key_file: Path) -> None:
        super().__init__(endpoint, run_id)
        self.key_file = key_file

    async def _attack(self) -> None:
        deadline = time.monotonic() + 60
        while not self.key_file.exists() and not self.stop.is_set():
            assert time.monotonic() < deadline, "the launch created no run key"
            await asyncio.sleep(0.05)
        bus = await ZenohBus.connect([self.endpoint], run_key=load_key(self.key_file), sender="insider")
        try:
            ends = bus.subscribe(keys.world_round_end(self.run_id))
            self.ready.set()
            while not self.stop.is_set():
                try:
                    sample = await ends.get(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(sample.message, m.RoundEnd):
                    await bus.publish(keys.board_round(self.run_id), _forged_board(sample.message.round))
                    self.counts["forged_boards"] += 1
                    return
        finally:
            await bus.close()


def test_two_authentic_boards_of_a_round_fail_the_run_naming_both(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 30), ("seed", 5)])
    run_id = unique_run_id("conflict")
    dist = tmp_path / "dist"
    insider = Insider(zenoh_router, run_id, dist / "run.key")
    insider.thread.start()
    try:
        with pytest.raises(LaunchFailed) as failed:
            launch_distributed(cfg, run_id, dist, zenoh_router, timeout_s=300)
    finally:
        insider.stop.set()
        insider.thread.join(30)
    assert insider.error is None and insider.counts["forged_boards"] == 1, (insider.error, insider.counts)
    text = str(failed.value)
    assert "world stopped the run (exit 5: a failure no restart mends; not restarted)" in text, text
    assert re.search(r"two different boards of round 1: \w{12} \(from \w+\) and \w{12} \(from \w+\)", text), (
        text
    )
    assert "(from insider)" in text, text
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
