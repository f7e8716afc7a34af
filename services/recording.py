"""A run's bus traffic as an MCAP file (`recording.mcap`): the format the recorder writes and
`crossllm replay` reads. No Zenoh here: the recorder and replay bring the samples.

Why MCAP: rosbag2's default storage and what Foxglove opens; append-only and chunked, so a
recorder killed mid-run (kill -9) leaves a file readable up to its last complete chunk.

The layout (docs/recording.md):

- one channel per concrete key, its topic the key after the run id (`robot/r1/step`), so a
  Foxglove user plots one robot's field, and the recording of a replay (another run id) has the
  same topics; the channel's metadata keeps the full key, its registry pattern, run id and wire
  version;
- message encoding `json`, the payload bytes exactly as they travelled; schema encoding
  `jsonschema`, the contract's JSON Schema (contracts.docs.model_schema), one schema per model;
  a key the registry does not know is recorded on a channel without schema (encoding `unknown`);
- `log_time` = when the sample arrived at the recorder, `publish_time` = the signature's
  timestamp (the sender's clock), else the router's Zenoh timestamp, else the arrival time;
  `sequence` = the arrival order (from 1);
- the channel `signatures` holds one record per message, same sequence: the sender, instance
  and counter of its signing attachment and the attachment itself (base64), so a recording and
  the run's key still prove who sent what;
- metadata `crossllm` (run id, wire version, recorder) at the start, and `crossllm.config` (the
  world's resolved configuration) once the world answered.

Chunks are closed every CHUNK_BYTES or FLUSH_S, whichever comes first, and written through to
the operating system: a kill -9 loses at most that much.
"""

from __future__ import annotations

import base64
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import orjson
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from contracts import keys
from contracts.docs import model_schema
from contracts.registry import topic_for
from services.bus.signing import parse

FILE_NAME = "recording.mcap"
LIBRARY = "crossllm-recorder"
SIGNATURES = "signatures"
UNKNOWN_ENCODING = "unknown"  # a key the registry does not know: its bytes, as they came
CHUNK_BYTES = 256 * 1024
FLUSH_S = 1.0
META = "crossllm"
META_CONFIG = "crossllm.config"
_SIGNATURE_SCHEMA = {
    "title": "Signature",
    "description": "The signing attachment of the message with the same sequence (services/bus/signing.py).",
    "type": "object",
    "properties": {
        "sequence": {"type": "integer"}, "key": {"type": "string"}, "sender": {"type": "string"},
        "instance": {"type": "string"}, "counter": {"type": "integer"}, "signed_ms": {"type": "integer"},
        "attachment": {"type": "string", "contentEncoding": "base64"},
    },
}  # fmt: skip


class RecordingError(ValueError):
    """A file that is not a readable crossllm recording: says what, and where."""


