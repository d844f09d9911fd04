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

One health model, four places: each fault has a *scope*, and the monitor keeps the scopes of the
active faults (:attr:`BitMonitor.active_scopes`). mav_ahrs/io/mavlink/health_bits.py maps them to
the SYS_STATUS health bits cleared and the ESTIMATOR_STATUS flags set or cleared (a mag fault, for
which ESTIMATOR_STATUS has no flag, raises ``mag_ratio`` to at least 1.0, the rejection limit);
STATUSTEXT names the fault, and the MQTT health payload lists active faults. The checks themselves
are in mav_ahrs/health/checks.py.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.health.checks import (
    ACCEL,
    AHRS,
    BARO,
    CHECK_BY_NAME,
    CHECKS,
    GYRO,
    IMU,
    MAG,
    RATIO_CHECKS,
    VERTICAL,
    BitLimits,
    CheckSpec,
    Fault,
    FaultEvent,
    Severity,
    wall_iso,
)
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample

__all__ = [  # the checks' names are re-exported: mav_ahrs.health.bit is the BIT's one import
    "ACCEL",
    "AHRS",
    "BARO",
    "CHECKS",
    "CHECK_BY_NAME",
    "GYRO",
    "IMU",
    "MAG",
    "RATIO_CHECKS",
    "VERTICAL",
    "BitLimits",
    "BitMonitor",
    "CheckSpec",
    "Fault",
    "FaultEvent",
    "Severity",
    "wall_iso",
]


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
        self.active_scopes: frozenset[str] = frozenset()
        """The scopes of the active faults (mav_ahrs.io.mavlink.health_bits maps them to bits)."""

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
        self.active_scopes = frozenset(f.spec.scope for f in self.faults.values() if f.active)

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
        t = out.time_s
        self._tick_imu_silence(t, self.clock() if wall is None else wall)
        self._tick_estimator_rejects(t, counters)
        self.evaluate("est_mag_disturbed", bool(out.flags & HealthFlags.MAG_DISTURBED), t)
        if out.flags & HealthFlags.ALIGNING:
            return  # no covariance before alignment, nor a solution to judge
        self._tick_covariance(t, covariance)
        self._tick_solution(out)

    def _tick_imu_silence(self, t: float, now: float) -> None:
        # On the wall clock: sample time stands still when nothing arrives.
        if self.imu_samples != self._imu_samples_at_tick:
            self._imu_samples_at_tick = self.imu_samples
            self._imu_seen_wall = now
        if self._imu_seen_wall is not None:
            silent_s = now - self._imu_seen_wall
            self.evaluate("imu_timeout", silent_s > self.limits.imu_timeout_s, t, {"silent_s": silent_s})

    def _tick_estimator_rejects(self, t: float, counters: Mapping[str, int]) -> None:
        """The estimator's own rejects, from its counters since the last tick."""
        ev = self.evaluate
        last = self._last_counters
        self._last_counters = dict(counters)
        if last is None:
            return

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

    def _tick_covariance(self, t: float, covariance: np.ndarray[Any, Any]) -> None:
        lim = self.limits
        ev = self.evaluate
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

    def _tick_solution(self, out: EstimatorOutput) -> None:
        """Innovation test ratios (persistently high), bias estimates and the outputs, once aligned."""
        lim = self.limits
        t = out.time_s
        ev = self.evaluate
        for aid, name in RATIO_CHECKS.items():
            st = out.aid_status.get(aid)
            ratio = float(st.test_ratio) if st is not None else 0.0
            ev(name, not ratio <= 1.0, t, {"test_ratio": ratio})
        for name, vec, limit in (
            ("gyro_bias_limit", out.gyro_bias_rad_s, lim.gyro_bias_max_rad_s),
            ("accel_bias_limit", out.accel_bias_m_s2, lim.accel_bias_max_m_s2),
            ("mag_bias_limit", out.mag_bias_gauss, lim.mag_bias_max_gauss),
        ):
            norm = math.sqrt(sum(v * v for v in vec))
            ev(name, not norm <= limit, t, {"norm": norm})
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
        altitude_ok = lim.altitude_min_m <= alt <= lim.altitude_max_m
        ev("altitude_range", not altitude_ok, t, {"altitude_amsl_m": alt})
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
