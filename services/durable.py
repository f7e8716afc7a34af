"""Durable writes: what a service acknowledges (a checkpoint, run.json, the exports) is on disk
first, whole or not at all, even across a power loss.

`os.replace` alone is atomic against a crash of the process but not of the machine: the new
file's data may still be in the page cache when the rename reaches the disk, so after a power
loss the name can point at an empty or torn file, or the rename itself can be lost. Hence the
order (docs/transactions.md): write a temp file in the same directory, flush, fsync it, rename
it over the target, then fsync the directory that holds the new name.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Sequence
from pathlib import Path

SYNC = True  # False only in `make bench`, to measure what the fsyncs cost side by side


def fsync_dir(directory: Path) -> None:
    """Make a rename (or a new file) in `directory` durable (no-op where directories cannot be
    opened, as on Windows)."""
    if not SYNC:
        return
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except (PermissionError, IsADirectoryError):  # pragma: no cover - not on Linux or macOS
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def durable_write(path: Path, data: bytes | Sequence[bytes | memoryview]) -> None:
    """Replace `path` with `data` (or the concatenation of its parts, written one after the
    other: no joined copy), durably: a reader (or a machine coming back from a power loss) sees
    the old content or the new, never a mix; once this returns the new one stays."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # a unique temp name: two writers (pods on a shared volume all run as pid 1) never share one;
    # mode 0o666 less the umask, as open() gives (mkstemp's 0o600 would hide run.json from others)
    temp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as handle:
            for part in [data] if isinstance(data, bytes) else data:
                handle.write(part)
            handle.flush()
            if SYNC:
                os.fsync(handle.fileno())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
