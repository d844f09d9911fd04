"""The calibration in use, as the service applies and shows it (docs/calibration.md "At power-on").

A sensor is *calibrated* when the loaded record has its model: gyro = a bias at rest or a thermal
model, accel = the six-position fit, mag = hard and soft iron. With no file configured, or a file
refused (:class:`~mav_ahrs.calibration.store.CalibrationError`), every sensor is uncalibrated. Each
uncalibrated sensor has its SYS_STATUS health bit cleared (mav_ahrs/io/mavlink/health_bits.py):
ArduPilot's pre-arm refuses uncalibrated accels ("3D Accel calibration needed") and clears its AHRS
health bit for them, and MAVSDK reads ``is_accelerometer_calibration_ok`` from the 3D_ACCEL health
bit; we clear the bit of the sensor itself, since our AHRS still runs (its bias states absorb part
of the error). The per-sample correction is mav_ahrs/calibration/correction.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mav_ahrs.calibration.store import CalibrationError, CalibrationRecord

SENSORS = ("gyro", "accel", "mag")
NOT_CONFIGURED = "not_configured"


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
    def configured(self) -> bool:
        """A calibration file was configured (loaded or refused)."""
        return self.reason != NOT_CONFIGURED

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
