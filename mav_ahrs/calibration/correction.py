"""The per-sample calibration correction: the Corrector in use (mav_ahrs.calibration.apply) applied to
each IMU and mag sample as a cached affine map in plain floats, the hot path's form of it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.io.samples import ImuSample, MagSample, Vec3


def corrects_imu(c: Corrector) -> bool:
    return not (
        c.accel is None and c.gyro_bias_rad_s is None and c.gyro_thermal is None and c.accel_thermal is None
    )


# For one temperature every correction is affine, x -> A x + c. The per-sample path applies that in
# plain floats (about 1 us); A and c come from the Corrector itself (4 evaluations, so its
# equations stay the only ones), cached per (sensor, temperature) by the SampleCorrection that
# wraps the corrector: the IMU temperature field is quantised (cdegC) and changes slowly, a
# thermal model's numpy evaluation is ~10 us. The cache lives and dies with its corrector.
Affine = tuple[float, float, float, float, float, float, float, float, float, float, float, float]
AFFINE_CACHE_MAX = 1024


class SampleCorrection:
    """One Corrector applied per sample: what the pipeline holds (a new corrector, a new one)."""

    __slots__ = ("_affine", "corrector", "corrects_imu", "corrects_mag")

    def __init__(self, corrector: Corrector) -> None:
        self.corrector = corrector
        self.corrects_imu = corrects_imu(corrector)
        self.corrects_mag = corrector.mag is not None
        self._affine: dict[tuple[str, float | None], Affine] = {}

    def imu(self, s: ImuSample) -> tuple[Vec3, Vec3]:
        """Gyro and accel corrected with the IMU's own temperature field, as plain tuples."""
        tc = s.temperature_c
        return _apply(self._map("gyro", tc), s.gyro_rad_s), _apply(self._map("accel", tc), s.accel_m_s2)

    def mag(self, s: MagSample) -> Vec3:
        return _apply(self._map("mag", None), s.field_gauss)

    def _map(self, kind: str, temperature_c: float | None) -> Affine:
        key = (kind, temperature_c)
        hit = self._affine.get(key)
        if hit is not None:
            return hit
        if len(self._affine) >= AFFINE_CACHE_MAX:
            self._affine.clear()
        affine = _affine_of(self.corrector, kind, temperature_c)
        self._affine[key] = affine
        return affine


def _affine_of(c: Corrector, kind: str, temperature_c: float | None) -> Affine:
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
    return (*(float(v) for v in m.ravel()), float(c0[0]), float(c0[1]), float(c0[2]))  # type: ignore[return-value]


def _apply(t: Affine, v: Vec3) -> Vec3:
    x, y, z = v
    return (
        t[0] * x + t[1] * y + t[2] * z + t[9],
        t[3] * x + t[4] * y + t[5] * z + t[10],
        t[6] * x + t[7] * y + t[8] * z + t[11],
    )
