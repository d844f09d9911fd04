"""The error-state layout (one table, named slices) and the nominal state.

Error state (22): position error in NED metres, velocity error, attitude error phi (NED rotation
vector, C_true = Exp(phi) C_nominal), gyro bias error, accelerometer bias error, the z gyro's
scale-factor error, the declination's error (true minus the WMM's plus the learned correction),
magnetometer hard-iron error, and the wind shear's error (north and east, see
mav_ahrs.core.wind_shear). Slices are generated from ``ERROR_STATE_LAYOUT``; never index P by bare
numbers.

There is no barometer-offset state: without GNSS the absolute height is *defined* by the baro,
so a baro offset would be unobservable and only inflate the covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mav_ahrs.core.rotation import FloatArray, Quat, Vec3

ERROR_STATE_LAYOUT: tuple[tuple[str, int], ...] = (
    ("position_ned_m", 3),
    ("velocity_ned_m_s", 3),
    ("attitude_rad", 3),
    ("gyro_bias_rad_s", 3),
    ("accel_bias_m_s2", 3),
    ("gyro_scale_z", 1),
    ("declination_rad", 1),
    ("mag_bias_gauss", 3),
    ("wind_shear_per_s", 2),
)


def _slices() -> dict[str, slice]:
    out: dict[str, slice] = {}
    start = 0
    for name, size in ERROR_STATE_LAYOUT:
        out[name] = slice(start, start + size)
        start += size
    return out


SLICES = _slices()
POS = SLICES["position_ned_m"]
VEL = SLICES["velocity_ned_m_s"]
ATT = SLICES["attitude_rad"]
GYRO_BIAS = SLICES["gyro_bias_rad_s"]
ACCEL_BIAS = SLICES["accel_bias_m_s2"]
GYRO_SCALE_Z = SLICES["gyro_scale_z"]
DECLINATION = SLICES["declination_rad"]
MAG_BIAS = SLICES["mag_bias_gauss"]
WIND_SHEAR = SLICES["wind_shear_per_s"]
ERROR_STATE_SIZE = WIND_SHEAR.stop
# Scalar indices used by the outputs.
POS_D = POS.start + 2
VEL_D = VEL.start + 2


@dataclass(slots=True)
class NominalState:
    """Whole-valued navigation state, propagated on every IMU sample."""

    latitude_rad: float = 0.0
    longitude_rad: float = 0.0
    height_m: float = 0.0
    velocity_ned_m_s: Vec3 = (0.0, 0.0, 0.0)
    quat_wxyz: Quat = (1.0, 0.0, 0.0, 0.0)
    gyro_bias_rad_s: Vec3 = (0.0, 0.0, 0.0)
    accel_bias_m_s2: Vec3 = (0.0, 0.0, 0.0)
    mag_bias_gauss: Vec3 = (0.0, 0.0, 0.0)
    gyro_scale_z: float = 0.0
    """Fractional scale error of the z gyro: it reads (1 + s) w_z + b_z."""
    wind_shear_per_s: tuple[float, float] = (0.0, 0.0)
    """d(wind)/d(height) at the profile's reference height, north and east (m/s per m): nonzero only
    while the velocity is air-relative."""
    wind_shear_factor: float = 1.0
    """The shear at the current height over that at the reference height (wind_shear.profile_factor)."""


@dataclass(slots=True)
class FilterState:
    """Covariance and the time of the nominal state."""

    covariance: FloatArray = field(default_factory=lambda: np.zeros((ERROR_STATE_SIZE, ERROR_STATE_SIZE)))
    time_s: float = 0.0
