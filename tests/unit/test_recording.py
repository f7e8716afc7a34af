"""The recording format (services/recording.py), the replay's rules (crossllm/bus_replay.py), the
wire-version refusal (services/bus/zenoh_tap.py) and `crossllm replay`'s bad input: files only,
no bus. The MCAP is read back with the `mcap` library's own reader where the layout is checked."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import orjson
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import Writer

from crossllm.bus_replay import fresh_run_id
from crossllm.cli import main
from services import recording
from services.bus.signing import KEY_BYTES, Signer, parse
from services.bus.zenoh_tap import refusal
from services.recording import Entry, RecordingWriter, read_recording, schedule, with_run_id

RUN = "rec-1"
STATUS_KEY = f"crossllm/@v1/{RUN}/world/status"
STEP_KEY = f"crossllm/@v1/{RUN}/robot/r1/step"
STATUS = b'{"schema_version":1,"phase":"running","round":1,"message":"go"}'


def _signed(key: str, payload: bytes, sender: str = "world") -> bytes:
    return Signer(b"k" * KEY_BYTES, sender).sign(b"P", key, payload)


def _write(path: Path, n: int = 3) -> list[bytes]:
    writer = RecordingWriter(path, RUN)
    attachments = []
    for i in range(n):
        attachment = _signed(STATUS_KEY, STATUS)
        attachments.append(attachment)
        assert writer.add(STATUS_KEY, STATUS, attachment, received_ns=1_000_000_000 * (i + 1))
    assert writer.add(f"crossllm/@v1/{RUN}/mystery/thing", b"\x00raw", None, received_ns=9_000_000_000)
    assert not writer.add("crossllm/@v1/other-run/world/status", STATUS, None, received_ns=1)  # another run
    assert not writer.add("crossllm/rec-1/world/status", STATUS, None, received_ns=1)  # unversioned
    writer.add_config({"rounds": 2, "config": "C4"})
    writer.close()
    return attachments


def test_the_file_has_a_channel_per_key_with_the_contracts_json_schema(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    attachments = _write(path)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"world/status", "mystery/thing", "signatures"}
        status = topics["world/status"]
        assert status.message_encoding == "json"
        assert status.metadata["key"] == STATUS_KEY and status.metadata["pattern"] == "world/status"
        schema = summary.schemas[status.schema_id]
        assert (schema.name, schema.encoding) == ("RunStatus", "jsonschema")
        assert set(json.loads(schema.data)["properties"]) >= {"phase", "round", "message", "schema_version"}
        assert (
            topics["mystery/thing"].schema_id == 0 and topics["mystery/thing"].message_encoding == "unknown"
        )
        data = [(c.topic, m) for _, c, m in reader.iter_messages() if c.topic != "signatures"]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert [t for t, _ in data] == ["world/status"] * 3 + ["mystery/thing"]
    first = data[0][1]
    assert first.data == STATUS and first.log_time == 1_000_000_000 and first.sequence == 1
    signed = parse(attachments[0])
    assert signed is not None and first.publish_time == signed.timestamp_ms * 1_000_000
    assert data[3][1].publish_time == 9_000_000_000  # unsigned: its arrival time
    assert metadata["crossllm"]["run_id"] == RUN and metadata["crossllm"]["wire_version"] == "v1"
    assert json.loads(metadata["crossllm.config"]["json"]) == {"config": "C4", "rounds": 2}


def test_read_recording_returns_the_messages_with_their_signers(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    _write(path)
    rec = read_recording(path)
    assert rec.complete and rec.run_id == RUN and rec.config == {"config": "C4", "rounds": 2}
    assert [e.sequence for e in rec.entries] == [1, 2, 3, 4]
    assert [(e.tail, e.sender) for e in rec.entries] == [("world/status", "world")] * 3 + [
        ("mystery/thing", "")
    ]
    assert [e.counter for e in rec.entries[:3]] == [1, 1, 1]  # a new Signer each: counter 1
    assert rec.entries[3].payload == b"\x00raw"


def test_a_file_cut_short_reads_up_to_its_last_complete_chunk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(recording, "CHUNK_BYTES", 1)  # every message closes its chunk
    path = tmp_path / "r.mcap"
    writer = RecordingWriter(path, RUN)
    sizes = []
    for i in range(5):
        writer.add(STATUS_KEY, STATUS, None, received_ns=i + 1)
        sizes.append(path.stat().st_size)  # on disk after each message (no close)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: sizes[2] + 7])  # 3 whole chunks, 7 bytes of the 4th
    writer.close()
    rec = read_recording(cut)
    assert not rec.complete and "cut short" in rec.problem
    assert [e.sequence for e in rec.entries] == [1, 2, 3]
    assert all(e.payload == STATUS for e in rec.entries)
    damaged = bytearray(path.read_bytes())
    damaged[sizes[2] + 80] ^= 0xFF  # past the 4th chunk's 53-byte header: its compressed data
    (tmp_path / "damaged.mcap").write_bytes(bytes(damaged))
    rec = read_recording(tmp_path / "damaged.mcap")
    assert not rec.complete and "damaged" in rec.problem
    assert [e.sequence for e in rec.entries] == [1, 2, 3]


def test_with_run_id_rewrites_every_run_id_of_the_old_run_only() -> None:
    payload = b'{"run_id":"a","rows":[{"run_id":"a","x":1.5},{"run_id":"b"}]}'
    assert orjson.loads(with_run_id(payload, "a", "z")) == {
        "run_id": "z", "rows": [{"run_id": "z", "x": 1.5}, {"run_id": "b"}]
    }  # fmt: skip
    assert with_run_id(STATUS, "a", "z") is STATUS  # no run id: the very bytes
    assert with_run_id(b'{"run_id":"b"}', "a", "z") == b'{"run_id":"b"}'
    assert with_run_id(b'not json "run_id"', "a", "z") == b'not json "run_id"'


def _entry(log_ns: int) -> Entry:
    return Entry(1, STATUS_KEY, STATUS, log_ns, log_ns)


def test_schedule_scales_the_recorded_gaps_by_speed() -> None:
    entries = [_entry(5_000_000_000), _entry(6_000_000_000), _entry(8_000_000_000)]
    assert [at for at, _ in schedule(entries, 2.0)] == [0.0, 0.5, 1.5]
    assert [at for at, _ in schedule(entries, 0.5)] == [0.0, 2.0, 6.0]
    assert list(schedule([], 1.0)) == []
    with pytest.raises(ValueError, match="speed must be > 0"):
        list(schedule(entries, 0.0))


def test_a_fresh_run_id_is_one_key_chunk() -> None:
    now = dt.datetime(2026, 1, 2, 12, 34, 56, tzinfo=dt.UTC)
    assert fresh_run_id("C4-s0", now) == "replay-C4-s0-123456"
    long = fresh_run_id("x" * 64, now)
    assert len(long) == 64 and long.endswith("-123456")


def test_refusal_names_both_versions_and_what_to_do() -> None:
    assert refusal("r", {1: "crossllm/@wire/r/v1/world"}) is None
    assert refusal("r", {}) is None
    newer = refusal("r", {1: "a", 2: "crossllm/@wire/r/v2/world"})
    assert newer == (
        "run r speaks wire version v2; this crossllm speaks v1: upgrade this crossllm"
        " (seen: crossllm/@wire/r/v2/world)"
    )
    older = refusal("r", {0: "crossllm/r/alive/world"})
    assert older is not None and older.startswith(
        "run r speaks wire version v0; this crossllm speaks v1: downgrade"
    )


# -- `crossllm replay` on bad input: exit 2, saying what and where --------------------------------
def _replay(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["replay", *args])
    return result.exit_code, result.output


def test_replay_refuses_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello\n")
    code, out = _replay(str(bad))
    assert code == 2 and f"{bad}: not an MCAP file" in out
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    code, out = _replay(str(empty))
    assert code == 2 and f"{empty}: not an MCAP file" in out


def test_replay_refuses_a_foreign_mcap_and_another_wire_version(tmp_path: Path) -> None:
    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/chatter", "json", 0)
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    code, out = _replay(str(foreign))
    assert code == 2 and "an MCAP file, but not a crossllm recording" in out
    future = tmp_path / "v2.mcap"
    with future.open("wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("crossllm", {"run_id": RUN, "wire_version": "v2"})
        w.finish()
    code, out = _replay(str(future))
    assert code == 2 and "a recording of wire version v2; this crossllm speaks v1" in out


def test_replay_refuses_a_bad_speed_and_an_empty_recording(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    RecordingWriter(path, RUN).close()
    for speed in ("0", "-1", "fast"):
        code, out = _replay(str(path), "--speed", speed)
        assert code == 2 and "--speed" in out, speed
    code, out = _replay(str(path), "--run-id", "x")
    assert code == 2 and "holds no message" in out


def test_replay_list_prints_each_topic_with_its_schema_count_and_first_fields(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    _write(path)
    code, out = _replay(str(path), "--list")
    assert code == 0, out
    lines = out.splitlines()
    assert lines[0] == f"{path}: run {RUN}, 4 messages on 2 topics (complete)"
    assert lines[3].split()[:3] == ["mystery/thing", "-", "1"] and "(4 bytes, not JSON)" in lines[3]
    assert lines[4].split()[:3] == ["world/status", "RunStatus", "3"]
    assert (
        'schema_version=1, phase="running", round=1,...' in lines[4] and len(lines[4]) == 100
    )  # cut to width


def test_run_record_is_refused_in_process_and_under_a_secure_profile(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["run", "--record", "--in-process", "--out", str(tmp_path / "a")])
    assert result.exit_code == 2 and "--in-process has none" in result.output
    secure = ["run", "--record", "--secure", str(tmp_path), "--out", str(tmp_path / "b")]
    result = CliRunner().invoke(main, secure)
    assert result.exit_code == 2 and "no recorder identity" in result.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # refused before anything started


def test_a_recording_naming_no_valid_run_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "bad-run.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("crossllm", {"run_id": "a/b", "wire_version": "v1"})
        w.finish()
    code, out = _replay(str(path))
    assert code == 2 and f"{path}: the 'crossllm' metadata names no valid run" in out
