"""Power-on alignment: coarse levelling, magnetic heading, baro height and gyro bias from a still start.

At rest the accelerometer reads f = -C^T g: in FRD, f = g (sin(pitch), -sin(roll) cos(pitch),
-cos(roll) cos(pitch)), so roll = atan2(-f_y, -f_z) and pitch = atan2(f_x, sqrt(f_y^2 + f_z^2)).
The mean gyro over the window is bias plus earth rate (removed when the site is known).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import Vec3


@dataclass(slots=True)
class _Sums:
    n: int = 0
    s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ss: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def add(self, v: Vec3) -> None:
        self.n += 1
        self.s = (self.s[0] + v[0], self.s[1] + v[1], self.s[2] + v[2])
        self.ss = (self.ss[0] + v[0] * v[0], self.ss[1] + v[1] * v[1], self.ss[2] + v[2] * v[2])

    def mean(self) -> Vec3:
        n = max(self.n, 1)
        return (self.s[0] / n, self.s[1] / n, self.s[2] / n)

    def max_std(self) -> float:
        if self.n < 2:
            return 0.0
        m = self.mean()
        return max(math.sqrt(max(self.ss[i] / self.n - m[i] * m[i], 0.0)) for i in range(3))


@dataclass(frozen=True, slots=True)
class AlignmentResult:
    roll_rad: float
    pitch_rad: float
    mean_gyro_rad_s: Vec3
    mean_accel_m_s2: Vec3
    mean_mag: Vec3 | None
    mean_baro_height_m: float | None
    stationary: bool
    window_s: float


@dataclass(slots=True)
class Aligner:
    """Collects a stationary window; restarts it whenever the vehicle moves."""

    start_s: float | None = None
    first_sample_s: float | None = None
    gyro: _Sums | None = None
    accel: _Sums | None = None
    mag: _Sums | None = None
    baro_sum_m: float = 0.0
    baro_n: int = 0

    def _restart(self, t_s: float) -> None:
        self.start_s = t_s
        self.gyro, self.accel, self.mag = _Sums(), _Sums(), _Sums()
        self.baro_sum_m, self.baro_n = 0.0, 0

    def add_mag(self, mag: Vec3) -> None:
        if self.mag is not None:
            self.mag.add(mag)

    def add_baro(self, height_m: float) -> None:
        if self.start_s is not None:
            self.baro_sum_m += height_m
            self.baro_n += 1

    def add_imu(self, t_s: float, gyro: Vec3, accel: Vec3, params: EstimatorParams) -> AlignmentResult | None:
        if self.start_s is None or self.gyro is None or self.accel is None:
            self._restart(t_s)
            self.first_sample_s = t_s
        assert self.gyro is not None and self.accel is not None and self.start_s is not None
        self.gyro.add(gyro)
        self.accel.add(accel)
        still = (
            self.gyro.max_std() <= params.alignment_gyro_std_max_rad_s
            and self.accel.max_std() <= params.alignment_accel_std_max_m_s2
        )
        window = t_s - self.start_s
        timed_out = (
            self.first_sample_s is not None and t_s - self.first_sample_s >= params.alignment_timeout_s
        )
        if not still and not timed_out:
            self._restart(t_s)
            return None
        if window < params.alignment_duration_s and not timed_out:
            return None
        f = self.accel.mean()
        roll = math.atan2(-f[1], -f[2])
        pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
        mag = self.mag.mean() if self.mag is not None and self.mag.n > 0 else None
        baro = self.baro_sum_m / self.baro_n if self.baro_n > 0 else None
        return AlignmentResult(
            roll_rad=roll,
            pitch_rad=pitch,
            mean_gyro_rad_s=self.gyro.mean(),
            mean_accel_m_s2=f,
            mean_mag=mag,
            mean_baro_height_m=baro,
            stationary=still,
            window_s=window,
        )
