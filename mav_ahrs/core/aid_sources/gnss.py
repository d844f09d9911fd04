"""GNSS aid: NED velocity and horizontal position from a GNSS receiver (GPS_RAW_INT, GPS_INPUT, a log's GPS).

Fusion: the receiver's velocity and horizontal position describe the vehicle ``delay_s`` before the
sample's stamp (measurement and transport latency). The nominal state is taken back to that time to
first order (v - a dt, r - v dt, with a the mean NED acceleration of the last filter interval) and
the error is assumed constant over the delay, as the output predictors of PX4 EKF2 and ArduPilot
EKF3 do with a buffer. Residual = z - h(x); H picks the velocity and position error states, so
tilt and heading become observable through the velocity dynamics (-[f^n x] phi): the accelerometer
no longer has to be trusted as a gravity reference during sustained acceleration.

Control: a sample is usable only with a 3-D fix, enough satellites and accuracies (where the
receiver reports them) below the configured limits. Vertical velocity is fused only when the
receiver sends it (GPS_RAW_INT does not); height stays the barometer's. At a (re)start the
horizontal position is taken from the fix (its correlations forgotten) and the fix is fused
ungated; in use, the gate rejects. The hard iron gets no gain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mav_ahrs.core.aid_sources.context import MASK_NO_MAG_BIAS, AidContext
from mav_ahrs.core.earth import LocalEarth
from mav_ahrs.core.kalman import AidStatus, Observation, accept, reject
from mav_ahrs.core.latency import LagEstimator
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import Vec3
from mav_ahrs.core.state import ERROR_STATE_SIZE, POS, VEL, NominalState


@dataclass(frozen=True, slots=True)
class GnssFix:
    """One receiver solution in SI: degrees for lat/lon, metres, m/s. None = not reported."""

    fix_type: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    velocity_ned_m_s: tuple[float, float, float | None]
    satellites: int | None = None
    horizontal_accuracy_m: float | None = None
    vertical_accuracy_m: float | None = None
    speed_accuracy_m_s: float | None = None


def observe(
    fix: GnssFix,
    offset_north_m: float,
    offset_east_m: float,
    velocity_ned_m_s: Vec3,
    accel_ned_m_s2: Vec3,
    delay_s: float,
    velocity_var: float,
    position_var: float,
    fuse_position: bool,
) -> Observation:
    """``offset_*``: the nominal position relative to the fix's own origin (see the estimator)."""
    vn, ve, vd = velocity_ned_m_s
    an, ae, ad = accel_ned_m_s2
    zn, ze, zd = fix.velocity_ned_m_s
    rows: list[tuple[int, float, float]] = [
        (VEL.start, zn - (vn - an * delay_s), velocity_var),
        (VEL.start + 1, ze - (ve - ae * delay_s), velocity_var),
    ]
    if zd is not None:
        rows.append((VEL.start + 2, zd - (vd - ad * delay_s), 2.0 * velocity_var))
    if fuse_position:
        rows.append((POS.start, -(offset_north_m - vn * delay_s), position_var))
        rows.append((POS.start + 1, -(offset_east_m - ve * delay_s), position_var))
    h = np.zeros((len(rows), ERROR_STATE_SIZE))
    for i, (col, _, _) in enumerate(rows):
        h[i, col] = 1.0
    return Observation(
        residual=np.array([r[1] for r in rows]),
        jacobian=h,
        noise_variance=np.array([r[2] for r in rows]),
    )


def horizontal_offset_m(
    x: NominalState, earth: LocalEarth, latitude_rad: float, longitude_rad: float
) -> tuple[float, float]:
    """Nominal horizontal position north/east of a point, in metres (small-offset, local radii)."""
    north = (x.latitude_rad - latitude_rad) * (earth.meridian_radius_m + x.height_m)
    east = math.remainder(x.longitude_rad - longitude_rad, 2.0 * math.pi) * (
        (earth.transverse_radius_m + x.height_m) * earth.cos_latitude
    )
    return north, east


def in_use(status: AidStatus, time_s: float | None, timeout_s: float) -> bool:
    """A fix was fused within ``timeout_s`` of ``time_s``."""
    last = status.time_last_fused_s
    return last is not None and time_s is not None and time_s - last <= timeout_s


