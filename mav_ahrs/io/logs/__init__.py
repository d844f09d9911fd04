"""Log readers: .tlog (MAVLink), DataFlash .bin (ArduPilot), ULog .ulg (PX4).

Each streams the file (a chunk at a time) and yields :mod:`mav_ahrs.io.samples` sensor samples plus
the records of :mod:`mav_ahrs.io.logs.records` (references, fixes, events). Bad records are skipped
and counted in the reader's :class:`ReadStats`, never raised.
"""

from __future__ import annotations

from pathlib import Path

from mav_ahrs.io.logs.records import Event, Item, Position, ReadStats, RefAltitude, RefAttitude

ULOG_MAGIC = b"ULog\x01\x12\x35"


def detect_format(path: str | Path) -> str:
    """``tlog``, ``bin`` or ``ulg`` from the file's first bytes (not its name). ValueError otherwise."""
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head.startswith(ULOG_MAGIC):
        return "ulg"
    if head[:3] == b"\xa3\x95\x80":
        return "bin"
    if len(head) >= 9 and head[8] in (0xFE, 0xFD):
        return "tlog"
    if not head:
        raise ValueError(f"{path}: empty file")
    raise ValueError(f"{path}: not a .tlog, DataFlash .bin or ULog file (first bytes {head[:9].hex()})")


__all__ = ["Event", "Item", "Position", "ReadStats", "RefAltitude", "RefAttitude", "detect_format"]
