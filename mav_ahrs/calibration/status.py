"""The calibration in use, as the service applies and shows it (docs/calibration.md "At power-on").

A sensor is *calibrated* when the loaded record has its model: gyro = a bias at rest or a thermal
model, accel = the six-position fit, mag = hard and soft iron. With no file configured, or a file
refused (:class:`~mav_ahrs.calibration.store.CalibrationError`), every sensor is uncalibrated. Each
uncalibrated sensor has its SYS_STATUS health bit cleared: ArduPilot's pre-arm refuses uncalibrated
accels ("3D Accel calibration needed") and clears its AHRS health bit for them, and MAVSDK reads
``is_accelerometer_calibration_ok`` from the 3D_ACCEL health bit; we clear the bit of the sensor
itself, since our AHRS still runs (its bias states absorb part of the error).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.store import CalibrationError, CalibrationRecord
from mav_ahrs.io.mavlink.encode import SENSOR_3D_ACCEL, SENSOR_3D_GYRO, SENSOR_3D_MAG
from mav_ahrs.io.samples import ImuSample, MagSample, Vec3

SENSORS = ("gyro", "accel", "mag")
HEALTH_BIT = {"gyro": SENSOR_3D_GYRO, "accel": SENSOR_3D_ACCEL, "mag": SENSOR_3D_MAG}
NOT_CONFIGURED = "not_configured"


def corrects_imu(c: Corrector) -> bool:
    return not (
        c.accel is None and c.gyro_bias_rad_s is None and c.gyro_thermal is None and c.accel_thermal is None
    )


# For one temperature every correction is affine, x -> A x + c. The per-sample path applies that in
# plain floats (about 1 us); A and c come from the Corrector itself (4 evaluations, so its
# equations stay the only ones), cached per (corrector, sensor, temperature): the IMU temperature
# field is quantised (cdegC) and changes slowly, a thermal model's numpy evaluation is ~10 us.
Affine = tuple[float, float, float, float, float, float, float, float, float, float, float, float]
_AFFINE: dict[tuple[int, str, float | None], tuple[Corrector, Affine]] = {}
_AFFINE_MAX = 1024


def _affine(c: Corrector, kind: str, temperature_c: float | None) -> Affine:
    key = (id(c), kind, temperature_c)
    hit = _AFFINE.get(key)
    if hit is not None and hit[0] is c:
        return hit[1]
    if len(_AFFINE) >= _AFFINE_MAX:
        _AFFINE.clear()
    if kind == "gyro":

        def f(x: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
            return c.correct_gyro(x, temperature_c)
    elif kind == "accel":

        def f(x: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
            return c.correct_accel(x, temperature_c)
    else:

        def f(x: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
            return c.correct_mag(x)

    c0 = np.asarray(f(np.zeros(3)), dtype=float)
    cols = [np.asarray(f(e), dtype=float) - c0 for e in np.eye(3)]
    m = np.column_stack(cols)
    affine: Affine = (*(float(v) for v in m.ravel()), float(c0[0]), float(c0[1]), float(c0[2]))  # type: ignore[assignment]
    _AFFINE[key] = (c, affine)
    return affine


def _apply(t: Affine, v: Vec3) -> Vec3:
    x, y, z = v
    return (
        t[0] * x + t[1] * y + t[2] * z + t[9],
        t[3] * x + t[4] * y + t[5] * z + t[10],
        t[6] * x + t[7] * y + t[8] * z + t[11],
    )


def corrected_imu(c: Corrector, s: ImuSample) -> tuple[Vec3, Vec3]:
    """Gyro and accel corrected with the IMU's own temperature field, as plain tuples."""
    tc = s.temperature_c
    return _apply(_affine(c, "gyro", tc), s.gyro_rad_s), _apply(_affine(c, "accel", tc), s.accel_m_s2)


def corrected_mag(c: Corrector, s: MagSample) -> Vec3:
    return _apply(_affine(c, "mag", None), s.field_gauss)


@dataclass(frozen=True)
class CalibrationStatus:
    ok: bool
    """A calibration file was loaded and is applied."""
    reason: str | None
    """None if loaded; ``not_configured``, or the refusal reason (``checksum``, ``sensor_id``, ...)."""
    file: str | None
    message: str
    uncalibrated: tuple[str, ...]

    @property
    def sys_status_clear(self) -> int:
        mask = 0
        for name in self.uncalibrated:
            mask |= HEALTH_BIT[name]
        return mask

    def statustext(self) -> tuple[int, str]:
        """(MAV_SEVERITY, text) announcing it at power-on."""
        if self.reason == NOT_CONFIGURED:
            return 4, "AHRS: uncalibrated: no calibration file"
        if not self.ok:
            return 3, f"AHRS: cal refused: {self.reason}"[:50]
        if self.uncalibrated:
            return 4, f"AHRS: cal loaded, uncalibrated: {' '.join(self.uncalibrated)}"[:50]
        return 6, "AHRS: calibration loaded"

    def as_dict(self) -> dict[str, Any]:
        """The MQTT health ``calibration`` field."""
        return {
            "ok": self.ok,
            "reason": self.reason,
            "file": self.file,
            "message": self.message,
            "uncalibrated": list(self.uncalibrated),
        }


def calibration_status(
    path: str | None, record: CalibrationRecord | None, error: CalibrationError | None
) -> CalibrationStatus:
    if record is None:
        if path is None or error is None:
            return CalibrationStatus(False, NOT_CONFIGURED, path, "no calibration file configured", SENSORS)
        return CalibrationStatus(False, error.reason, path, str(error), SENSORS)
    missing = tuple(
        name
        for name, have in (
            ("gyro", record.gyro_bias_rad_s is not None or record.gyro_thermal is not None),
            ("accel", record.accel is not None),
            ("mag", record.mag is not None),
        )
        if not have
    )
    what = f"sensor {record.sensor_id!r}, {record.date}"
    return CalibrationStatus(True, None, path, f"calibration file {path}: loaded ({what})", missing)
