"""Round-boundary checkpoints of a robot's learning state: numpy arrays in .npz, the rest JSON.

No pickle: a checkpoint on a shared volume is data, never code. Writes are durable
(services/durable.py: temp file, fsync, rename, fsync of the directory), so a crash or a power
loss mid-write leaves the previous checkpoint intact.

The file is a header, then the payload (a zip of `state.json` and `arrays.npz`):

    MAGIC (16 bytes) | SHA-256 of the payload (32 bytes) | payload length (8 bytes, big-endian) | payload

Zip's CRC-32 alone misses damage: a flip in a zip header or directory, or a truncation at a
member boundary, can still open (or fail with a traceback naming no file). With the digest and
the length every truncation and every flipped bit is caught on load, as `CorruptCheckpoint`
naming the file and why. Files of the older format (a bare zip) still load, by zip's checks only.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from services.durable import durable_write

_ARRAY = "__ndarray__"
MAGIC = b"CROSSLLM-CKPT-1\n"
_HEADER = len(MAGIC) + 32 + 8
_LEGACY = b"PK\x03\x04"  # a checkpoint written before the digest: a bare zip


class CorruptCheckpoint(ValueError):
    """A checkpoint file that cannot be restored (truncated, bit-flipped, unreadable); the
    message names the file and says what is wrong with it."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = path, reason


def _split(tree: Any, arrays: dict[str, np.ndarray], path: str) -> Any:
    if isinstance(tree, np.ndarray):
        arrays[path] = tree
        return {_ARRAY: path}
    if isinstance(tree, dict):
        return {str(k): _split(v, arrays, f"{path}/{k}") for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return [_split(v, arrays, f"{path}/{i}") for i, v in enumerate(tree)]
    if isinstance(tree, np.generic):
        return tree.item()
    return tree


def _join(tree: Any, arrays: Any) -> Any:
    if isinstance(tree, dict):
        if set(tree) == {_ARRAY}:
            return np.array(arrays[tree[_ARRAY]])
        return {k: _join(v, arrays) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_join(v, arrays) for v in tree]
    return tree


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    arrays: dict[str, np.ndarray] = {}
    meta = _split(state, arrays, "")
    buffer = io.BytesIO()
    np.savez(buffer, *arrays.values())  # stored as arr_0, arr_1, ... in insertion order
    names = {p: f"arr_{i}" for i, p in enumerate(arrays)}
    payload = io.BytesIO()
    with zipfile.ZipFile(payload, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("state.json", json.dumps({"tree": meta, "names": names}))
        zf.writestr("arrays.npz", buffer.getvalue())
    data = payload.getvalue()
    header = MAGIC + hashlib.sha256(data).digest() + len(data).to_bytes(8, "big")
    durable_write(path, header + data)


def _payload(path: Path, blob: bytes) -> bytes:
    """The verified payload of a checkpoint file's bytes (CorruptCheckpoint when it is not whole)."""
    if blob.startswith(_LEGACY):
        return blob
    if len(blob) < _HEADER:
        raise CorruptCheckpoint(path, f"truncated: {len(blob)} bytes, shorter than the {_HEADER}-byte header")
    if not blob.startswith(MAGIC):
        raise CorruptCheckpoint(path, "not a checkpoint (its first bytes are not the checkpoint header)")
    digest, size = blob[len(MAGIC) : len(MAGIC) + 32], int.from_bytes(blob[_HEADER - 8 : _HEADER], "big")
    data = blob[_HEADER:]
    if len(data) != size:
        raise CorruptCheckpoint(
            path, f"truncated or extended: {len(data)} payload bytes, the header says {size}"
        )
    if hashlib.sha256(data).digest() != digest:
        raise CorruptCheckpoint(path, "SHA-256 mismatch: the payload is damaged")
    return data


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The state saved at `path`; CorruptCheckpoint (naming the file and why) when it cannot be
    restored, whatever the damage: a reader never gets a half-right state nor a bare traceback."""
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise CorruptCheckpoint(path, f"unreadable: {exc.strerror or exc}") from exc
    data = _payload(path, blob)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            doc = json.loads(zf.read("state.json"))
            with np.load(io.BytesIO(zf.read("arrays.npz")), allow_pickle=False) as npz:
                arrays = {p: npz[name] for p, name in doc["names"].items()}
        result: dict[str, Any] = _join(doc["tree"], arrays)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, KeyError, ValueError, TypeError, EOFError,
            OSError, UnicodeDecodeError) as exc:  # fmt: skip
        raise CorruptCheckpoint(path, f"unreadable content ({type(exc).__name__}: {exc})") from exc
    return result
