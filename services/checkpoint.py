"""Round-boundary checkpoints of a robot's learning state: numpy arrays as raw bytes, the rest JSON.

No pickle: a checkpoint on a shared volume is data, never code. Writes are durable
(services/durable.py: temp file, fsync, rename, fsync of the directory), so a crash or a power
loss mid-write leaves the previous checkpoint intact.

The file is a header, then the payload:

    MAGIC (16 bytes) | SHA-256 of the payload (32 bytes) | payload length (8 bytes, big-endian) | payload
    payload = JSON length (8 bytes, big-endian) | JSON (the tree, each array's dtype, shape, offset) | arrays

The arrays are written as they lie in memory, straight from their buffers (issue #22: the zip of
an .npz that format 1 built copied a 0.9 MB state four times and cost ~60% of a save). With the
digest and the length every truncation and every flipped bit is caught on load, as
`CorruptCheckpoint` naming the file and why. Files of format 1 (`MAGIC_V1`, a zip of `state.json`
and `arrays.npz`) and of the oldest one (a bare zip, by zip's checks only) still load.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from services.durable import durable_write

_ARRAY = "__ndarray__"
MAGIC = b"CROSSLLM-CKPT-2\n"  # the format written: raw arrays after a JSON layout
MAGIC_V1 = b"CROSSLLM-CKPT-1\n"  # read only: the same header before a zip of state.json and arrays.npz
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
    """Write `state` (a tree of dicts, lists, JSON scalars and numeric numpy arrays) to `path`,
    durably; each array's bytes go from its own buffer to the file (hashed, never copied)."""
    arrays: dict[str, np.ndarray] = {}
    meta = _split(state, arrays, "")
    layout: dict[str, list[Any]] = {}
    blocks: list[memoryview] = []
    offset = 0
    for where, array in arrays.items():
        if array.dtype.hasobject:  # it would need pickle to load
            raise TypeError(f"checkpoint array {where} holds Python objects ({array.dtype})")
        block = np.ascontiguousarray(array).reshape(-1).view(np.uint8).data  # 1-D bytes: len = nbytes
        layout[where] = [array.dtype.str, list(array.shape), offset]
        blocks.append(block)
        offset += block.nbytes
    doc = json.dumps({"tree": meta, "arrays": layout}).encode()
    parts: list[bytes | memoryview] = [len(doc).to_bytes(8, "big"), doc, *blocks]
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part)
    size = sum(len(part) for part in parts)
    durable_write(path, [MAGIC + digest.digest() + size.to_bytes(8, "big"), *parts])


def _payload(path: Path, blob: bytes) -> bytes:
    """The verified payload of a checkpoint file's bytes (CorruptCheckpoint when it is not whole)."""
    if blob.startswith(_LEGACY):
        return blob
    if len(blob) < _HEADER:
        raise CorruptCheckpoint(path, f"truncated: {len(blob)} bytes, shorter than the {_HEADER}-byte header")
    if not blob.startswith((MAGIC, MAGIC_V1)):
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


def _arrays_v2(data: bytes) -> tuple[Any, dict[str, np.ndarray]]:
    """The tree and the arrays (views of `data`) of a format-2 payload."""
    size = int.from_bytes(data[:8], "big")
    doc = json.loads(data[8 : 8 + size])
    base, arrays = 8 + size, {}
    for where, (dtype, shape, offset) in doc["arrays"].items():
        kind = np.dtype(dtype)
        if kind.hasobject:
            raise ValueError(f"array {where} of Python objects ({dtype})")
        count = math.prod(shape)
        arrays[where] = np.frombuffer(data, kind, count, base + offset).reshape(shape)
    return doc["tree"], arrays


def _arrays_v1(data: bytes) -> tuple[Any, dict[str, np.ndarray]]:
    """The tree and the arrays of a format-1 (or bare zip) payload."""
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        doc = json.loads(zf.read("state.json"))
        with np.load(io.BytesIO(zf.read("arrays.npz")), allow_pickle=False) as npz:
            return doc["tree"], {p: npz[name] for p, name in doc["names"].items()}


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The state saved at `path`; CorruptCheckpoint (naming the file and why) when it cannot be
    restored, whatever the damage: a reader never gets a half-right state nor a bare traceback."""
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise CorruptCheckpoint(path, f"unreadable: {exc.strerror or exc}") from exc
    data = _payload(path, blob)
    try:
        tree, arrays = _arrays_v2(data) if blob.startswith(MAGIC) else _arrays_v1(data)
        result: dict[str, Any] = _join(tree, arrays)  # copies: no array keeps the file's bytes alive
    except (zipfile.BadZipFile, zipfile.LargeZipFile, KeyError, ValueError, TypeError, EOFError,
            OSError, UnicodeDecodeError) as exc:  # fmt: skip
        raise CorruptCheckpoint(path, f"unreadable content ({type(exc).__name__}: {exc})") from exc
    return result
