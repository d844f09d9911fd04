"""The built-in test's vocabulary: the named checks (:data:`CHECKS`), their severities and scopes,
the limits they test against, and the fault state and events they produce (mav_ahrs.health.bit runs
them).

A scope says what a fault makes untrustworthy (``gyro``, ``accel``, ``imu``, ``mag``, ``baro``,
``ahrs``, ``vertical``); mav_ahrs/io/mavlink/health_bits.py maps it to the SYS_STATUS and
ESTIMATOR_STATUS bits.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

__all__ = [
    "CHECKS",
    "CHECK_BY_NAME",
    "RATIO_CHECKS",
    "BitLimits",
    "CheckSpec",
    "Fault",
    "FaultEvent",
    "Severity",
    "wall_iso",
]

G = 9.80665


class Severity(enum.IntEnum):
    """Severity levels, 0 = most severe (the syslog scale, which MAV_SEVERITY uses too)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


# Scopes: what a fault makes untrustworthy.
GYRO, ACCEL, IMU, MAG, BARO, AHRS, VERTICAL = "gyro", "accel", "imu", "mag", "baro", "ahrs", "vertical"


@dataclass(frozen=True, slots=True)
class CheckSpec:
    name: str
    severity: Severity
    scope: str
    set_after: int
    """Consecutive failing evaluations before the fault is set."""
    clear_after: int
    """Consecutive passing evaluations before it is cleared."""
    description: str


def _c(name: str, sev: Severity, scope: str, n: int, m: int, text: str) -> CheckSpec:
    return CheckSpec(name, sev, scope, n, m, text)


W, E, C, N = Severity.WARNING, Severity.ERROR, Severity.CRITICAL, Severity.NOTICE
# Per-sample checks clear after about a second of good samples (IMU 200, mag 50, baro 25 Hz);
# tick checks (5 Hz) after one to two seconds.
CHECKS: tuple[CheckSpec, ...] = (
    # --- inputs, per IMU sample
    _c("gyro_magnitude", E, GYRO, 3, 200, "|gyro| non-finite or above limits.gyro_max_rad_s"),
    _c("accel_magnitude", E, ACCEL, 3, 200, "|accel| non-finite or outside limits.accel_min/max"),
    _c("gyro_saturation", W, GYRO, 1, 200, "a gyro axis at >= limits.saturation_frac of full scale"),
    _c("accel_saturation", W, ACCEL, 1, 200, "an accel axis at >= limits.saturation_frac of full scale"),
    _c("gyro_stuck", E, GYRO, 1, 200, "limits.imu_stuck_n identical gyro samples in a row"),
    _c("accel_stuck", E, ACCEL, 1, 200, "limits.imu_stuck_n identical accel samples in a row"),
    _c("imu_temperature", W, IMU, 5, 200, "IMU temperature outside limits.temperature_min/max_c"),
    _c("imu_dropout", W, IMU, 1, 200, "IMU interval above limits.dropout_factor x the mean interval"),
    _c("imu_jitter", N, IMU, 1, 200, "IMU interval mean deviation above limits.jitter_frac x mean"),
    _c("imu_time_jump", E, IMU, 1, 200, "IMU time backwards or forward by more than limits.time_jump_s"),
    _c("imu_timeout", C, IMU, 1, 1, "no IMU sample for limits.imu_timeout_s of wall clock (tick)"),
    # --- inputs, per mag sample
    _c("mag_magnitude", W, MAG, 3, 50, "|mag| non-finite or outside limits.mag_min/max_gauss"),
    _c("mag_stuck", E, MAG, 1, 50, "limits.mag_stuck_n identical (non-stale) mag samples in a row"),
    _c("mag_dropout", W, MAG, 1, 50, "mag interval above limits.dropout_factor x the mean interval"),
    # --- inputs, per baro sample
    _c("baro_pressure", E, BARO, 2, 25, "pressure non-finite or outside limits.pressure_min/max_pa"),
    _c("baro_temperature", W, BARO, 5, 25, "baro temperature outside limits.temperature_min/max_c"),
    _c("baro_stuck", W, BARO, 1, 25, "limits.baro_stuck_n identical (non-stale) pressures in a row"),
    _c("baro_glitch", W, BARO, 1, 25, "|dp/dt| above limits.pressure_rate_max_pa_s (a baro glitch)"),
    _c("baro_dropout", W, BARO, 1, 25, "baro interval above limits.dropout_factor x the mean interval"),
    # --- the estimator's own rejects (tick)
    _c("est_imu_rejected", W, IMU, 1, 5, "the estimator rejected IMU samples (non-finite, range, time)"),
    _c("est_mag_rejected", W, MAG, 1, 5, "the estimator rejected mag samples (non-finite, range, time)"),
    _c("est_baro_rejected", W, BARO, 1, 5, "the estimator rejected baro samples (non-finite, range, time)"),
    _c("est_time_jump", W, IMU, 1, 5, "the estimator saw an IMU time jump or reset"),
    _c("est_imu_clipping", W, IMU, 1, 5, "the estimator counted clipped IMU samples"),
    _c("est_mag_disturbed", W, MAG, 2, 5, "the estimator rejects the magnetometer (MAG_DISTURBED)"),
    _c("est_covariance_reset", E, AHRS, 1, 5, "the estimator rebuilt its covariance"),
    # --- intermediate values (tick)
    _c("covariance_asymmetric", E, AHRS, 1, 5, "|P - P^T| above limits.cov_asym_tol (relative)"),
    _c("covariance_not_pd", C, AHRS, 1, 5, "P not positive definite (Cholesky fails)"),
    _c("covariance_bounds", E, AHRS, 1, 5, "a P diagonal element non-finite, <= 0 or above limits.cov_max"),
    _c("ratio_gravity", N, ACCEL, 600, 5, "gravity ratio > 1 for 120 s (turns reject it for long)"),
    _c("ratio_mag_heading", W, MAG, 10, 5, "mag heading test ratio > 1 for 2 s"),
    _c("ratio_baro_height", W, BARO, 10, 5, "baro height test ratio > 1 for 2 s"),
    _c("gyro_bias_limit", E, GYRO, 2, 5, "|gyro bias estimate| above limits.gyro_bias_max_rad_s"),
    _c("accel_bias_limit", E, ACCEL, 2, 5, "|accel bias estimate| above limits.accel_bias_max_m_s2"),
    _c("mag_bias_limit", W, MAG, 2, 5, "|mag bias estimate| above limits.mag_bias_max_gauss"),
    # --- outputs (tick)
    _c("output_nonfinite", C, AHRS, 1, 5, "a solution value is NaN or infinite"),
    _c("quaternion_norm", C, AHRS, 1, 5, "| |q| - 1 | above limits.quat_norm_tol"),
    _c("altitude_range", E, VERTICAL, 1, 5, "altitude AMSL outside limits.altitude_min/max_m"),
    _c("climb_rate_range", E, VERTICAL, 1, 5, "|climb rate| above limits.climb_rate_max_m_s"),
)
CHECK_BY_NAME: dict[str, CheckSpec] = {c.name: c for c in CHECKS}
# The horizontal constraint (a weak zero-velocity pseudo-measurement) is rejected whenever the vehicle
# translates, by design: its ratio is not a fault and is not checked.
RATIO_CHECKS: dict[str, str] = {
    "gravity": "ratio_gravity",
    "mag_heading": "ratio_mag_heading",
    "baro_height": "ratio_baro_height",
}


