"""Round-boundary checkpoints of a robot's learning state: numpy arrays in .npz, the rest JSON.

No pickle: a checkpoint on a shared volume is data, never code. Writes are atomic (temp file,
then rename), so a crash mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

_ARRAY = "__ndarray__"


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("state.json", json.dumps({"tree": meta, "names": names}))
        zf.writestr("arrays.npz", buffer.getvalue())
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    with zipfile.ZipFile(path) as zf:
        doc = json.loads(zf.read("state.json"))
        with np.load(io.BytesIO(zf.read("arrays.npz")), allow_pickle=False) as npz:
            arrays = {p: npz[name] for p, name in doc["names"].items()}
    result: dict[str, Any] = _join(doc["tree"], arrays)
    return result
