"""Built-in test: named range and consistency checks on inputs, intermediate values and outputs.

Every check is a named :class:`Fault` with a MAV_SEVERITY, a debounce (set after ``set_after``
consecutive failing evaluations, cleared after ``clear_after`` consecutive passing ones), first- and
last-seen times (sample time and wall time) and counts. Transitions become :class:`FaultEvent` records
(``set`` / ``cleared``, and ``occurrence`` at most every ``occurrence_interval_s`` while a fault stays
active) that the service drains into STATUSTEXT and the fault log.

Two evaluation rates:

* **Input checks** run per sample (:meth:`BitMonitor.imu`, :meth:`~BitMonitor.mag`,
  :meth:`~BitMonitor.baro`): the hot path, so each is a few float comparisons that build a bitmask;
  the debounce bookkeeping only runs for a failing check or one that is active or pending.
* **Estimator, intermediate and output checks** run at a low rate from the service
  (:meth:`BitMonitor.tick`, 5 Hz): the estimator's own rejects (counter deltas and flags), the
  covariance (symmetric, Cholesky positive definite, diagonal within bounds), persistently high
  innovation test ratios, bias estimates, and the solution itself.

One health model, four places (the mapping lives here, applied at the edges by the service):
each fault has a *scope*; :data:`SCOPE_SYS_STATUS` says which SYS_STATUS health bits it clears,
:data:`SCOPE_ESTIMATOR_SET` / :data:`SCOPE_ESTIMATOR_CLEAR` which ESTIMATOR_STATUS flags it sets or
clears (a mag fault, for which ESTIMATOR_STATUS has no flag, raises ``mag_ratio`` to at least 1.0,
the rejection limit); STATUSTEXT names the fault, and the MQTT health payload lists active faults.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.core.health import HealthFlags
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
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample

__all__ = [
    "CHECKS",
    "BitLimits",
    "BitMonitor",
    "CheckSpec",
    "Fault",
    "FaultEvent",
    "Severity",
    "wall_iso",
]

G = 9.80665


class Severity(enum.IntEnum):
    """MAV_SEVERITY (0 = most severe)."""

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

SCOPE_SYS_STATUS: dict[str, int] = {
    GYRO: SENSOR_3D_GYRO,
    ACCEL: SENSOR_3D_ACCEL,
    IMU: SENSOR_3D_GYRO | SENSOR_3D_ACCEL,
    MAG: SENSOR_3D_MAG,
    BARO: SENSOR_ABSOLUTE_PRESSURE,
    AHRS: SENSOR_AHRS,
    VERTICAL: SENSOR_AHRS,
}
"""SYS_STATUS onboard_control_sensors_health bits cleared while a fault of the scope is active."""
SCOPE_ESTIMATOR_SET: dict[str, int] = {
    GYRO: ESTIMATOR_ACCEL_ERROR,
    ACCEL: ESTIMATOR_ACCEL_ERROR,
    IMU: ESTIMATOR_ACCEL_ERROR,
}
"""ESTIMATOR_STATUS flags set (ACCEL_ERROR, "bad IMU data", as for IMU_CLIPPING)."""
SCOPE_ESTIMATOR_CLEAR: dict[str, int] = {
    BARO: ESTIMATOR_VELOCITY_VERT | ESTIMATOR_POS_VERT_ABS,
    VERTICAL: ESTIMATOR_VELOCITY_VERT | ESTIMATOR_POS_VERT_ABS,
    AHRS: ESTIMATOR_ATTITUDE,
}
"""ESTIMATOR_STATUS flags cleared (the vertical solution / the attitude is not trusted)."""
MAG_RATIO_FLOOR = 1.0
"""ESTIMATOR_STATUS mag_ratio sent while a mag fault is active (1.0 = the rejection limit)."""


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


# Bit positions of the per-sample checks inside each stream's mask.
_IMU_ORDER = (
    "gyro_magnitude",
    "accel_magnitude",
    "gyro_saturation",
    "accel_saturation",
    "gyro_stuck",
    "accel_stuck",
    "imu_temperature",
    "imu_dropout",
    "imu_jitter",
    "imu_time_jump",
)
_MAG_ORDER = ("mag_magnitude", "mag_stuck", "mag_dropout")
_BARO_ORDER = ("baro_pressure", "baro_temperature", "baro_stuck", "baro_glitch", "baro_dropout")


class _Interval:
    """Interval statistics of one stream: EWMA mean and mean absolute deviation."""

    __slots__ = ("dev", "k", "last_t", "mean")

    def __init__(self, k: float) -> None:
        self.last_t: float | None = None
        self.mean = 0.0
        self.dev = 0.0
        self.k = k


class BitMonitor:
    """All checks, their debounce state and the pending events. Not thread-safe (one event loop)."""

    def __init__(self, limits: BitLimits | None = None, clock: Callable[[], float] = time.time) -> None:
        self.limits = lim = limits or BitLimits()
        self.clock = clock
        self.faults: dict[str, Fault] = {c.name: Fault(c) for c in CHECKS}
        self.events: list[FaultEvent] = []
        self._imu = [self.faults[n] for n in _IMU_ORDER]
        self._mag = [self.faults[n] for n in _MAG_ORDER]
        self._baro = [self.faults[n] for n in _BARO_ORDER]
        # Faults of each stream that are active or pending (the only ones a passing sample touches).
        self._imu_watch: set[Fault] = set()
        self._mag_watch: set[Fault] = set()
        self._baro_watch: set[Fault] = set()
        self._gyro_max2 = lim.gyro_max_rad_s**2
        self._accel_min2 = lim.accel_min_m_s2**2
        self._accel_max2 = lim.accel_max_m_s2**2
        self._gyro_sat = lim.saturation_frac * lim.gyro_full_scale_rad_s
        self._accel_sat = lim.saturation_frac * lim.accel_full_scale_m_s2
        self._gyro_sat2 = self._gyro_sat**2
        self._accel_sat2 = self._accel_sat**2
        self._mag_min2 = lim.mag_min_gauss**2
        self._mag_max2 = lim.mag_max_gauss**2
        k = 1.0 / lim.jitter_time_constant_n
        self._imu_dt = _Interval(k)
        self._mag_dt = _Interval(k)
        self._baro_dt = _Interval(k)
        self._last_gyro: object = None
        self._last_accel: object = None
        self._gyro_same = 0
        self._accel_same = 0
        self._last_field: object = None
        self._mag_same = 0
        self._last_pressure = math.nan
        self._baro_same = 0
        self._last_counters: dict[str, int] | None = None
        self.imu_samples = 0
        self._imu_samples_at_tick = 0
        self._imu_seen_wall: float | None = None
        self.sys_status_clear = 0
        self.estimator_set = 0
        self.estimator_clear = 0
        self.mag_ratio_floor = 0.0

    # ------------------------------------------------------------------ debounce
    def _fail(self, f: Fault, t: float, detail: dict[str, Any] | None, wall: float | None = None) -> None:
        now = self.clock() if wall is None else wall
        f.count += 1
        f.fails += 1
        f.passes = 0
        if f.first_seen_t_s is None:
            f.first_seen_t_s, f.first_seen_wall_s = t, now
        f.last_seen_t_s, f.last_seen_wall_s = t, now
        if detail:
            f.detail = detail
        if not f.active:
            if f.fails >= f.spec.set_after:
                f.active = True
                f.times_set += 1
                f.set_t_s = t
                f.last_event_wall_s = now
                self._event(f, "set", t, now)
                self._remask()
        elif now - f.last_event_wall_s >= self.limits.occurrence_interval_s:
            f.last_event_wall_s = now
            self._event(f, "occurrence", t, now)

    def _pass(self, f: Fault, t: float, wall: float | None = None) -> bool:
        """Returns True when the fault needs no more watching (clear and no failing run)."""
        f.fails = 0
        if not f.active:
            return True
        f.passes += 1
        if f.passes >= f.spec.clear_after:
            f.active = False
            f.passes = 0
            self._event(f, "cleared", t, self.clock() if wall is None else wall)
            self._remask()
            return True
        return False

    def _event(self, f: Fault, kind: str, t: float, wall: float) -> None:
        self.events.append(
            FaultEvent(f.spec.name, int(f.spec.severity), kind, t, wall, f.count, dict(f.detail))
        )

    def _remask(self) -> None:
        clear = est_set = est_clear = 0
        mag = False
        for f in self.faults.values():
            if f.active:
                scope = f.spec.scope
                clear |= SCOPE_SYS_STATUS[scope]
                est_set |= SCOPE_ESTIMATOR_SET.get(scope, 0)
                est_clear |= SCOPE_ESTIMATOR_CLEAR.get(scope, 0)
                mag = mag or scope == MAG
        self.sys_status_clear, self.estimator_set, self.estimator_clear = clear, est_set, est_clear
        self.mag_ratio_floor = MAG_RATIO_FLOOR if mag else 0.0

    def _update(
        self, order: list[Fault], watch: set[Fault], bad: int, t: float, detail: dict[str, Any] | None
    ) -> None:
        for i, f in enumerate(order):
            if bad >> i & 1:
                self._fail(f, t, detail)
                watch.add(f)
            elif f in watch and self._pass(f, t):
                watch.discard(f)

    def evaluate(
        self,
        name: str,
        failing: bool,
        t: float,
        detail: dict[str, Any] | None = None,
        wall: float | None = None,
    ) -> None:
        """One evaluation of a tick check (or any check, by name)."""
        f = self.faults[name]
        if failing:
            self._fail(f, t, detail, wall)
        elif f.active or f.fails:
            self._pass(f, t, wall)

    # ------------------------------------------------------------------ per-sample input checks
    def imu(self, s: ImuSample) -> None:
        lim = self.limits
        self.imu_samples += 1
        t = s.t_s
        g = s.gyro_rad_s
        a = s.accel_m_s2
        gx, gy, gz = g
        ax, ay, az = a
        g2 = gx * gx + gy * gy + gz * gz
        a2 = ax * ax + ay * ay + az * az
        bad = 0
        if not g2 <= self._gyro_max2:  # NaN fails too
            bad |= 1
        if not self._accel_min2 <= a2 <= self._accel_max2:
            bad |= 2
        if g2 >= self._gyro_sat2 and max(abs(gx), abs(gy), abs(gz)) >= self._gyro_sat:
            bad |= 4
        if a2 >= self._accel_sat2 and max(abs(ax), abs(ay), abs(az)) >= self._accel_sat:
            bad |= 8
        if g == self._last_gyro:
            self._gyro_same += 1
            if self._gyro_same >= lim.imu_stuck_n - 1:
                bad |= 16
        else:
            self._gyro_same = 0
            self._last_gyro = g
        if a == self._last_accel:
            self._accel_same += 1
            if self._accel_same >= lim.imu_stuck_n - 1:
                bad |= 32
        else:
            self._accel_same = 0
            self._last_accel = a
        tc = s.temperature_c
        if tc is not None and not lim.temperature_min_c <= tc <= lim.temperature_max_c:
            bad |= 64
        iv = self._imu_dt
        timing = self._timing(iv, t, lim.time_jump_s)
        if timing:
            bad |= timing << 7
        if bad or self._imu_watch:
            detail = None
            if bad:
                detail = {
                    "gyro_rad_s": list(g),
                    "accel_m_s2": list(a),
                    "temperature_c": tc,
                    "dt_mean_s": iv.mean,
                }
            self._update(self._imu, self._imu_watch, bad, t, detail)

    def _timing(self, iv: _Interval, t: float, jump_s: float | None) -> int:
        """Bits: 1 dropout, 2 jitter, 4 time jump (jump_s None: no jump check)."""
        last = iv.last_t
        iv.last_t = t
        if last is None:
            return 0
        dt = t - last
        if jump_s is not None and (dt < 0.0 or dt > jump_s):
            return 4
        mean = iv.mean
        if mean <= 0.0:
            if dt > 0.0:
                iv.mean = dt
            return 0
        if dt > self.limits.dropout_factor * mean:
            return 1
        if dt <= 0.0:
            return 0
        iv.mean = mean + iv.k * (dt - mean)
        iv.dev += iv.k * (abs(dt - mean) - iv.dev)
        return 2 if iv.dev > self.limits.jitter_frac * iv.mean else 0

    def mag(self, s: MagSample) -> None:
        m = s.field_gauss
        mx, my, mz = m
        m2 = mx * mx + my * my + mz * mz
        bad = 0
        if not self._mag_min2 <= m2 <= self._mag_max2:
            bad |= 1
        if m == self._last_field:
            self._mag_same += 1
            if self._mag_same >= self.limits.mag_stuck_n - 1:
                bad |= 2
        else:
            self._mag_same = 0
            self._last_field = m
        if self._timing(self._mag_dt, s.t_s, None) & 1:
            bad |= 4
        if bad or self._mag_watch:
            detail = {"field_gauss": list(m), "norm_gauss": math.sqrt(m2)} if bad else None
            self._update(self._mag, self._mag_watch, bad, s.t_s, detail)

    def baro(self, s: BaroSample) -> None:
        lim = self.limits
        p = s.pressure_pa
        t = s.t_s
        bad = 0
        if not lim.pressure_min_pa <= p <= lim.pressure_max_pa:
            bad |= 1
        tc = s.temperature_c
        if tc is not None and not lim.temperature_min_c <= tc <= lim.temperature_max_c:
            bad |= 2
        if p == self._last_pressure:
            self._baro_same += 1
            if self._baro_same >= lim.baro_stuck_n - 1:
                bad |= 4
        else:
            self._baro_same = 0
        iv = self._baro_dt
        last_t = iv.last_t
        if last_t is not None and t > last_t:
            rate = abs(p - self._last_pressure) / (t - last_t)
            if rate > lim.pressure_rate_max_pa_s:
                bad |= 8
        self._last_pressure = p
        if self._timing(iv, t, None) & 1:
            bad |= 16
        if bad or self._baro_watch:
            detail = {"pressure_pa": p, "temperature_c": tc} if bad else None
            self._update(self._baro, self._baro_watch, bad, t, detail)

    # ------------------------------------------------------------------ low-rate checks
    def tick(
        self,
        out: EstimatorOutput,
        covariance: np.ndarray[Any, Any],
        counters: Mapping[str, int],
        wall: float | None = None,
    ) -> None:
        """Estimator, intermediate and output checks, once (call at 1-5 Hz)."""
        lim = self.limits
        t = out.time_s
        ev = self.evaluate
        now = self.clock() if wall is None else wall
        # IMU silence, on the wall clock (sample time stands still when nothing arrives).
        if self.imu_samples != self._imu_samples_at_tick:
            self._imu_samples_at_tick = self.imu_samples
            self._imu_seen_wall = now
        if self._imu_seen_wall is not None:
            silent_s = now - self._imu_seen_wall
            ev("imu_timeout", silent_s > lim.imu_timeout_s, t, {"silent_s": silent_s})
        # The estimator's own rejects, from its counters since the last tick and its flags.
        last = self._last_counters
        self._last_counters = dict(counters)
        if last is not None:

            def delta(*names: str) -> int:
                return sum(int(counters.get(n, 0)) - int(last.get(n, 0)) for n in names)

            for sensor in ("imu", "mag", "baro"):
                rejected = delta(*(n for n in counters if n.startswith(f"{sensor}_rejected_")))
                ev(f"est_{sensor}_rejected", rejected > 0, t, {"rejected": rejected})
            jumps = delta("imu_time_jumps", "imu_time_resets")
            ev("est_time_jump", jumps > 0, t, {"jumps": jumps})
            clipped = delta("imu_clipped")
            ev("est_imu_clipping", clipped > 0, t, {"clipped": clipped})
            resets = delta("covariance_resets")
            ev("est_covariance_reset", resets > 0, t, {"resets": resets})
        ev("est_mag_disturbed", bool(out.flags & HealthFlags.MAG_DISTURBED), t)
        aligning = bool(out.flags & HealthFlags.ALIGNING)
        # Covariance (none before alignment).
        if aligning:
            return
        p = np.asarray(covariance, dtype=float)
        finite = bool(np.all(np.isfinite(p)))
        diag = np.diag(p)
        scale = float(np.max(np.abs(diag))) if finite and diag.size else 1.0
        asym = float(np.max(np.abs(p - p.T))) if finite else math.inf
        ev("covariance_asymmetric", asym > lim.cov_asym_tol * max(scale, 1e-12), t, {"max_asym": asym})
        pd = False
        if finite:
            try:
                np.linalg.cholesky(0.5 * (p + p.T))
                pd = True
            except np.linalg.LinAlgError:
                pd = False
        ev("covariance_not_pd", not pd, t)
        in_bounds = finite and bool(np.all(diag > 0.0)) and bool(np.all(diag <= lim.cov_max))
        ev("covariance_bounds", not in_bounds, t, {"max_diag": float(np.max(diag)) if finite else None})
        # Innovation test ratios, persistently high.
        for aid, name in RATIO_CHECKS.items():
            st = out.aid_status.get(aid)
            ratio = float(st.test_ratio) if st is not None else 0.0
            ev(name, not aligning and not ratio <= 1.0, t, {"test_ratio": ratio})
        # Bias estimates.
        for name, vec, limit in (
            ("gyro_bias_limit", out.gyro_bias_rad_s, lim.gyro_bias_max_rad_s),
            ("accel_bias_limit", out.accel_bias_m_s2, lim.accel_bias_max_m_s2),
            ("mag_bias_limit", out.mag_bias_gauss, lim.mag_bias_max_gauss),
        ):
            norm = math.sqrt(sum(v * v for v in vec))
            ev(name, not norm <= limit, t, {"norm": norm})
        # Outputs.
        values = (
            *out.quaternion_wxyz,
            *out.euler_rad,
            *out.angular_rate_rad_s,
            out.altitude_amsl_m,
            out.climb_rate_m_s,
        )
        ev("output_nonfinite", not all(map(math.isfinite, values)), t)
        qn = math.sqrt(sum(q * q for q in out.quaternion_wxyz))
        ev("quaternion_norm", not abs(qn - 1.0) <= lim.quat_norm_tol, t, {"norm": qn})
        alt = out.altitude_amsl_m
        ev(
            "altitude_range",
            not aligning and not lim.altitude_min_m <= alt <= lim.altitude_max_m,
            t,
            {"altitude_amsl_m": alt},
        )
        climb = out.climb_rate_m_s
        ev("climb_rate_range", not abs(climb) <= lim.climb_rate_max_m_s, t, {"climb_rate_m_s": climb})

    # ------------------------------------------------------------------ views
    def drain(self) -> list[FaultEvent]:
        events, self.events = self.events, []
        return events

    def active(self) -> list[Fault]:
        return [f for f in self.faults.values() if f.active]

    def active_summary(self) -> list[dict[str, Any]]:
        """For the MQTT health payload: the active faults, most severe first."""
        rows = sorted(self.active(), key=lambda f: (f.spec.severity, f.spec.name))
        return [
            {
                "name": f.spec.name,
                "severity": int(f.spec.severity),
                "scope": f.spec.scope,
                "since_t_s": f.set_t_s,
                "count": f.count,
            }
            for f in rows
        ]