@dataclass(frozen=True)
class BitLimits:
    """Thresholds of the checks (SI units; full scales default to the estimator's)."""

    gyro_full_scale_rad_s: float = math.radians(2000.0)
    accel_full_scale_m_s2: float = 16.0 * G
    saturation_frac: float = 0.98
    gyro_max_rad_s: float = math.radians(1500.0)
    accel_min_m_s2: float = 0.0
    accel_max_m_s2: float = 10.0 * G
    mag_min_gauss: float = 0.1
    mag_max_gauss: float = 1.5
    pressure_min_pa: float = 10000.0
    pressure_max_pa: float = 110000.0
    pressure_rate_max_pa_s: float = 2000.0
    """About 170 m/s of vertical speed near sea level."""
    temperature_min_c: float = -40.0
    temperature_max_c: float = 85.0
    imu_stuck_n: int = 50
    mag_stuck_n: int = 20
    baro_stuck_n: int = 20
    dropout_factor: float = 4.0
    jitter_frac: float = 0.2
    jitter_time_constant_n: float = 50.0
    """EWMA length (samples) of the interval mean and mean absolute deviation."""
    time_jump_s: float = 0.1
    """Matches the estimator's imu_max_dt_s."""
    imu_timeout_s: float = 1.0
    """Wall-clock silence of the IMU stream (after its first sample) that is a fault."""
    cov_asym_tol: float = 1e-6
    cov_max: float = 1e8
    gyro_bias_max_rad_s: float = math.radians(10.0)
    accel_bias_max_m_s2: float = 1.5
    mag_bias_max_gauss: float = 2.0
    quat_norm_tol: float = 1e-3
    altitude_min_m: float = -500.0
    altitude_max_m: float = 12000.0
    climb_rate_max_m_s: float = 60.0
    occurrence_interval_s: float = 10.0
    """Wall seconds between 'occurrence' events of a fault that stays active."""


def wall_iso(wall_s: float) -> str:
    return datetime.fromtimestamp(wall_s, UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True, slots=True)
class FaultEvent:
    name: str
    severity: int
    event: str  # "set" | "cleared" | "occurrence"
    t_s: float
    wall_s: float
    count: int
    detail: dict[str, Any]

    @property
    def wall_iso(self) -> str:
        return wall_iso(self.wall_s)


@dataclass(slots=True, eq=False)  # identity: faults live in sets
class Fault:
    spec: CheckSpec
    active: bool = False
    fails: int = 0
    """Current run of consecutive failing evaluations."""
    passes: int = 0
    count: int = 0
    """Failing evaluations in total."""
    times_set: int = 0
    first_seen_t_s: float | None = None
    first_seen_wall_s: float | None = None
    last_seen_t_s: float | None = None
    last_seen_wall_s: float | None = None
    set_t_s: float | None = None
    last_event_wall_s: float = -math.inf
    detail: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.spec.name,
            "severity": int(self.spec.severity),
            "scope": self.spec.scope,
            "active": self.active,
            "count": self.count,
            "times_set": self.times_set,
            "first_seen_t_s": self.first_seen_t_s,
            "first_seen_wall": wall_iso(self.first_seen_wall_s) if self.first_seen_wall_s else None,
            "last_seen_t_s": self.last_seen_t_s,
            "last_seen_wall": wall_iso(self.last_seen_wall_s) if self.last_seen_wall_s else None,
            "detail": self.detail,
        }