class GnssControl:
    """Quality checks, the noise model and the start / reject policy of the GNSS aid."""

    def __init__(self, params: EstimatorParams) -> None:
        self.min_satellites = params.gnss_min_satellites
        self.max_horizontal_accuracy_m = params.gnss_max_horizontal_accuracy_m
        self.max_speed_accuracy_m_s = params.gnss_max_speed_accuracy_m_s
        self.velocity_noise_m_s = params.gnss_velocity_noise_m_s
        self.position_noise_m = params.gnss_position_noise_m
        self.gate_sigma = params.gnss_gate_sigma
        self.delay = LagEstimator(params.gnss_delay_s, max_s=0.6)

    @property
    def delay_s(self) -> float:
        return self.delay.lag_s

    def learn_delay(
        self, t_s: float, fix: GnssFix, velocity_ned_m_s: Vec3, accel_ned_m_s2: Vec3, age_s: float
    ) -> None:
        """Scores the lags on the ground speed alone, which no heading error changes
        (mav_ahrs.core.latency). ``age_s``: how long before the current state the fix was stamped."""
        speed = math.hypot(fix.velocity_ned_m_s[0], fix.velocity_ned_m_s[1])
        vn, ve, _ = velocity_ned_m_s
        an, ae, _ = accel_ned_m_s2
        if math.hypot(an, ae) < 0.2:  # the candidates hardly differ: keep what was learned
            return

        def residual_at(lag: float) -> float:
            back = lag + age_s
            return speed - math.hypot(vn - an * back, ve - ae * back)

        self.delay.update(t_s, residual_at, self.velocity_var(fix))

    def precheck(self, fix: GnssFix) -> str:
        """Empty if usable, else why not."""
        if fix.fix_type < 3:
            return "no 3-D fix"
        if fix.satellites is not None and fix.satellites < self.min_satellites:
            return "too few satellites"
        hacc = fix.horizontal_accuracy_m
        if hacc is not None and hacc > self.max_horizontal_accuracy_m:
            return "horizontal accuracy too poor"
        sacc = fix.speed_accuracy_m_s
        if sacc is not None and sacc > self.max_speed_accuracy_m_s:
            return "speed accuracy too poor"
        vd = fix.velocity_ned_m_s[2]  # a log's VZ is fused when sent: it must be a number too
        values = (fix.latitude_deg, fix.longitude_deg, *fix.velocity_ned_m_s[:2], 0.0 if vd is None else vd)
        if not all(map(math.isfinite, values)) or abs(fix.latitude_deg) > 90.0:
            return "non-finite fix"
        return ""

    def velocity_var(self, fix: GnssFix) -> float:
        sacc = fix.speed_accuracy_m_s
        sigma = max(self.velocity_noise_m_s, sacc if sacc is not None else 0.0)
        return sigma * sigma

    def position_var(self, fix: GnssFix) -> float:
        hacc = fix.horizontal_accuracy_m
        sigma = max(self.position_noise_m, hacc if hacc is not None else 0.0)
        return sigma * sigma

    def step(self, ctx: AidContext, sample: tuple[float, GnssFix] | None) -> None:
        """The newest fix (its time, the fix), if one came since the last filter step."""
        if sample is None:
            return
        t = ctx.inputs.time_s
        x = ctx.nominal
        t_fix, fix = sample
        status = ctx.status("gnss")
        status.active = ctx.params.enable_gnss_aid
        reason = self.precheck(fix) if ctx.params.enable_gnss_aid else "disabled"
        if reason:
            reject(status, reason)
            return
        lat, lon = math.radians(fix.latitude_deg), math.radians(fix.longitude_deg)
        if not ctx.gnss_in_use():
            # (Re)start: take the fix's horizontal position rather than fuse a jump of kilometres.
            x.latitude_rad, x.longitude_rad = lat, lon
            ctx.reset_states(slice(POS.start, POS.start + 2), self.position_var(fix))
            if ctx.velocity_was_air_relative:  # the wind is in it: take the ground's velocity instead
                vd = x.velocity_ned_m_s[2]
                x.velocity_ned_m_s = (fix.velocity_ned_m_s[0], fix.velocity_ned_m_s[1], vd)
                ctx.reset_states(slice(VEL.start, VEL.start + 2), self.velocity_var(fix))
        north, east = horizontal_offset_m(x, ctx.earth, lat, lon)
        age_s = max(0.0, t - t_fix)  # the fix waited for this filter step
        if ctx.gnss_in_use():
            self.learn_delay(t, fix, x.velocity_ned_m_s, ctx.accel_ned_m_s2, age_s)
        obs = observe(
            fix,
            north,
            east,
            x.velocity_ned_m_s,
            ctx.accel_ned_m_s2,
            self.delay_s + age_s,
            self.velocity_var(fix),
            self.position_var(fix),
            fuse_position=True,
        )
        sm, ratio = ctx.gate(status, obs, self.gate_sigma)
        if ratio > 1.0 and ctx.gnss_in_use():
            reject(status, "innovation gate")
            return
        ctx.fuse(obs, sm, MASK_NO_MAG_BIAS)
        accept(status, t)
