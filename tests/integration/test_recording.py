"""Recording and replay as a user runs them (issue #24): `crossllm run --record`, the recording read
by the `mcap` library and every message checked against its channel's JSON Schema (jsonschema, not
our models), `crossllm replay` onto a router with `crossllm watch`, `crossllm view` and `crossllm record`
following it (the same messages in the same order), a recorder killed with kill -9, the versioned keys on a
real router, and a service refusing a run of another wire version."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jsonschema
import orjson
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from contracts import keys
from contracts import messages as m
from contracts.registry import decode, encode
from services.bus.zenoh_tap import RawSample, Tap
from services.recording import read_recording, with_run_id
from tests.helpers import REPO, log_has, ready_info, run_cli, wait_for, zenoh_router

RUN = "it-rec"


def _spawn(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        return subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


def _mcap(path: Path) -> tuple[dict[str, Any], list[tuple[str, dict[str, str], bytes, int]]]:
    """The schemas by channel topic and the data messages (topic, channel metadata, bytes, sequence)."""
    schemas: dict[str, Any] = {}
    out = []
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.topic == "signatures":
                continue
            if schema is not None:
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json", channel.topic
                schemas[channel.topic] = json.loads(schema.data)
            out.append((channel.topic, dict(channel.metadata), message.data, message.sequence))
    return schemas, out


def test_a_recorded_run_replays_as_a_live_run_and_records_the_same(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = run_cli("run", "--config", "C4", "--rounds", "2", "--max-ticks", "20", "--llm", "stub",
                     "--record",
                     "--quiet", "--no-report", "--out", str(out), "--run-id", RUN, timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    recorded = out / "recording.mcap"
    schemas, messages = _mcap(recorded)
    for topic, meta, data, _ in messages:  # typed fields, as Foxglove reads them
        assert meta["key"] == f"crossllm/@v1/{RUN}/{topic}" and meta["run_id"] == RUN
        jsonschema.validate(orjson.loads(data), schemas[topic])
    # every tick of ticks.csv went over the bus as a Step the recorder kept
    with (out / "ticks.csv").open() as f:
        rows = {(r["robot_id"], int(r["round"]), int(r["tick"])) for r in csv.DictReader(f)}
    steps = set()
    for topic, _, data, _ in messages:
        parts = topic.split("/")
        if parts[0] == "robot" and parts[2] == "step":
            doc = orjson.loads(data)
            steps.add((parts[1], doc["round"], doc["tick"]))
    assert rows and rows <= steps
    topics = {topic for topic, *_ in messages}
    assert {"world/status", "board/round", "metrics/done", "robot/r1/step", "telemetry/ticks/r2"} <= topics

    with zenoh_router() as endpoint:
        again = tmp_path / "again.mcap"
        watch = _spawn([sys.executable, "-m", "crossllm", "watch", "--run-id", "rt", "--connect", endpoint],
                       tmp_path / "watch.log")  # fmt: skip
        record = _spawn([sys.executable, "-m", "crossllm", "record", "--run-id", "rt", "--connect", endpoint,
                         "--out", str(again)], tmp_path / "record.log")  # fmt: skip
        ready = tmp_path / "view.ready.json"
        view_argv = [sys.executable, "-m", "crossllm", "view", "--run-id", "rt", "--port", "0",
                     "--connect", endpoint]  # fmt: skip
        view = subprocess.Popen(
            view_argv,
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=(tmp_path / "view.log").open("wb"),
            env={**os.environ, "CROSSLLM_READY_FILE": str(ready)},
        )  # fmt: skip
        try:
            url = ready_info(ready, view, "the live view")["url"].rstrip("/")
            wait_for(log_has(tmp_path / "record.log", "recording run rt"), 60, "the second recorder up")
            replay = run_cli("replay", str(recorded), "--connect", endpoint, "--run-id", "rt",
                             "--speed", "10",
                             "--lead", "1", "--out", str(tmp_path / "replay"), timeout=120)  # fmt: skip
            assert replay.returncode == 0, replay.stderr[-2000:]
            assert f"crossllm watch --run-id rt --connect {endpoint}" in replay.stderr
            assert record.wait(timeout=60) == 0, (tmp_path / "record.log").read_text()[-2000:]
            assert watch.wait(timeout=30) == 0, (tmp_path / "watch.log").read_text()[-2000:]
            wait_for(lambda: _health(url).get("phase") == "done", 30, "the live view seeing the replay end")
            health = _health(url)
            assert health["run_id"] == "rt" and health["round"] == 2 and health["messages"] > 0, health
        finally:
            _stop(record)
            _stop(watch)
            _stop(view)
    seen = (tmp_path / "watch.log").read_text()
    assert "[rt] running round 1" in seen and "[rt] round 1 done:" in seen and "[rt] exports written" in seen
    first, second = read_recording(recorded), read_recording(again)
    assert second.complete and second.run_id == "rt" and second.config == first.config
    a = [(e.tail, with_run_id(e.payload, RUN, "X"), e.sender) for e in first.entries]
    b = [(e.tail, with_run_id(e.payload, "rt", "X"), e.sender) for e in second.entries]
    assert len(a) > 200 and a == b


def _health(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(f"{url}/health", timeout=5) as reply:
        doc: dict[str, Any] = json.loads(reply.read())
    return doc


def _publish_statuses(endpoint: str, run_id: str, n: int, every_s: float) -> None:
    tap = Tap.open([endpoint])
    try:
        for i in range(n):
            tap.put(keys.world_status(run_id), encode(m.RunStatus(phase="running", round=i)))
            time.sleep(every_s)
    finally:
        tap.close()


def test_a_recorder_killed_with_kill_9_leaves_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "k9.mcap"
    with zenoh_router() as endpoint:
        proc = _spawn([sys.executable, "-m", "services.recorder", "--run-id", "k9", "--connect", endpoint,
                       "--out", str(path)], tmp_path / "recorder.log")  # fmt: skip
        try:
            wait_for(log_has(tmp_path / "recorder.log", "recording run k9"), 60, "the recorder up")
            _publish_statuses(endpoint, "k9", 300, 0.005)  # ~2 s of messages, several chunks
            time.sleep(2.0)  # past FLUSH_S: the last chunk is closed and on disk
            os.kill(proc.pid, signal.SIGKILL)
            assert proc.wait(timeout=10) == -signal.SIGKILL
        finally:
            _stop(proc)
    with path.open("rb") as f:  # the mcap library's own reader: records up to the cut, then an error
        records, error = [], None
        try:
            records.extend(StreamReader(f, validate_crcs=True).records)
        except Exception as exc:
            error = exc
    assert error is not None, "no footer: the file was never finished"
    rec = read_recording(path)
    assert not rec.complete
    assert [e.sequence for e in rec.entries] == list(range(1, 301))
    assert [decode(e.key, e.payload).round for e in rec.entries] == list(range(300))  # type: ignore[attr-defined]


def _keys_into(keys_seen: list[str]) -> Callable[[RawSample], None]:
    return lambda sample: keys_seen.append(sample.key)


def test_versioned_keys_on_a_real_router_and_a_service_refusing_another_version(tmp_path: Path) -> None:
    with zenoh_router() as endpoint:
        listener, other = Tap.open([endpoint]), Tap.open([endpoint])
        try:
            heard: dict[str, list[str]] = {"v1": [], "all": [], "run": []}
            for name, pattern in (
                ("v1", "crossllm/@v1/**"),
                ("all", "crossllm/**"),
                ("run", "crossllm/*/vr/**"),
            ):
                listener.capture(pattern, _keys_into(heard[name]))
            time.sleep(0.5)
            other.put(keys.world_status("vr"), encode(m.RunStatus(phase="running")))
            other.put("crossllm/vr/world/status", b"{}")  # the unversioned layout
            wait_for(lambda: len(heard["v1"]) + len(heard["all"]) >= 2, 10, "the samples")
            time.sleep(0.3)
            assert heard["v1"] == ["crossllm/@v1/vr/world/status"]  # `**` does not cross the verbatim @v1
            assert heard["all"] == ["crossllm/vr/world/status"] and heard["run"] == []
            other.token(keys.wire_token("vr", "world", version=2))  # a world of a newer crossllm
            argv = [sys.executable, "-m", "services.board", "--run-id", "vr", "--connect", endpoint]
            board = subprocess.run(argv,
                                   cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
        finally:
            listener.close()
            other.close()
    assert board.returncode == 5, board.stderr[-2000:]
    assert "run vr speaks wire version v2; this crossllm speaks v1: upgrade this crossllm" in board.stderr
