"""The estimator: an error-state (indirect) Kalman filter over a strapdown INS, multi-rate.

* Every IMU sample propagates the nominal state (quaternion attitude, NED velocity, lat/lon/h).
* At ``filter_rate_hz`` the covariance is propagated and each aid source's control is asked in
  turn (mav_ahrs.core.aid_sources; each decides its own start, rejection, reset and gain mask):
  GNSS and magnetic heading and baro height with the newest samples of their own streams (each at
  its own sensor's rate), rotor drag and gravity/level with the accelerometer mean over the
  interval, and the horizontal constraint.
* Corrections are injected into the nominal state and the error state is reset to zero
  (mav_ahrs.core.covariance); the health flags are mav_ahrs.core.validity's.

Pure: no I/O, no clock. Time is the samples' own timestamps.
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace

from mav_ahrs.core import amsl_datum, covariance, estimator_state
from mav_ahrs.core import baro as baro_model
from mav_ahrs.core import earth as earth_model
from mav_ahrs.core import kernels as kernel_backends
from mav_ahrs.core.aid_sources import gnss
from mav_ahrs.core.aid_sources.context import StepInputs
from mav_ahrs.core.aid_sources.vehicle import vehicle_model_from_mav_type
from mav_ahrs.core.estimator_state import AID_NAMES, COUNTER_NAMES, EstimatorOutput, EstimatorState
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.initialisation import fresh_state, initialise
from mav_ahrs.core.kalman import AidStatus
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.rotation import FloatArray, Vec3, quat_to_euler
from mav_ahrs.core.state import MAG_BIAS, POS_D, VEL_D
from mav_ahrs.core.step_context import FilterStepContext, end_step, gnss_in_use
from mav_ahrs.core.strapdown import propagate_nominal
from mav_ahrs.core.validity import flags
from mav_ahrs.core.wmm import geomagnetic_field

__all__ = ["AID_NAMES", "COUNTER_NAMES", "Estimator", "EstimatorOutput", "EstimatorState"]

DISRUPT_RANGE_FRACTION = 0.8  # an IMU sample this near full scale invalidates the attitude until re-aided
GAP_RATE_MARGIN_RAD_S = 0.5  # over an IMU gap the vehicle may have turned this fast beyond its last rate
REBOOT_TILT_SIGMA_RAD = math.radians(10.0)  # attitude uncertainty added at an autopilot reboot
REBOOT_YAW_SIGMA_RAD = math.radians(30.0)
TIME_RESET_S = 1.0  # a step back in time larger than this is an autopilot reboot, not a glitch
MAG_ABSURD_GAUSS = 20.0
BARO_MIN_PA, BARO_MAX_PA = 1000.0, 120000.0


class Estimator:
    """Error-state Kalman AHRS. See the module docstring and README "Public API"."""

    def __init__(
        self, params: EstimatorParams | None = None, kernels: str | kernel_backends.Kernels = "numpy"
    ) -> None:
        """``kernels``: the update's backend, "numpy" (the reference) or "numba" (compiled now; the
        ``fast`` extra), or a :class:`~mav_ahrs.core.kernels.Kernels`; see mav_ahrs.core.kernels."""
        self.params = params if params is not None else EstimatorParams()
        self._configured_params = self.params  # a learned site (in the state) goes on top of these
        self.coeffs = Coefficients.from_params(self.params)
        self._vehicle_model_detected = "other"
        self._armed: bool | None = None
        if not isinstance(kernels, kernel_backends.Kernels):
            kernels = kernel_backends.backend(kernels)  # compiled now, not at the first filter step
        self._kernels = kernels
        self._s = self._fresh_state()

    # ------------------------------------------------------------------ state handling
    def _fresh_state(self) -> EstimatorState:
        return fresh_state(self.params, self.coeffs, self._vehicle_model_detected, self._armed)

    def get_state(self) -> EstimatorState:
        """A deep copy of the whole mutable state (save)."""
        return copy.deepcopy(self._s)

    def set_state(self, state: EstimatorState) -> None:
        """Restore a state from :meth:`get_state`, with the site it had learned; the output continues
        exactly."""
        self._s = copy.deepcopy(state)
        p = self._configured_params
        if state.learned_site is not None:
            lat, lon, alt, year = state.learned_site
            p = replace(p, latitude_deg=lat, longitude_deg=lon, altitude_m=alt, decimal_year=year)
        if p != self.params:
            self.params, self.coeffs = p, Coefficients.from_params(p)

    def set_vehicle_type(self, mav_type: int | None) -> None:
        """The autopilot's HEARTBEAT MAV_TYPE: picks the vehicle-model aid when vehicle_model='auto'."""
        self._vehicle_model_detected = vehicle_model_from_mav_type(mav_type)
        assert self._s.vehicle is not None
        self._s.vehicle.detected = self._vehicle_model_detected

    def set_armed(self, armed: bool) -> None:
        """The autopilot's arming state: the drag aid needs thrust along body z."""
        s = self._s
        assert s.vehicle is not None
        if self._armed is not None and armed != self._armed and s.mag is not None:
            s.mag.learner.clear()  # motor current moves the compass offset: a new learning window
        if armed != bool(self._armed) and (self._armed is not None or s.aligned):  # a .bin says only "armed"
            s.motor_change_s = s.imu_time_s if s.imu_time_s is not None else -math.inf  # IMU biases may shift
        self._armed = s.vehicle.armed = armed

    @property
    def vehicle_model(self) -> str:
        assert self._s.vehicle is not None
        return self._s.vehicle.model

    def reset_mag_bias(self) -> None:
        """Forget the hard-iron estimate: the compass input has changed (a new calibration applied).
        The states learned the old input's residual offset, wrong for the new one until re-learned
        (which needs rotation): zero, with the initial uncertainty and no correlations."""
        s = self._s
        s.nominal.mag_bias_gauss = (0.0, 0.0, 0.0)
        if s.mag is not None:  # the learner's samples and fit were of the old input
            s.mag.learner = s.mag.learner.renewed()
        covariance.reset_states(s.filt.covariance, MAG_BIAS, self.params.mag_bias_initial_sigma_gauss**2)
        s.sigma_cache = None

    def set_site(
        self, latitude_deg: float, longitude_deg: float, altitude_m: float, decimal_year: float
    ) -> None:
        """Learn the site after start (e.g. from a GPS fix): WMM declination, earth rate and gravity.

        The declination is the WMM's unless ``params.declination_deg`` is configured (that wins).
        Aligned, the attitude is turned about the down axis by the declination change: the heading
        reference moves (magnetic -> true north), so yaw steps by exactly that change and roll and
        pitch do not move; the NED velocity and the NED blocks of P (position, velocity, attitude) turn
        with it, so heading innovations are unchanged. The position and its origin shift together to
        the site. Earth rate (off while the site was unknown) and normal gravity take the site's
        values at once; the gyro-bias states, which held the earth rate's body projection (<= 15 deg/h)
        meanwhile, re-learn it through the aids. A field reference measured at alignment is kept; the
        WMM's fills only what is unknown. SITE_UNKNOWN and HEADING_MAGNETIC clear. The site becomes
        part of ``params`` and of the state (:meth:`get_state` carries it). Raises ValueError on an
        invalid site.
        """
        p = replace(
            self.params,
            latitude_deg=float(latitude_deg),
            longitude_deg=float(longitude_deg),
            altitude_m=float(altitude_m),
            decimal_year=float(decimal_year),
        )
        fm = geomagnetic_field(
            p.latitude_deg or 0.0, p.longitude_deg or 0.0, p.altitude_m or 0.0, p.decimal_year
        )
        self.params, self.coeffs = p, Coefficients.from_params(p)
        s = self._s
        s.learned_site = (float(latitude_deg), float(longitude_deg), float(altitude_m), float(decimal_year))
        s.wmm_field = (fm.total_nt * 1e-5, math.radians(fm.inclination_deg))
        x = s.nominal
        lat, lon = math.radians(float(latitude_deg)), math.radians(float(longitude_deg))
        if s.aligned:
            x.latitude_rad += lat - s.origin_lat_rad
            x.longitude_rad += lon - s.origin_lon_rad
            s.earth = earth_model.local_earth(x.latitude_rad, x.height_m, self.coeffs.earth_rate_enabled)
        else:
            x.latitude_rad, x.longitude_rad, x.height_m = lat, lon, float(altitude_m)
        s.origin_lat_rad, s.origin_lon_rad = lat, lon
        if s.mag is not None:
            if s.mag.reference_norm_gauss is None:
                s.mag.reference_norm_gauss = fm.total_nt * 1e-5
            if s.mag.reference_inclination_rad is None:
                s.mag.reference_inclination_rad = math.radians(fm.inclination_deg)
        decl = math.radians(p.declination_deg if p.declination_deg is not None else fm.declination_deg)
        turn = math.remainder(decl - s.declination_rad, 2.0 * math.pi)
        if decl != s.declination_rad:  # a new prior: what was learned against the old one is gone
            dropped = covariance.forget_declination(s, math.radians(p.mag_declination_sigma_deg) ** 2)
            turn = math.remainder(turn - dropped, 2.0 * math.pi)
        s.declination_rad, s.declination_known = decl, True
        if s.aligned and turn != 0.0:
            covariance.turn_heading(s, turn)

    def reset(self) -> None:
        site = self._s.learned_site  # the site stays learned (it is in params too)
        self._s = self._fresh_state()
        self._s.learned_site = site

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._s.counters)

    @property
    def aligned(self) -> bool:
        return self._s.aligned

    @property
    def covariance(self) -> FloatArray:
        return self._s.filt.covariance.copy()

    # ------------------------------------------------------------------ inputs
    def push_imu(
        self, t_s: float, gyro_rad_s: Vec3, accel_m_s2: Vec3, temperature_c: float | None = None
    ) -> bool:
        """Body-FRD rate (rad/s) and specific force (m/s^2), each the mean over the interval ending at t_s.

        Returns False if the sample was rejected (the reason is counted and flagged).
        """
        s = self._s
        c = s.counters
        p = self.params
        try:
            gx, gy, gz = float(gyro_rad_s[0]), float(gyro_rad_s[1]), float(gyro_rad_s[2])
            fx, fy, fz = float(accel_m_s2[0]), float(accel_m_s2[1]), float(accel_m_s2[2])
            t = float(t_s)
        except (TypeError, ValueError, IndexError):
            return self._bad(c, "imu_rejected_nonfinite", t_s)
        if not all(map(math.isfinite, (t, gx, gy, gz, fx, fy, fz))):
            return self._bad(c, "imu_rejected_nonfinite", t)
        g_max = max(abs(gx), abs(gy), abs(gz))
        f_max = max(abs(fx), abs(fy), abs(fz))
        if g_max > 2.0 * p.gyro_range_rad_s or f_max > 2.0 * p.accel_range_m_s2:
            return self._bad(c, "imu_rejected_range", t)
        if g_max >= 0.999 * p.gyro_range_rad_s or f_max >= 0.999 * p.accel_range_m_s2:
            c["imu_clipped"] += 1
            s.last_clip_s = t
        near = DISRUPT_RANGE_FRACTION
        if g_max >= near * p.gyro_range_rad_s or f_max >= near * p.accel_range_m_s2:
            s.disrupted_s = t  # near full scale: the integrated attitude is no longer to be trusted
        prev = s.imu_time_s
        if prev is not None:
            dt = t - prev
            if dt <= 0.0:
                if dt < -TIME_RESET_S:
                    # Autopilot reboot: restart the time base, keep the solution.
                    c["imu_time_resets"] += 1
                    s.imu_time_s = t
                    s.last_time_jump_s = s.disrupted_s = t
                    if s.aligned:
                        covariance.inflate_attitude(s, REBOOT_TILT_SIGMA_RAD, REBOOT_YAW_SIGMA_RAD)
                    s.last_mag_s = s.last_baro_s = s.last_airspeed_s = s.last_gnss_s = None
                    s.pending_mag = s.pending_baro = s.pending_airspeed = None
                    return False
                return self._bad(c, "imu_rejected_time", t)
        c["imu_accepted"] += 1
        s.imu_time_s = t
        gyro = (gx, gy, gz)
        accel = (fx, fy, fz)
        if not s.aligned:
            result = s.aligner.add_imu(t, gyro, accel, p)
            if result is not None:
                initialise(s, t, result, p, self.coeffs, self._kernels)
            return True
        assert prev is not None
        dt = t - prev
        if dt > p.imu_max_dt_s:
            c["imu_time_jumps"] += 1
            s.last_time_jump_s = s.disrupted_s = t
            # Not integrated: the attitude change over the gap is unknown. Grow P for the gap, and
            # the attitude by what the last rate (plus a margin) could have turned it meanwhile.
            covariance.propagate(s, p, self.coeffs, min(dt, 5.0))
            lr = s.last_rate_rad_s
            turn = (math.sqrt(lr[0] * lr[0] + lr[1] * lr[1] + lr[2] * lr[2]) + GAP_RATE_MARGIN_RAD_S) * dt
            covariance.inflate_attitude(s, min(turn, math.pi), min(turn, math.pi))
            s.sigma_cache = None
            s.prev_dtheta = s.prev_dvel = (0.0, 0.0, 0.0)
            return True
        self._propagate_nominal(gyro, accel, dt)
        if s.interval_s >= self.coeffs.filter_period_s - 1e-6:
            self._filter_step()
        return True

    def push_mag(self, t_s: float, mag: Vec3) -> bool:
        """Body-FRD magnetic field in ``params.mag_unit``; the newest is fused at the next filter step."""
        s = self._s
        c = s.counters
        try:
            t = float(t_s)
            scale = self.coeffs.mag_scale_to_gauss
            m = (float(mag[0]) * scale, float(mag[1]) * scale, float(mag[2]) * scale)
        except (TypeError, ValueError, IndexError):
            return self._bad(c, "mag_rejected_nonfinite", t_s)
        if not all(map(math.isfinite, (t, *m))):
            return self._bad(c, "mag_rejected_nonfinite", t)
        norm = math.hypot(*m)  # no overflow for absurd values
        if norm > MAG_ABSURD_GAUSS or norm < 1e-4:
            return self._bad(c, "mag_rejected_range", t)
        if _repeats_or_steps_back(s.last_mag_s, t):
            return self._bad(c, "mag_rejected_time", t)
        s.last_mag_s = t
        c["mag_accepted"] += 1
        if not s.aligned:
            s.aligner.add_mag(m)
            return True
        if s.pending_mag is not None:
            c["mag_overwritten"] += 1
        s.pending_mag = (t, m)
        return True

    def push_baro(self, t_s: float, pressure_pa: float, temperature_c: float | None = None) -> bool:
        """Static pressure in Pa (temperature is accepted for the record; eq. 3 uses ISA)."""
        s = self._s
        c = s.counters
        try:
            t = float(t_s)
            pressure = float(pressure_pa)
        except (TypeError, ValueError):
            return self._bad(c, "baro_rejected_nonfinite", t_s)
        if not (math.isfinite(t) and math.isfinite(pressure)):
            return self._bad(c, "baro_rejected_nonfinite", t)
        if not BARO_MIN_PA < pressure < BARO_MAX_PA:
            return self._bad(c, "baro_rejected_range", t)
        if _repeats_or_steps_back(s.last_baro_s, t):
            return self._bad(c, "baro_rejected_time", t)
        assert s.baro is not None
        if s.baro.too_old(s.imu_time_s, t):
            return self._bad(c, "baro_rejected_time", t)
        s.last_baro_s = t
        c["baro_accepted"] += 1
        height = baro_model.altitude_from_pressure(pressure)
        if not s.aligned:
            s.aligner.add_baro(height)
            return True
        if s.pending_baro is not None:
            c["baro_overwritten"] += 1
        s.pending_baro = (t, height)
        return True

    def push_gnss(self, t_s: float, fix: gnss.GnssFix) -> bool:
        """A receiver solution; the newest is fused at the next filter step (quality checked there)."""
        s = self._s
        c = s.counters
        try:
            t = float(t_s)
        except (TypeError, ValueError):
            return self._bad(c, "gnss_rejected_time", t_s)
        if not math.isfinite(t) or _repeats_or_steps_back(s.last_gnss_s, t):
            return self._bad(c, "gnss_rejected_time", t)
        s.last_gnss_s = t
        c["gnss_accepted"] += 1
        if not s.aligned:
            return True
        if s.pending_gnss is not None:
            c["gnss_overwritten"] += 1
        s.pending_gnss = (t, fix)
        return True

    def push_airspeed(self, t_s: float, eas_m_s: float) -> bool:
        """An equivalent airspeed (VFR_HUD); the newest is fused at the next step (aid_sources.airspeed)."""
        s = self._s
        assert s.airspeed is not None
        verdict, t = s.airspeed.admit(s.last_airspeed_s, t_s, eas_m_s)
        if verdict == "rejected":
            return self._bad(s.counters, "airspeed_rejected", t)
        s.counters[f"airspeed_{verdict}"] += 1
        if verdict == "ignored":
            return False
        s.last_airspeed_s = t
        if s.aligned:
            s.pending_airspeed = (t, float(eas_m_s))
        return True

    def gnss_in_use(self) -> bool:
        return gnss_in_use(self._s, self.params)

    def _bad(self, counters: dict[str, int], name: str, t: object) -> bool:
        counters[name] += 1
        if isinstance(t, int | float) and math.isfinite(t):
            self._s.last_bad_input_s = float(t)
        elif self._s.imu_time_s is not None:
            self._s.last_bad_input_s = self._s.imu_time_s
        return False

    # ------------------------------------------------------------------ propagation
    def _propagate_nominal(self, gyro: Vec3, accel: Vec3, dt: float) -> None:
        s = self._s
        x = s.nominal
        bg, ba = x.gyro_bias_rad_s, x.accel_bias_m_s2
        rate = (gyro[0] - bg[0], gyro[1] - bg[1], (gyro[2] - bg[2]) / (1.0 + x.gyro_scale_z))
        force = (accel[0] - ba[0], accel[1] - ba[1], accel[2] - ba[2])
        assert s.earth is not None
        s.prev_dtheta, s.prev_dvel, f_ned = propagate_nominal(
            x, s.earth, rate, force, dt, s.prev_dtheta, s.prev_dvel
        )
        s.last_rate_rad_s = rate
        s.interval_s += dt
        s.interval_n += 1
        a = s.interval_accel_sum
        s.interval_accel_sum = (a[0] + accel[0], a[1] + accel[1], a[2] + accel[2])
        fs = s.interval_fned_sum
        s.interval_fned_sum = (fs[0] + f_ned[0] * dt, fs[1] + f_ned[1] * dt, fs[2] + f_ned[2] * dt)
        s.interval_rate_sq_sum += (rate[0] * rate[0] + rate[1] * rate[1] + rate[2] * rate[2]) * dt
        s.interval_rate_z_sum += rate[2] * dt
        # Yaw rate in NED for the hard-iron observability test.
        w, qx, qy, qz = x.quat_wxyz
        s.interval_yaw_rate_sum += (
            2.0 * (qx * qz - w * qy) * rate[0]
            + 2.0 * (qy * qz + w * qx) * rate[1]
            + (1.0 - 2.0 * (qx * qx + qy * qy)) * rate[2]
        ) * dt

    def _filter_step(self) -> None:
        """Propagate P over the interval, then ask each aid source in turn (each decides for itself
        whether to start, fuse, reject or reset), then keep P honest."""
        s = self._s
        inputs = self._close_interval()
        ctx = FilterStepContext(s, self.params, self._kernels, inputs)
        assert s.gnss is not None and s.drag is not None and s.gravity is not None and s.airspeed is not None
        assert s.mag is not None and s.baro is not None and s.horizontal is not None and s.amsl is not None
        fix, s.pending_gnss = s.pending_gnss, None
        amsl_datum.step(s.amsl, ctx, fix, s.gnss, s.baro.started)
        s.gnss.step(ctx, fix)
        s.drag.step(ctx)
        air, s.pending_airspeed = s.pending_airspeed, None
        s.airspeed.step(ctx, air)
        s.gravity.step(ctx)
        mag, s.pending_mag = s.pending_mag, None
        s.mag.step(ctx, mag)
        baro, s.pending_baro = s.pending_baro, None
        s.baro.step(ctx, baro)
        s.horizontal.step(ctx)
        end_step(s, ctx)
        covariance.check(s, inputs.time_s)

    def _close_interval(self) -> StepInputs:
        """Propagate P over the IMU interval just ended, summarise it, and start the next."""
        s = self._s
        x = s.nominal
        t = s.imu_time_s
        assert t is not None and s.mag is not None
        dt = s.interval_s
        n = s.interval_n
        fs = s.interval_fned_sum
        f_ned_mean = (fs[0] / dt, fs[1] / dt, fs[2] / dt)
        mean_rate_sq, mean_rate_z = s.interval_rate_sq_sum / dt, s.interval_rate_z_sum / dt
        if mean_rate_sq > self.params.gyro_scale_z_learn_max_rate_rad_s**2:
            mean_rate_z = 0.0  # too fast to tell a scale error from sampling and filter lag
        covariance.propagate(s, self.params, self.coeffs, dt, f_ned_mean, mean_rate_sq, mean_rate_z)
        assert s.earth is not None
        s.accel_ned_m_s2 = (f_ned_mean[0], f_ned_mean[1], f_ned_mean[2] + s.earth.gravity_m_s2)
        mean_accel = (s.interval_accel_sum[0] / n, s.interval_accel_sum[1] / n, s.interval_accel_sum[2] / n)
        yaw_rate = s.interval_yaw_rate_sum / dt
        s.mag.update_rotation_rate(yaw_rate, dt)
        s.interval_s = 0.0
        s.interval_n = 0
        s.interval_accel_sum = (0.0, 0.0, 0.0)
        s.interval_fned_sum = (0.0, 0.0, 0.0)
        s.interval_yaw_rate_sum = 0.0
        s.interval_rate_sq_sum = 0.0
        s.interval_rate_z_sum = 0.0
        s.counters["filter_steps"] += 1
        s.filt.time_s = t
        s.earth = earth_model.local_earth(x.latitude_rad, x.height_m, self.coeffs.earth_rate_enabled)
        return StepInputs(t, dt, mean_accel, yaw_rate, mean_rate_sq)

    # ------------------------------------------------------------------ outputs
    def flags(self) -> HealthFlags:
        return self._flags(self._sigmas())

    def _flags(self, sigmas: tuple[float, float, float]) -> HealthFlags:
        return flags(self._s, self.params, sigmas, self.gnss_in_use())

    def _sigmas(self) -> tuple[float, float, float]:
        """Roll/pitch/yaw 1-sigma, cached until P changes (P changes only at filter steps)."""
        s = self._s
        if not s.aligned:
            return (math.pi,) * 3
        if s.sigma_cache_step != s.counters["filter_steps"] or s.sigma_cache is None:
            s.sigma_cache = self._attitude_sigmas()
            s.sigma_cache_step = s.counters["filter_steps"]
        return s.sigma_cache

    def _attitude_sigmas(self) -> tuple[float, float, float]:
        return covariance.attitude_sigmas(self._s)

    def output(self, with_aid_status: bool = True) -> EstimatorOutput:
        """The current solution. ``with_aid_status=False`` skips copying the per-aid records (faster)."""
        s = self._s
        x = s.nominal
        cov = s.filt.covariance
        sig_roll, sig_pitch, sig_yaw = self._sigmas()
        return estimator_state.make_output(  # positionally, in EstimatorOutput's field order
            s.imu_time_s if s.imu_time_s is not None else 0.0,  # time_s
            x.quat_wxyz,  # quaternion_wxyz
            quat_to_euler(x.quat_wxyz),  # euler_rad
            s.last_rate_rad_s,  # angular_rate_rad_s
            s.amsl.amsl_m(x.height_m) if s.amsl is not None else x.height_m,  # altitude_amsl_m
            x.height_m,  # pressure_altitude_m
            x.height_m - s.power_on_height_m,  # altitude_relative_m
            -x.velocity_ned_m_s[2],  # climb_rate_m_s
            x.velocity_ned_m_s,  # velocity_ned_m_s
            x.gyro_bias_rad_s,  # gyro_bias_rad_s
            x.accel_bias_m_s2,  # accel_bias_m_s2
            x.mag_bias_gauss,  # mag_bias_gauss
            sig_roll,  # sigma_roll_rad
            sig_pitch,  # sigma_pitch_rad
            sig_yaw,  # sigma_yaw_rad
            math.sqrt(max(float(cov[POS_D, POS_D]), 0.0)) if s.aligned else math.inf,  # sigma_altitude_m
            math.sqrt(max(float(cov[VEL_D, VEL_D]), 0.0)) if s.aligned else math.inf,  # sigma_climb_rate_m_s
            self._flags((sig_roll, sig_pitch, sig_yaw)),  # flags
            self._aid_status_copy() if with_aid_status else {},  # aid_status
        )

    def _aid_status_copy(self) -> dict[str, AidStatus]:
        return {k: v.snapshot() for k, v in self._s.status.items()}


def _repeats_or_steps_back(last_s: float | None, t: float) -> bool:
    """A repeated or slightly earlier stamp is rejected; a big step back is a reboot and is taken."""
    return last_s is not None and last_s - TIME_RESET_S <= t <= last_s
