"""The health model on the wire: which SYS_STATUS health bits and ESTIMATOR_STATUS flags a fault
scope clears or sets, the health bits of an uncalibrated sensor, and the calibration's STATUSTEXT.

Plain values come in (scope and sensor names as mav_ahrs.health and mav_ahrs.calibration spell
them), so neither of those knows MAVLink and io/ imports neither.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass

from mav_ahrs.io.mavlink.encode import (
    ESTIMATOR_ACCEL_ERROR,
    ESTIMATOR_ATTITUDE,
    ESTIMATOR_POS_VERT_ABS,
    ESTIMATOR_VELOCITY_VERT,
    SENSOR_3D_ACCEL,
    SENSOR_3D_GYRO,
    SENSOR_3D_MAG,
    SENSOR_ABSOLUTE_PRESSURE,
    SENSOR_AHRS,
)

__all__ = [
    "MAG_RATIO_FLOOR",
    "SCOPE_ESTIMATOR_CLEAR",
    "SCOPE_ESTIMATOR_SET",
    "SCOPE_SYS_STATUS",
    "SENSOR_HEALTH_BIT",
    "FaultBits",
    "calibration_statustext",
    "fault_bits",
    "uncalibrated_bits",
]

SCOPE_SYS_STATUS: dict[str, int] = {
    "gyro": SENSOR_3D_GYRO,
    "accel": SENSOR_3D_ACCEL,
    "imu": SENSOR_3D_GYRO | SENSOR_3D_ACCEL,
    "mag": SENSOR_3D_MAG,
    "baro": SENSOR_ABSOLUTE_PRESSURE,
    "ahrs": SENSOR_AHRS,
    "vertical": SENSOR_AHRS,
}
"""SYS_STATUS onboard_control_sensors_health bits cleared while a fault of the scope is active."""
SCOPE_ESTIMATOR_SET: dict[str, int] = {
    "gyro": ESTIMATOR_ACCEL_ERROR,
    "accel": ESTIMATOR_ACCEL_ERROR,
    "imu": ESTIMATOR_ACCEL_ERROR,
}
"""ESTIMATOR_STATUS flags set (ACCEL_ERROR, "bad IMU data", as for IMU_CLIPPING)."""
SCOPE_ESTIMATOR_CLEAR: dict[str, int] = {
    "baro": ESTIMATOR_VELOCITY_VERT | ESTIMATOR_POS_VERT_ABS,
    "vertical": ESTIMATOR_VELOCITY_VERT | ESTIMATOR_POS_VERT_ABS,
    "ahrs": ESTIMATOR_ATTITUDE,
}
"""ESTIMATOR_STATUS flags cleared (the vertical solution / the attitude is not trusted)."""
MAG_RATIO_FLOOR = 1.0
"""ESTIMATOR_STATUS mag_ratio sent while a mag fault is active (1.0 = the rejection limit)."""
SENSOR_HEALTH_BIT: dict[str, int] = {"gyro": SENSOR_3D_GYRO, "accel": SENSOR_3D_ACCEL, "mag": SENSOR_3D_MAG}
"""SYS_STATUS health bit cleared while the sensor is uncalibrated."""


@dataclass(frozen=True, slots=True)
class FaultBits:
    """What the active faults do to SYS_STATUS and ESTIMATOR_STATUS."""

    sys_status_clear: int = 0
    estimator_set: int = 0
    estimator_clear: int = 0
    mag_ratio_floor: float = 0.0


@functools.cache  # a handful of scopes: few distinct sets, and outputs ask often
def fault_bits(active_scopes: frozenset[str]) -> FaultBits:
    """The bits of the scopes of the active faults (an unknown scope is a KeyError)."""
    clear = est_set = est_clear = 0
    for scope in active_scopes:
        clear |= SCOPE_SYS_STATUS[scope]
        est_set |= SCOPE_ESTIMATOR_SET.get(scope, 0)
        est_clear |= SCOPE_ESTIMATOR_CLEAR.get(scope, 0)
    floor = MAG_RATIO_FLOOR if "mag" in active_scopes else 0.0
    return FaultBits(clear, est_set, est_clear, floor)


def uncalibrated_bits(uncalibrated: Iterable[str]) -> int:
    """SYS_STATUS health bits cleared for the uncalibrated sensors (``gyro``, ``accel``, ``mag``)."""
    mask = 0
    for name in uncalibrated:
        mask |= SENSOR_HEALTH_BIT[name]
    return mask


def calibration_statustext(
    configured: bool, ok: bool, reason: str | None, uncalibrated: Iterable[str]
) -> tuple[int, str]:
    """(MAV_SEVERITY, text) announcing the calibration in use at power-on."""
    missing = tuple(uncalibrated)
    if not configured:
        return 4, "AHRS: uncalibrated: no calibration file"
    if not ok:
        return 3, f"AHRS: cal refused: {reason}"[:50]
    if missing:
        return 4, f"AHRS: cal loaded, uncalibrated: {' '.join(missing)}"[:50]
    return 6, "AHRS: calibration loaded"
