"""Proof of the sender: every sample, query and reply of a run signed with the run's key.

The launcher creates a per-run key (32 random bytes, `RUN_DIR/run.key`, mode 0600 from its first
byte) and hands each service its path in CROSSLLM_RUN_KEY_FILE, never the key itself. A bus with
the key signs what it sends and drops what fails `verify` before decoding it, counted under the
edge reasons `unsigned` (no signature), `forged` (a signature that does not verify, or a malformed
one) and `replayed` (a signature seen before by the same receiver, or older/newer than
`WINDOW_S`). The signature proves membership of the run: anyone holding the key can sign as any
sender (the secure profile's ACL binds identities); a reader without the key reads but is not
protected. Pure: no zenoh, no asyncio, no logging.

The attachment (bytes, in Zenoh's attachment of the sample, query or reply):

    b"CL1" | u8 len(sender) | sender (utf-8) | instance (16 bytes) | counter (u64 BE)
          | timestamp_ms (u64 BE, Unix time) | mac (32 bytes)

and `mac = HMAC-SHA256(key, kind | u32 BE len(key_expr) | key_expr (utf-8) | header | payload)`,
where `kind` is b"P" (a put), b"Q" (a query request) or b"R" (a query reply) and `header` is the
attachment up to (without) the mac. `instance` is random per signing process and `counter`
counts its signatures from 1, so every publication, a re-sent one too, is new.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import os
import secrets
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from services.bus.core import BusError

KEY_FILE_ENV = "CROSSLLM_RUN_KEY_FILE"
"""Where a service finds the run key (a path; the key itself never travels in env or argv)."""
KEY_FILE_NAME = "run.key"
KEY_BYTES = 32
MAGIC = b"CL1"
INSTANCE_BYTES = 16
MAC_BYTES = 32
MAX_SENDER_BYTES = 64
WINDOW_S = 30.0
"""A signature older or newer than this (by its timestamp) is `replayed`: the run's machines
share a clock (one host, or one cluster's NTP)."""
WINDOW_COUNTERS = 16_384
"""Per sender instance, how far behind its newest counter a signature may still arrive (Zenoh
delivers one session's samples in order; this absorbs interleaving across callback threads)."""
MAX_INSTANCES = 1_024
"""Sender instances a window remembers (the least recently seen is forgotten first; its old
signatures are then still refused by their timestamps)."""

Kind = Literal[b"P", b"Q", b"R"]
PUT: Kind = b"P"
QUERY: Kind = b"Q"
REPLY: Kind = b"R"
Reason = Literal["unsigned", "forged", "replayed"]
SIGNATURE_REASONS: frozenset[str] = frozenset({"unsigned", "forged", "replayed"})

_FIXED = struct.Struct(">QQ")  # counter, timestamp_ms


class RunKeyError(BusError):
    """The run key file is missing, unreadable, of the wrong size, or readable by others."""


def create_key_file(path: str | Path) -> Path:
    """A fresh key at `path` (an earlier one is removed first): created with O_EXCL and mode 0600,
    so it is never readable by others, not even between its creation and a chmod."""
    path = Path(path)
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask said
        os.write(fd, secrets.token_bytes(KEY_BYTES))
    finally:
        os.close(fd)
    return path


def load_key(path: str | Path) -> bytes:
    """The key in `path`: exactly KEY_BYTES bytes, in a file no other user may read (nor its
    group write)."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except OSError as exc:
        raise RunKeyError(f"cannot read the run key {path}: {exc.strerror or exc}") from exc
    if mode & 0o027:  # group-read is allowed: Kubernetes' fsGroup adds it to a Secret's files
        raise RunKeyError(f"the run key {path} is readable by others (mode {mode & 0o777:o}): chmod 600 it")
    if len(data) != KEY_BYTES:
        raise RunKeyError(f"the run key {path} holds {len(data)} bytes, not {KEY_BYTES}")
    return data


def key_from_env(env: Mapping[str, str] | None = None) -> bytes | None:
    """The key CROSSLLM_RUN_KEY_FILE points at; None when it is unset (an unsigned process)."""
    env = os.environ if env is None else env
    path = env.get(KEY_FILE_ENV, "").strip()
    return load_key(path) if path else None


def mac_of(key: bytes, kind: bytes, key_expr: str, header: bytes, payload: bytes) -> bytes:
    """The HMAC-SHA256 of one message (see the module's docstring for the layout)."""
    return _mac(hmac.new(key, digestmod=hashlib.sha256), kind, key_expr, header, payload)


def _mac(keyed: hmac.HMAC, kind: bytes, key_expr: str, header: bytes, payload: bytes) -> bytes:
    """`mac_of` from a keyed HMAC object (copied: the key's two pads are hashed once, not per message)."""
    mac = keyed.copy()
    expr = key_expr.encode()
    mac.update(b"".join((kind, struct.pack(">I", len(expr)), expr, header)))
    mac.update(payload)
    return mac.digest()


@dataclass(frozen=True)
class Signature:
    """The parsed fields of an attachment."""

    sender: str
    instance: bytes
    counter: int
    timestamp_ms: int
    header: bytes
    mac: bytes


def parse(attachment: bytes) -> Signature | None:
    """The attachment's fields, or None when it is not one of ours (malformed)."""
    if len(attachment) < len(MAGIC) + 1 or not attachment.startswith(MAGIC):
        return None
    n = attachment[len(MAGIC)]
    start = len(MAGIC) + 1
    if n > MAX_SENDER_BYTES or len(attachment) != start + n + INSTANCE_BYTES + _FIXED.size + MAC_BYTES:
        return None
    try:
        sender = attachment[start : start + n].decode()
    except UnicodeDecodeError:
        return None
    at = start + n
    instance = attachment[at : at + INSTANCE_BYTES]
    counter, timestamp_ms = _FIXED.unpack_from(attachment, at + INSTANCE_BYTES)
    cut = len(attachment) - MAC_BYTES
    return Signature(sender, instance, counter, timestamp_ms, attachment[:cut], attachment[cut:])


class Signer:
    """Signs for one process: a random instance, a counter from 1, the wall clock."""

    def __init__(self, key: bytes, sender: str, clock: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_BYTES:
            raise RunKeyError(f"a run key has {KEY_BYTES} bytes, not {len(key)}")
        raw = sender.encode()[:MAX_SENDER_BYTES]
        self.sender = raw.decode(errors="ignore")
        self.instance = secrets.token_bytes(INSTANCE_BYTES)
        self._keyed = hmac.new(key, digestmod=hashlib.sha256)
        self._prefix = MAGIC + bytes([len(self.sender.encode())]) + self.sender.encode() + self.instance
        self._counter = itertools.count(1)  # next() is atomic under the GIL: Zenoh threads sign too
        self._clock = clock

    def __repr__(self) -> str:  # never the key
        return f"Signer(sender={self.sender!r})"

    def sign(self, kind: Kind, key_expr: str, payload: bytes) -> bytes:
        """The attachment of one new message."""
        header = self._prefix + _FIXED.pack(next(self._counter), int(self._clock() * 1000))
        return header + _mac(self._keyed, kind, key_expr, header, payload)


class ReplayWindow:
    """The (instance, counter) pairs one receiver has accepted, bounded: per instance the
    counters within WINDOW_COUNTERS of its newest, at most MAX_INSTANCES instances (LRU).
    Thread-safe (Zenoh runs callbacks on several threads)."""

    def __init__(self, counters: int = WINDOW_COUNTERS, instances: int = MAX_INSTANCES) -> None:
        self.counters = counters
        self.instances = instances
        self._seen: OrderedDict[bytes, tuple[int, set[int]]] = OrderedDict()
        self._lock = threading.Lock()

    def admit(self, instance: bytes, counter: int) -> bool:
        """True the first time (instance, counter) comes within the window; False for a repeat or
        one too far behind the instance's newest."""
        with self._lock:
            entry = self._seen.get(instance)
            if entry is None:
                self._seen[instance] = (counter, {counter})
                if len(self._seen) > self.instances:
                    self._seen.popitem(last=False)
                return True
            self._seen.move_to_end(instance)
            high, seen = entry
            if counter <= high - self.counters or counter in seen:
                return False
            seen.add(counter)
            if counter > high:
                high = counter
                if len(seen) > 2 * self.counters:  # amortised pruning of what fell behind
                    seen.intersection_update(range(high - self.counters + 1, high + 1))
                self._seen[instance] = (high, seen)
            return True


class Verifier:
    """Checks attachments against the run key; `check` returns the Signature or a reason."""

    def __init__(
        self, key: bytes, window_s: float = WINDOW_S, clock: Callable[[], float] = time.time
    ) -> None:
        if len(key) != KEY_BYTES:
            raise RunKeyError(f"a run key has {KEY_BYTES} bytes, not {len(key)}")
        self._keyed = hmac.new(key, digestmod=hashlib.sha256)
        self.window_s = window_s
        self._clock = clock

    def __repr__(self) -> str:  # never the key
        return "Verifier()"

    def check(
        self, kind: Kind, key_expr: str, payload: bytes, attachment: bytes | None, window: ReplayWindow
    ) -> Signature | Reason:
        """The signature when `attachment` proves the message (and it is new to `window`)."""
        if attachment is None or not attachment:
            return "unsigned"
        signature = parse(attachment)
        if signature is None:
            return "forged"
        expected = _mac(self._keyed, kind, key_expr, signature.header, payload)
        if not hmac.compare_digest(expected, signature.mac):
            return "forged"
        if abs(self._clock() * 1000 - signature.timestamp_ms) > self.window_s * 1000:
            return "replayed"
        if not window.admit(signature.instance, signature.counter):
            return "replayed"
        return signature


@dataclass(frozen=True)
class RunAuth:
    """What a keyed bus holds: its signer and its verifier (one key, one sender name)."""

    signer: Signer
    verifier: Verifier

    @classmethod
    def from_key(cls, key: bytes, sender: str) -> RunAuth:
        return cls(Signer(key, sender), Verifier(key))


OPEN_QUERIES = frozenset({"world/config", "board/history", "metrics/state", "metrics/summaries"})
"""Read-only queries (by short pattern) a keyed queryable answers without a signed request, so
that outside readers need no key; their replies are signed all the same. Every other query (a slot
claim, a stop) changes the run and obeys only signed requests."""
