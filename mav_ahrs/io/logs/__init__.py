"""Log readers: .tlog (MAVLink), DataFlash .bin (ArduPilot), ULog .ulg (PX4).

Each streams the file (a chunk at a time) and yields :mod:`mav_ahrs.io.samples` sensor samples plus
the records of :mod:`mav_ahrs.io.logs.records` (references, fixes, events). Bad records are skipped
and counted in the reader's :class:`ReadStats`, never raised.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from mav_ahrs.io.logs.records import Event, Item, Position, ReadStats, RefAltitude, RefAttitude

if TYPE_CHECKING:
    from mav_ahrs.io.mavlink.decode import IngestConfig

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


def open_source(path: Path, fmt: str, ingest_cfg: IngestConfig | None = None) -> Any:
    """The reader of one log (``fmt`` from :func:`detect_format`); a .tlog needs ``ingest_cfg``."""
    if fmt == "tlog":
        from mav_ahrs.io.logs.tlog import TlogSource

        assert ingest_cfg is not None
        return TlogSource(path, ingest_cfg)
    if fmt == "bin":
        from mav_ahrs.io.logs.dataflash import DataflashSource

        return DataflashSource(path)
    from mav_ahrs.io.logs.ulog import UlogSource

    return UlogSource(path)


__all__ = [
    "Event", "Item", "Position", "ReadStats", "RefAltitude", "RefAttitude", "detect_format", "open_source",
]  # fmt: skip
