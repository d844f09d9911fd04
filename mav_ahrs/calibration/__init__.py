"""Sensor calibration (issue #5): pure models, numpy only, no clock, no I/O except the store.

* :mod:`.mag`: magnetometer hard + soft iron, m = S (u - h), ellipsoid fit with coverage/fitness report;
* :mod:`.accel`: accelerometer six-position calibration, a = C (y - b);
* :mod:`.thermal`: gyro bias at rest and temperature compensation, x = y - b(T), b polynomial in T;
* :mod:`.apply`: the run-time corrections from a stored calibration (IMU temperature in);
* :mod:`.store`: the versioned, checksummed, atomically written calibration file;
* :mod:`.cli`: ``mav-ahrs calibrate mag|accel|thermal`` from a SITL scenario or a .tlog.

See ``docs/calibration.md``.
"""

from mav_ahrs.calibration.accel import (
    AccelCalibration,
    SixPositionReport,
    find_static_windows,
    fit_six_position,
)
from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.mag import MagAcceptance, MagCalibration, MagFitReport, coverage, fit_mag
from mav_ahrs.calibration.store import (
    CalibrationError,
    CalibrationRecord,
    load_calibration,
    save_calibration,
)
from mav_ahrs.calibration.thermal import (
    ThermalBiasModel,
    ThermalFitReport,
    fit_thermal_bias,
    gyro_bias_at_rest,
)
from mav_ahrs.io.atomic_file import atomic_write_bytes

__all__ = [
    "AccelCalibration",
    "CalibrationError",
    "CalibrationRecord",
    "Corrector",
    "MagAcceptance",
    "MagCalibration",
    "MagFitReport",
    "SixPositionReport",
    "ThermalBiasModel",
    "ThermalFitReport",
    "atomic_write_bytes",
    "coverage",
    "find_static_windows",
    "fit_mag",
    "fit_six_position",
    "fit_thermal_bias",
    "gyro_bias_at_rest",
    "load_calibration",
    "save_calibration",
]
