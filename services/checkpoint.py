"""Round-boundary checkpoints of a robot's learning state: numpy arrays as raw bytes, the rest JSON.

No pickle: a checkpoint on a shared volume is data, never code. Writes are durable
(services/durable.py: temp file, fsync, rename, fsync of the directory), so a crash or a power
loss mid-write leaves the previous checkpoint intact.

The file is a header, then the payload:

    MAGIC (16 bytes) | SHA-256 of the JSON (32 bytes) | payload length (8 bytes, big-endian) | payload
    payload = JSON length (8 bytes, big-endian) | JSON (the tree; each array's dtype, shape, offset
              and SHA-256) | the arrays' bytes

The arrays are written as they lie in memory, straight from their buffers (issue #22: the zip of
an .npz that format 1 built copied a 0.9 MB state four times and cost ~60% of a save). With the
digests and the length every truncation and every flipped bit is caught on load, as
`CorruptCheckpoint` naming the file and why.

A checkpoint may refer to a full one beside it (`base`, format 3): an array whose bytes the base
holds under the same path (equal SHA-256) is not written again, its offset is null and the JSON
names the base file. A robot's policy checkpoint refers to the round checkpoint of the same
boundary, whose learner (networks, replay buffer, optimizer) it shares: ~50 KB written instead
of ~0.95 MB. Only a full checkpoint can be a base (no chains), and a base that is missing or damaged,
or no longer holds the array, makes the checkpoint that refers to it unusable (CorruptCheckpoint).

Files of format 2 (one SHA-256 of the whole payload, no base), of format 1 (`MAGIC_V1`, a zip of
`state.json` and `arrays.npz`) and of the oldest one (a bare zip, by zip's checks only) still load.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.durable import durable_write

_ARRAY = "__ndarray__"
MAGIC = b"CROSSLLM-CKPT-3\n"  # the format written: raw arrays after a JSON layout, each with its digest
MAGIC_V2 = b"CROSSLLM-CKPT-2\n"  # read only: one digest of the whole payload, no base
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


@dataclass(frozen=True)
class Saved:
    """A full checkpoint as written: what a later one may refer to (`save_checkpoint(base=...)`)."""

    path: Path
    digests: dict[str, str]  # tree path -> the SHA-256 (hex) of that array's bytes


def save_checkpoint(path: Path, state: dict[str, Any], base: Saved | None = None) -> Saved | None:
    """Write `state` (a tree of dicts, lists, JSON scalars and numeric numpy arrays) to `path`,
    durably; each array's bytes go from its own buffer to the file (hashed, never copied), unless
    `base` (a full checkpoint in the same directory) holds the same bytes under the same path.
    Returns what a later checkpoint may refer to: a Saved for a full one, None for one that
    refers to `base` (no chains)."""
    if base is not None and base.path.parent != path.parent:
        raise ValueError(f"a checkpoint refers to a base in its own directory, not {base.path}")
    arrays: dict[str, np.ndarray] = {}
    meta = _split(state, arrays, "")
    layout: dict[str, list[Any]] = {}
    blocks: list[memoryview] = []
    digests: dict[str, str] = {}
    offset, shared = 0, False
    for where, array in arrays.items():
        if array.dtype.hasobject:  # it would need pickle to load
            raise TypeError(f"checkpoint array {where} holds Python objects ({array.dtype})")
        block = np.ascontiguousarray(array).reshape(-1).view(np.uint8).data  # 1-D bytes: len = nbytes
        digest = digests[where] = hashlib.sha256(block).hexdigest()
        if base is not None and base.digests.get(where) == digest:
            layout[where] = [array.dtype.str, list(array.shape), None, digest]
            shared = True
            continue
        layout[where] = [array.dtype.str, list(array.shape), offset, digest]
        blocks.append(block)
        offset += block.nbytes
    body: dict[str, Any] = {"tree": meta, "arrays": layout}
    if shared:
        assert base is not None
        body["base"] = base.path.name
    doc = json.dumps(body).encode()
    size = 8 + len(doc) + offset
    header = MAGIC + hashlib.sha256(doc).digest() + size.to_bytes(8, "big")
    durable_write(path, [header, len(doc).to_bytes(8, "big"), doc, *blocks])
    return None if shared else Saved(path, digests)


def _payload(path: Path, blob: bytes) -> bytes:
    """The payload of a checkpoint file's bytes, its length checked, and for formats 1 and 2 its
    digest (CorruptCheckpoint when it is not whole; format 3's digests are checked by part)."""
    if blob.startswith(_LEGACY):
        return blob
    if len(blob) < _HEADER:
        raise CorruptCheckpoint(path, f"truncated: {len(blob)} bytes, shorter than the {_HEADER}-byte header")
    if not blob.startswith((MAGIC, MAGIC_V2, MAGIC_V1)):
        raise CorruptCheckpoint(path, "not a checkpoint (its first bytes are not the checkpoint header)")
    digest, size = blob[len(MAGIC) : len(MAGIC) + 32], int.from_bytes(blob[_HEADER - 8 : _HEADER], "big")
    data = blob[_HEADER:]
    if len(data) != size:
        raise CorruptCheckpoint(
            path, f"truncated or extended: {len(data)} payload bytes, the header says {size}"
        )
    if not blob.startswith(MAGIC) and hashlib.sha256(data).digest() != digest:
        raise CorruptCheckpoint(path, "SHA-256 mismatch: the payload is damaged")
    return data


def _arrays_v3(
    path: Path, digest: bytes, data: bytes, as_base: bool = False
) -> tuple[Any, dict[str, np.ndarray], dict[str, str]]:
    """The tree, the arrays and their digests of a format-3 payload, each array checked against
    its digest; the ones it shares with its base taken from there. `as_base`: it is read as
    another one's base, which must not refer to a base itself."""
    size = int.from_bytes(data[:8], "big")
    doc_bytes = data[8 : 8 + size]
    if len(doc_bytes) != size or hashlib.sha256(doc_bytes).digest() != digest:
        raise CorruptCheckpoint(path, "SHA-256 mismatch: the layout is damaged")
    doc = json.loads(doc_bytes)
    if as_base and "base" in doc:
        raise CorruptCheckpoint(path, "refers to a base itself")
    start, arrays, digests = 8 + size, {}, {}
    base: tuple[dict[str, np.ndarray], dict[str, str]] | None = None
    for where, (dtype, shape, offset, want) in doc["arrays"].items():
        kind = np.dtype(dtype)
        if kind.hasobject:
            raise ValueError(f"array {where} of Python objects ({dtype})")
        digests[where] = want
        if offset is None:
            if base is None:
                base = _base_arrays(path, doc.get("base"))
            if base[1].get(where) != want:  # the base's arrays were checked against its digests
                raise CorruptCheckpoint(path, f"its base {doc.get('base')} no longer holds array {where}")
            arrays[where] = base[0][where]
            continue
        count, end = math.prod(shape), start + offset + math.prod(shape) * kind.itemsize
        block = memoryview(data)[start + offset : end]
        if end > len(data) or hashlib.sha256(block).hexdigest() != want:
            raise CorruptCheckpoint(path, f"SHA-256 mismatch: array {where} is damaged")
        arrays[where] = np.frombuffer(data, kind, count, start + offset).reshape(shape)
    return doc["tree"], arrays, digests


def _base_arrays(path: Path, name: Any) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The arrays, and their digests, of the full checkpoint `name` beside `path`
    (CorruptCheckpoint of `path`, naming its base and why, when that one cannot serve)."""
    if not isinstance(name, str) or "/" in name or name in ("", ".", ".."):
        raise CorruptCheckpoint(path, f"refers to no usable base ({name!r})")
    base = path.parent / name
    try:
        blob = base.read_bytes()
        if not blob.startswith(MAGIC):
            raise CorruptCheckpoint(base, "not a checkpoint of format 3")
        _, arrays, digests = _arrays_v3(base, blob[len(MAGIC) : len(MAGIC) + 32], _payload(base, blob), True)
        return arrays, digests
    except OSError as exc:
        raise CorruptCheckpoint(path, f"its base {name} is unreadable: {exc.strerror or exc}") from exc
    except CorruptCheckpoint as exc:
        raise CorruptCheckpoint(path, f"its base {name} is unusable: {exc.reason}") from exc
    except ValueError as exc:
        raise CorruptCheckpoint(path, f"its base {name} is unusable: {exc}") from exc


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
        if blob.startswith(MAGIC):
            tree, arrays, _ = _arrays_v3(path, blob[len(MAGIC) : len(MAGIC) + 32], data)
        elif blob.startswith(MAGIC_V2):
            tree, arrays = _arrays_v2(data)
        else:
            tree, arrays = _arrays_v1(data)
        result: dict[str, Any] = _join(tree, arrays)  # copies: no array keeps the file's bytes alive
    except CorruptCheckpoint:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, KeyError, ValueError, TypeError, EOFError,
            OSError, UnicodeDecodeError) as exc:  # fmt: skip
        raise CorruptCheckpoint(path, f"unreadable content ({type(exc).__name__}: {exc})") from exc
    return result
