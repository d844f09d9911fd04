"""Atomic file writes: a crash leaves the old file or the new one, never a mix.

Here, below every room that persists state (the calibration store, the parameter table, the
signing state), so that none of them needs another for it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write_bytes"]


def atomic_write_bytes(
    path: str | Path,
    data: bytes,
    *,
    chunk_size: int = 1 << 16,
    on_chunk: Callable[[int], None] | None = None,
) -> None:
    """Write ``data`` to ``path`` atomically: temp file in the same directory, fsync, ``os.replace``,
    fsync of the directory. ``on_chunk(bytes_written)`` is called after each chunk (a test hook)."""
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)  # a default state directory that does not exist yet
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            for i in range(0, len(data), chunk_size):
                fh.write(data[i : i + chunk_size])
                if on_chunk is not None:
                    fh.flush()
                    on_chunk(min(i + chunk_size, len(data)))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    dfd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