# -- writing ---------------------------------------------------------------------------------
class RecordingWriter:
    """Appends samples to an MCAP file; thread-safe (Zenoh calls `add` from its threads)."""

    def __init__(self, path: Path, run_id: str, recorder: str = "recorder") -> None:
        self.path = path
        self.run_id = run_id
        self.count = 0
        self._file: IO[bytes] = path.open("wb")
        self._mcap = Writer(self._file, chunk_size=1 << 40, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library=LIBRARY)
        self._mcap.add_metadata(
            META, {"run_id": run_id, "wire_version": keys.VERSION[1:], "recorder": recorder,
                   "started_ns": str(time.time_ns())},
        )  # fmt: skip
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._pending = 0
        self._flushed_at = time.monotonic()
        self._closed = False
        sig_schema = self._mcap.register_schema("Signature", "jsonschema", orjson.dumps(_SIGNATURE_SCHEMA))
        self._signatures = self._mcap.register_channel(SIGNATURES, "json", sig_schema, {"kind": "signatures"})
        self._flush()  # the header and the first metadata are on disk before any message

    def _channel(self, key: str) -> int:
        channel = self._channels.get(key)
        if channel is not None:
            return channel
        topic = topic_for(key)
        tail = keys.tail_of(key)
        meta = {"key": key, "run_id": keys.run_of(key), "wire_version": keys.VERSION[1:],
                "pattern": topic.short if topic else "(unregistered)"}  # fmt: skip
        if topic is None:
            channel = self._mcap.register_channel(tail, UNKNOWN_ENCODING, 0, meta)
        else:
            name = topic.model.__name__
            schema = self._schemas.get(name)
            if schema is None:
                schema = self._mcap.register_schema(
                    name, "jsonschema", orjson.dumps(model_schema(topic.model))
                )
                self._schemas[name] = schema
            channel = self._mcap.register_channel(tail, "json", schema, meta)
        self._channels[key] = channel
        return channel

    def add(self, key: str, payload: bytes, attachment: bytes | None, received_ns: int,
            zenoh_ns: int | None = None) -> bool:  # fmt: skip
        """Record one sample of the run; False (not recorded) for a key outside the run's space."""
        try:
            if keys.run_of(key) != self.run_id:
                return False
        except ValueError:
            return False
        signature = parse(attachment) if attachment else None
        published = signature.timestamp_ms * 1_000_000 if signature else (zenoh_ns or received_ns)
        with self._lock:
            if self._closed:
                return False
            self.count += 1
            channel = self._channel(key)
            self._mcap.add_message(channel, received_ns, payload, published, self.count & 0xFFFFFFFF)
            record: dict[str, Any] = {"sequence": self.count, "key": key}
            if signature is not None:
                record |= {"sender": signature.sender, "instance": signature.instance.hex(),
                           "counter": signature.counter, "signed_ms": signature.timestamp_ms}  # fmt: skip
            if attachment:
                record["attachment"] = base64.b64encode(attachment).decode()
            self._mcap.add_message(self._signatures, received_ns, orjson.dumps(record), published,
                                   self.count & 0xFFFFFFFF)  # fmt: skip
            self._pending += len(payload) + 200
            if self._pending >= CHUNK_BYTES:
                self._flush()
        return True

    def add_config(self, config: dict[str, Any]) -> None:
        """The world's resolved configuration (a replay serves it to the live view)."""
        with self._lock:
            if not self._closed:
                self._mcap.add_metadata(META_CONFIG, {"json": json.dumps(config, sort_keys=True)})
                self._flush()

    def tick(self) -> None:
        """Close the chunk in progress if FLUSH_S passed since the last one (call it periodically)."""
        with self._lock:
            if not self._closed and self._pending and time.monotonic() - self._flushed_at >= FLUSH_S:
                self._flush()

    def _flush(self) -> None:
        self._mcap.flush()  # the chunk in progress, written out and flushed to the OS
        self._pending = 0
        self._flushed_at = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer (a complete, indexed file); safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._mcap.finish()
            finally:
                self._file.close()


# -- reading ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Entry:
    """One recorded message: its key, bytes and times, and what signed it."""

    sequence: int
    key: str
    payload: bytes
    log_ns: int
    publish_ns: int
    sender: str = ""
    counter: int = 0

    @property
    def tail(self) -> str:
        return keys.tail_of(self.key)


@dataclass
class Recording:
    """What a recording holds; `complete` is False for a file cut short (a killed recorder)."""

    path: Path
    run_id: str
    entries: list[Entry] = field(default_factory=list)
    config: dict[str, Any] | None = None
    complete: bool = False
    problem: str = ""  # why reading stopped early, when it did
    channels: dict[str, tuple[str, str]] = field(default_factory=dict)  # topic -> (schema, encoding)


def read_recording(path: Path) -> Recording:
    """Every message of a crossllm recording, in arrival order, up to its last complete chunk.
    RecordingError for a file that is not MCAP, not a crossllm recording, or of another wire
    version."""
    try:
        stream = path.open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read it: {exc.strerror or exc}") from exc
    with stream:
        return _read(path, stream)


