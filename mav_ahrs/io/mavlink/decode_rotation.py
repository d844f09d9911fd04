"""The sensor -> body mounting: MAV_SENSOR_ORIENTATION names (multiples of 45 degrees) or a custom
roll, pitch, yaw, as one fixed 3x3 matrix applied to gyro, accel and mag."""

from __future__ import annotations

import functools
import math
import re

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.io.samples import Vec3

Matrix3 = tuple[Vec3, Vec3, Vec3]

_TOKEN = re.compile(r"(ROLL|PITCH|YAW)_(\d+)")


@functools.cache
def orientation_names() -> tuple[str, ...]:
    """The MAV_SENSOR_ORIENTATION names (without prefix) accepted here: multiples of 45 degrees."""
    names = []
    for entry in mavlink2.enums["MAV_SENSOR_ORIENTATION"].values():
        name = entry.name.removeprefix("MAV_SENSOR_ROTATION_")
        if name == "CUSTOM" or name.startswith("ENUM_END"):
            continue
        if _rpy_from_name(name) is not None:
            names.append(name)
    return tuple(names)


def _rpy_from_name(name: str) -> tuple[float, float, float] | None:
    """Roll, pitch, yaw in degrees from e.g. ROLL_180_YAW_45; None unless every angle is k*45."""
    if name == "NONE":
        return (0.0, 0.0, 0.0)
    angles = {"ROLL": 0.0, "PITCH": 0.0, "YAW": 0.0}
    pos = 0
    for m in _TOKEN.finditer(name):
        if m.start() != pos:
            return None
        angles[m.group(1)] = float(m.group(2))
        pos = m.end() + 1  # skip the "_" between tokens
    if pos != len(name) + 1 or any(a % 45.0 for a in angles.values()):
        return None
    return (angles["ROLL"], angles["PITCH"], angles["YAW"])


def sensor_rotation_matrix(rotation: str, rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Matrix3:
    """R with v_body = R v_sensor: Rz(yaw) Ry(pitch) Rx(roll), as ArduPilot applies its rotations."""
    name = rotation.strip().upper().removeprefix("MAV_SENSOR_ROTATION_")
    if name == "CUSTOM":
        rpy = rpy_deg
    else:
        parsed = _rpy_from_name(name)
        if parsed is None or name not in orientation_names():
            raise ValueError(
                f"sensor_rotation: {rotation!r} is not a 45-degree MAV_SENSOR_ORIENTATION name "
                "(e.g. NONE, YAW_90, ROLL_180) or CUSTOM"
            )
        rpy = parsed
    cr, sr = _cos_sin(rpy[0])
    cp, sp = _cos_sin(rpy[1])
    cy, sy = _cos_sin(rpy[2])
    return (
        _row(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        _row(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        _row(-sp, cp * sr, cp * cr),
    )


def _row(a: float, b: float, c: float) -> Vec3:
    return (_snap(a), _snap(b), _snap(c))


def _cos_sin(deg: float) -> tuple[float, float]:
    # Exact 0 / +-1 for multiples of 90 degrees, so orthogonal mountings are pure axis swaps.
    a = math.radians(deg)
    return _snap(math.cos(a)), _snap(math.sin(a))


def _snap(v: float) -> float:
    r = float(round(v))
    return r + 0.0 if abs(v - r) < 1e-12 else v  # + 0.0: no -0.0


def rotate(m: Matrix3 | None, v: Vec3) -> Vec3:
    if m is None:
        return v
    x, y, z = v
    r0, r1, r2 = m
    return (
        r0[0] * x + r0[1] * y + r0[2] * z,
        r1[0] * x + r1[1] * y + r1[2] * z,
        r2[0] * x + r2[1] * y + r2[2] * z,
    )


__all__ = ["Matrix3", "orientation_names", "rotate", "sensor_rotation_matrix"]
