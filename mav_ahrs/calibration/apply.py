"""Run-time application of a stored calibration to raw samples (pure: arrays in, arrays out).

    gyro:   w = y_g - b_g(T)                       (thermal model), else y_g - b_rest, else y_g
    accel:  a = C (y_a - b - [b_a(T) - b_a(T_cal)]) (six-position cal + thermal model)
            a = C (y_a - b)                         (six-position cal only)
            a = y_a - b_a(T)                        (thermal model only)
    mag:    m = S (u - h)

T is the IMU's own temperature field; T_cal is the mean temperature of the six-position poses
(stored with the accel fit), so the thermal model only adds the bias change since the accel cal.
With no temperature in a sample, the thermal terms are left out (b_g(T) falls back to the rest bias,
or to the model's value at its reference temperature).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mav_ahrs.calibration.accel import AccelCalibration
from mav_ahrs.calibration.mag import MagCalibration
from mav_ahrs.calibration.store import CalibrationRecord
from mav_ahrs.calibration.thermal import ThermalBiasModel

FloatArray = NDArray[np.float64]
Temp = FloatArray | float | None  # the IMU temperature, degC (per sample, or one value)


@dataclass(frozen=True)
class Corrector:
    mag: MagCalibration | None = None
    accel: AccelCalibration | None = None
    accel_cal_temperature_c: float | None = None
    gyro_bias_rad_s: FloatArray | None = None
    gyro_thermal: ThermalBiasModel | None = None
    accel_thermal: ThermalBiasModel | None = None

    @classmethod
    def from_record(cls, rec: CalibrationRecord) -> Corrector:
        t_cal = rec.metrics.get("accel", {}).get("temperature_c")
        return cls(
            mag=rec.mag,
            accel=rec.accel,
            accel_cal_temperature_c=None if t_cal is None or not math.isfinite(t_cal) else float(t_cal),
            gyro_bias_rad_s=None
            if rec.gyro_bias_rad_s is None
            else np.array(rec.gyro_bias_rad_s, dtype=float),
            gyro_thermal=rec.gyro_thermal,
            accel_thermal=rec.accel_thermal,
        )

    def correct_gyro(self, raw_rad_s: FloatArray, temperature_c: Temp = None) -> FloatArray:
        y = np.asarray(raw_rad_s, dtype=float)
        if self.gyro_thermal is not None and temperature_c is not None:
            out: FloatArray = self.gyro_thermal.apply(y, temperature_c)
            return out
        if self.gyro_bias_rad_s is not None:
            at_rest: FloatArray = y - self.gyro_bias_rad_s
            return at_rest
        if self.gyro_thermal is not None:
            at_ref: FloatArray = y - self.gyro_thermal.bias(self.gyro_thermal.t_ref_c)
            return at_ref
        return y

    def correct_accel(self, raw_m_s2: FloatArray, temperature_c: Temp = None) -> FloatArray:
        y = np.asarray(raw_m_s2, dtype=float)
        th = self.accel_thermal if temperature_c is not None else None
        if self.accel is None:
            return y - th.bias(temperature_c) if th is not None and temperature_c is not None else y
        if th is not None and temperature_c is not None:
            t_cal = self.accel_cal_temperature_c if self.accel_cal_temperature_c is not None else th.t_ref_c
            y = y - (th.bias(temperature_c) - th.bias(t_cal))
        return self.accel.apply(y)

    def correct_mag(self, raw_gauss: FloatArray) -> FloatArray:
        u = np.asarray(raw_gauss, dtype=float)
        return u if self.mag is None else self.mag.apply(u)
