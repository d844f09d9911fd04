"""What the log readers yield besides sensor samples: references, positions, events, and read counts.

Times are seconds on the autopilot's clock (since boot), the same clock as the sensor samples.
Angles in rad, heights in m, NED / FRD as everywhere else.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from mav_ahrs.io.samples import AirspeedSample, BaroSample, GnssSample, ImuSample, MagSample
from mav_ahrs.io.samples import Position as Position  # re-exported: the readers yield it
from mav_ahrs.io.samples import SystemTime as SystemTime


@dataclass(frozen=True, slots=True)
class RefAttitude:
    """The autopilot's (or a simulator's) attitude: ZYX roll, pitch, yaw in rad, yaw true north."""

    t_s: float
    source: str  # e.g. "ATTITUDE", "XKF1[0]", "vehicle_attitude", "truth"
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class RefAltitude:
    """A height reference. ``absolute``: AMSL; otherwise relative to some ground / origin of its own."""

    t_s: float
    source: str  # e.g. "GLOBAL_POSITION_INT.alt", "CTUN.Alt"
    alt_m: float
    absolute: bool


@dataclass(frozen=True, slots=True)
class Event:
    """Something the log marks: ``armed`` / ``disarmed`` / ``mode`` (value = mode name) / ``text`` /
    ``vehicle`` (value = the autopilot's MAV_TYPE, once)."""

    t_s: float
    kind: str
    value: str = ""


Sample = ImuSample | MagSample | BaroSample | GnssSample | AirspeedSample
Item = Sample | RefAttitude | RefAltitude | Position | SystemTime | Event


class ReaderSource:
    """A log as items over a ``reader`` that keeps the read counts (the readers' common face)."""

    reader: Any

    @property
    def stats(self) -> ReadStats:
        return self.reader.stats  # type: ignore[no-any-return]

    @property
    def bytes_consumed(self) -> int:
        return self.reader.bytes_consumed  # type: ignore[no-any-return]


@dataclass
class ReadStats:
    """What a reader saw: ``records`` counts well-framed records, ``bad`` what was skipped, by reason."""

    records: int = 0
    by_type: Counter[str] = field(default_factory=Counter)
    bad: Counter[str] = field(default_factory=Counter)
    bad_by_message: Counter[str] = field(default_factory=Counter)
    """Bad records of a known frame by the message they claim to be ("DISTANCE_SENSOR (132)"): one known
    definition mismatch usually accounts for most of them."""
    bytes_total: int = 0
    bytes_read: int = 0
    bytes_skipped: int = 0  # garbage between records, resynchronised over
    truncated_tail_bytes: int = 0  # an incomplete record at the end of the file

    @property
    def skipped(self) -> int:
        return sum(self.bad.values())

    def as_dict(self) -> dict[str, object]:
        return {
            "records": self.records,
            "skipped": self.skipped,
            "bad": dict(self.bad),
            "bad_by_message": dict(self.bad_by_message),
            "bytes_total": self.bytes_total,
            "bytes_skipped": self.bytes_skipped,
            "truncated_tail_bytes": self.truncated_tail_bytes,
        }


READ_CHUNK_BYTES = 1 << 20


def refill(fh: Any, buf: bytearray, pos: int, offset: int) -> tuple[int, int, bool]:
    """Drop the consumed bytes of ``buf`` and append one more chunk of the file.

    Returns (new pos = 0, file offset of buf[0], eof). The readers stream through a bounded buffer
    this way instead of loading whole files.
    """
    del buf[:pos]
    offset += pos
    chunk = fh.read(READ_CHUNK_BYTES)
    if chunk:
        buf += chunk
    return 0, offset, not chunk
