"""Flight-mode names for the phase table, from pymavlink's tables (imported lazily, MAVLink 2)."""

from __future__ import annotations

import functools
import os
from typing import Any

# PX4 vehicle_status.nav_state (uORB), the common ones.
PX4_NAV_STATE = {
    0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER", 5: "AUTO_RTL",
    6: "AUTO_RCRECOVER", 7: "AUTO_RTGS", 8: "AUTO_LANDENGFAIL", 9: "AUTO_LANDGPSFAIL", 10: "ACRO",
    12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STAB", 16: "RATTITUDE", 17: "AUTO_TAKEOFF",
    18: "AUTO_LAND", 19: "AUTO_FOLLOW_TARGET", 20: "AUTO_PRECLAND", 21: "ORBIT",
}  # fmt: skip


@functools.cache
def _mavutil() -> Any:
    os.environ.setdefault("MAVLINK20", "1")  # mavutil picks its dialect at import
    from pymavlink import mavutil  # type: ignore[import-untyped, unused-ignore]

    return mavutil


def ardupilot_mode_name(mav_type: int | None, number: int) -> str:
    """ArduPilot custom_mode / ModeNum -> name for the vehicle type (MAV_TYPE); the number if unknown."""
    if mav_type is not None:
        table = _mavutil().mode_mapping_bynumber(mav_type)
        if table and number in table:
            return str(table[number])
    return f"MODE{number}"


def vehicle_type_from_text(text: str) -> int | None:
    """MAV_TYPE guessed from a firmware banner such as 'APM:Copter V3.3' or 'ArduSub V4.1.0'."""
    t = text.lower()
    for key, mav_type in (("copter", 2), ("sub", 12), ("plane", 1), ("rover", 10), ("tracker", 5)):
        if key in t:
            return mav_type
    return None
