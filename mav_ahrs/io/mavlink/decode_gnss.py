"""GNSS messages -> :class:`~mav_ahrs.core.aid_sources.gnss.GnssFix` in SI (degrees, metres, m/s).

* GPS_RAW_INT: the autopilot's own receiver, degE7, mm, cm/s and cdeg on the wire; UINT16_MAX / 0
  mean "not sent". No vertical velocity.
* GPS_INPUT: a receiver that a companion computer feeds to the autopilot (ArduPilot GPS_TYPE 14),
  in SI with NED velocity; ``ignore_flags`` names the fields not to use (common.xml
  GPS_INPUT_IGNORE_FLAGS), which become NaN (altitude, horizontal velocity) or None (the rest).
"""

from __future__ import annotations

import math
from typing import Any

from mav_ahrs.core.aid_sources.gnss import GnssFix

# GPS_INPUT_IGNORE_FLAGS (common.xml)
IGNORE_ALT = 1
IGNORE_VEL_HORIZ = 8
IGNORE_VEL_VERT = 16
IGNORE_SPEED_ACCURACY = 32
IGNORE_HORIZONTAL_ACCURACY = 64
IGNORE_VERTICAL_ACCURACY = 128
SATELLITES_UNKNOWN = 255


def gnss_fix_from_gps_raw_int(msg: Any) -> GnssFix:
    """GPS_RAW_INT in SI: degE7, mm, cm/s and cdeg on the wire; UINT16_MAX / 0 mean "not sent"."""
    speed = msg.vel * 0.01 if msg.vel != 65535 else math.nan
    cog = math.radians(msg.cog * 0.01) if msg.cog != 65535 else 0.0
    sats = msg.satellites_visible if msg.satellites_visible != 255 else None

    def accuracy(value: int, scale: float) -> float | None:
        return value * scale if value > 0 else None  # 0 on the wire: the receiver did not say

    return GnssFix(
        fix_type=int(msg.fix_type),
        latitude_deg=msg.lat * 1e-7,
        longitude_deg=msg.lon * 1e-7,
        altitude_m=msg.alt * 1e-3,
        velocity_ned_m_s=(speed * math.cos(cog), speed * math.sin(cog), None),
        satellites=sats,
        horizontal_accuracy_m=accuracy(getattr(msg, "h_acc", 0), 1e-3),
        vertical_accuracy_m=accuracy(getattr(msg, "v_acc", 0), 1e-3),
        speed_accuracy_m_s=accuracy(getattr(msg, "vel_acc", 0), 1e-3),
    )


def gnss_fix_from_gps_input(msg: Any) -> GnssFix:
    """GPS_INPUT in SI already (degE7 for lat/lon); an ignored field is not a measurement."""
    flags = int(msg.ignore_flags)

    def unless(flag: int, value: float) -> float | None:
        return None if flags & flag or not value > 0.0 else float(value)

    horizontal_ok = not flags & IGNORE_VEL_HORIZ
    vn = float(msg.vn) if horizontal_ok else math.nan  # no velocity: the GNSS aid refuses the fix
    ve = float(msg.ve) if horizontal_ok else math.nan
    sats = int(msg.satellites_visible)
    return GnssFix(
        fix_type=int(msg.fix_type),
        latitude_deg=msg.lat * 1e-7,
        longitude_deg=msg.lon * 1e-7,
        altitude_m=math.nan if flags & IGNORE_ALT else float(msg.alt),
        velocity_ned_m_s=(vn, ve, None if flags & IGNORE_VEL_VERT else float(msg.vd)),
        satellites=None if sats == SATELLITES_UNKNOWN else sats,
        horizontal_accuracy_m=unless(IGNORE_HORIZONTAL_ACCURACY, msg.horiz_accuracy),
        vertical_accuracy_m=unless(IGNORE_VERTICAL_ACCURACY, msg.vert_accuracy),
        speed_accuracy_m_s=unless(IGNORE_SPEED_ACCURACY, msg.speed_accuracy),
    )