def _read(path: Path, stream: IO[bytes]) -> Recording:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    meta: dict[str, str] | None = None
    config: dict[str, Any] | None = None
    data: dict[int, Message] = {}
    signatures: dict[int, dict[str, Any]] = {}
    complete, problem = False, ""
    seen_any = False
    try:
        for record in StreamReader(stream, validate_crcs=True).records:
            seen_any = True
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Metadata):
                if record.name == META:
                    meta = dict(record.metadata)
                    _check_version(path, meta)
                elif record.name == META_CONFIG:
                    config = _config(path, record.metadata)
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise RecordingError(f"{path}: a message on channel {record.channel_id}, never declared")
                if channel.topic == SIGNATURES:
                    signatures[record.sequence] = _json(path, record.data, "a signature record")
                else:
                    data[record.sequence] = record
        complete = True
    except RecordingError:
        raise
    except Exception as exc:  # a cut or damaged file fails in mcap, struct, zstd or lz4: readable up to here
        if not seen_any:
            raise RecordingError(f"{path}: not an MCAP file ({type(exc).__name__}: {exc})") from exc
        what = f"{type(exc).__name__}: {exc}" if str(exc) else f"{type(exc).__name__}: end of file"
        problem = f"cut short or damaged after its last complete chunk ({what})"
    if meta is None:
        raise RecordingError(f"{path}: an MCAP file, but not a crossllm recording (no '{META}' metadata)")
    run_id = meta.get("run_id", "")
    out = Recording(path, run_id, config=config, complete=complete, problem=problem)
    for channel in channels.values():
        schema = schemas.get(channel.schema_id)
        out.channels[channel.topic] = (schema.name if schema else "", channel.message_encoding)
    for sequence in sorted(data):
        message = data[sequence]
        channel = channels[message.channel_id]
        key = channel.metadata.get("key", "")
        try:
            if keys.run_of(key) != run_id:
                raise ValueError(f"not of run {run_id}")
        except ValueError as exc:
            raise RecordingError(f"{path}: channel {channel.topic!r} has key {key!r}: {exc}") from exc
        sig = signatures.get(sequence, {})
        out.entries.append(Entry(sequence, key, message.data, message.log_time, message.publish_time,
                                 str(sig.get("sender", "")), int(sig.get("counter", 0))))  # fmt: skip
    return out


def _check_version(path: Path, meta: dict[str, str]) -> None:
    version = meta.get("wire_version", "?")
    if version != keys.VERSION[1:]:
        raise RecordingError(
            f"{path}: a recording of wire version {version}; this crossllm speaks {keys.VERSION[1:]}"
        )
    try:
        keys.check_chunk(meta.get("run_id", ""), "run id")
    except ValueError as exc:
        raise RecordingError(f"{path}: the '{META}' metadata names no valid run: {exc}") from exc


def _json(path: Path, data: bytes, what: str) -> dict[str, Any]:
    try:
        doc = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise RecordingError(f"{path}: {what} is not JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise RecordingError(f"{path}: {what} is not a JSON object")
    return doc


def _config(path: Path, metadata: dict[str, str]) -> dict[str, Any]:
    return _json(path, metadata.get("json", "").encode(), f"the '{META_CONFIG}' metadata")


def field_table(rec: Recording, width: int = 100) -> str:
    """The recording as a viewer lists it: per topic its schema, message count and the fields of
    its first message, decoded (what Foxglove's topic list and raw-message panel show)."""
    counts: dict[str, int] = {}
    first: dict[str, Entry] = {}
    for entry in rec.entries:
        counts[entry.tail] = counts.get(entry.tail, 0) + 1
        first.setdefault(entry.tail, entry)
    state = "complete" if rec.complete else rec.problem
    lines = [f"{rec.path}: run {rec.run_id}, {len(rec.entries)} messages on {len(counts)} topics ({state})",
             f"{'topic':<28} {'schema':<16} {'count':>6}  first message", "-" * width]  # fmt: skip
    for tail in sorted(counts):
        schema, _ = rec.channels.get(tail, ("", ""))
        try:
            doc = orjson.loads(first[tail].payload)
            sample = (
                ", ".join(f"{k}={json.dumps(v)}" for k, v in doc.items())
                if isinstance(doc, dict)
                else str(doc)
            )
        except orjson.JSONDecodeError:
            sample = f"({len(first[tail].payload)} bytes, not JSON)"
        line = f"{tail:<28} {schema or '-':<16} {counts[tail]:>6}  {sample}"
        lines.append(line if len(line) <= width else line[: width - 3] + "...")
    return "\n".join(lines) + "\n"


# -- replaying -------------------------------------------------------------------------------
def with_run_id(payload: bytes, old: str, new: str) -> bytes:
    """The payload with every `run_id` field that names `old` (at any depth: the rows of a batch
    carry one) set to `new`; the very same bytes when there is none (or it is not JSON)."""
    if b'"run_id"' not in payload:
        return payload
    try:
        doc = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return payload
    changed = False
    stack = [doc]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            if item.get("run_id") == old:
                item["run_id"] = new
                changed = True
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return orjson.dumps(doc) if changed else payload


def schedule(entries: list[Entry], speed: float) -> Iterator[tuple[float, Entry]]:
    """Each entry with its send time in seconds from the start: its receive time in the
    recording, relative to the first, divided by `speed`."""
    if speed <= 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    if not entries:
        return
    start = entries[0].log_ns
    for entry in entries:
        yield max(0.0, (entry.log_ns - start) / 1e9 / speed), entry
