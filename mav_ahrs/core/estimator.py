"""The estimator: an error-state (indirect) Kalman filter over a strapdown INS, multi-rate.

* Every IMU sample propagates the nominal state (quaternion attitude, NED velocity, lat/lon/h).
* At ``filter_rate_hz`` the covariance is propagated and the aid sources run: gravity/level from
  the accelerometer mean over the interval, magnetic heading and baro height from the newest
  samples of their own streams (each at its own sensor's rate), and the horizontal constraint.
* Corrections are injected into the nominal state and the error state is reset to zero.

Pure: no I/O, no clock. Time is the samples' own timestamps.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace

import numpy as np

from mav_ahrs.core import baro as baro_model
from mav_ahrs.core import earth as earth_model
from mav_ahrs.core import kernels as kernel_backends
from mav_ahrs.core import mag_learner as mag_fit
from mav_ahrs.core.aid_sources import baro_height, drag, gnss, gravity, horizontal_constraint, mag_heading
from mav_ahrs.core.alignment import Aligner, AlignmentResult
from mav_ahrs.core.error_model import error_dynamics, process_noise_diagonal, transition_matrix
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.kalman import (
    AidStatus,
    GateRecovery,
    Observation,
    accept,
    correlated_noise_variance,
    gate,
    joseph_update,
    record,
    reject,
)
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.rotation import (
    FloatArray,
    Quat,
    Vec3,
    euler_to_quat,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_euler,
)
from mav_ahrs.core.state import (
    ACCEL_BIAS,
    ATT,
    ERROR_STATE_SIZE,
    GYRO_BIAS,
    MAG_BIAS,
    POS,
    POS_D,
    VEL,
    VEL_D,
    FilterState,
    NominalState,
)
from mav_ahrs.core.strapdown import propagate_nominal
from mav_ahrs.core.wmm import geomagnetic_field


class _F:
    """HealthFlags as plain ints, for the hot path (IntFlag arithmetic is slow)."""

    ALIGNING = int(HealthFlags.ALIGNING)
    ATTITUDE_VALID = int(HealthFlags.ATTITUDE_VALID)
    HEADING_VALID = int(HealthFlags.HEADING_VALID)
    ALTITUDE_VALID = int(HealthFlags.ALTITUDE_VALID)
    HEADING_MAGNETIC = int(HealthFlags.HEADING_MAGNETIC)
    HEADING_GYRO_ONLY = int(HealthFlags.HEADING_GYRO_ONLY)
    MAG_DISTURBED = int(HealthFlags.MAG_DISTURBED)
    ACCEL_DYNAMIC = int(HealthFlags.ACCEL_DYNAMIC)
    MAG_BIAS_LEARNING = int(HealthFlags.MAG_BIAS_LEARNING)
    ALIGNED_IN_MOTION = int(HealthFlags.ALIGNED_IN_MOTION)
    SITE_UNKNOWN = int(HealthFlags.SITE_UNKNOWN)
    BAD_INPUT = int(HealthFlags.BAD_INPUT)
    TIME_JUMP = int(HealthFlags.TIME_JUMP)
    IMU_CLIPPING = int(HealthFlags.IMU_CLIPPING)
    NO_MAG = int(HealthFlags.NO_MAG)
    NO_BARO = int(HealthFlags.NO_BARO)
    COVARIANCE_RESET = int(HealthFlags.COVARIANCE_RESET)
    GNSS_AIDING = int(HealthFlags.GNSS_AIDING)


_NOT_A_DISTURBANCE = ("pitch too steep for heading", "disabled")
AID_NAMES = ("gravity", "mag_heading", "baro_height", "horizontal_constraint", "gnss", "drag")
RECENT_EVENT_S = 1.0
DISRUPT_RANGE_FRACTION = 0.8  # an IMU sample this near full scale invalidates the attitude until re-aided
GAP_RATE_MARGIN_RAD_S = 0.5  # over an IMU gap the vehicle may have turned this fast beyond its last rate
REBOOT_TILT_SIGMA_RAD = math.radians(10.0)  # attitude uncertainty added at an autopilot reboot
REBOOT_YAW_SIGMA_RAD = math.radians(30.0)
TIME_RESET_S = 1.0  # a step back in time larger than this is an autopilot reboot, not a glitch
MAG_ABSURD_GAUSS = 20.0
BARO_MIN_PA, BARO_MAX_PA = 1000.0, 120000.0
_COUNTER_NAMES = (
    "imu_accepted",
    "imu_rejected_nonfinite",
    "imu_rejected_range",
    "imu_rejected_time",
    "imu_time_jumps",
    "imu_time_resets",
    "imu_clipped",
    "mag_accepted",
    "mag_rejected_nonfinite",
    "mag_rejected_range",
    "mag_rejected_time",
    "mag_overwritten",
    "baro_accepted",
    "baro_rejected_nonfinite",
    "baro_rejected_range",
    "baro_rejected_time",
    "baro_overwritten",
    "gnss_accepted",
    "gnss_rejected_time",
    "gnss_overwritten",
    "filter_steps",
    "covariance_resets",
    "mag_hard_iron_suspect",
    "mag_learner_fits",
    "mag_learner_accepted",
    "mag_learner_handoffs",
    "mag_learner_yaw_resets",
    "mag_learner_fused",
)


@dataclass(frozen=True, slots=True)
class EstimatorOutput:
    """One solution. Angles in rad, quaternion (w, x, y, z) body FRD -> NED."""

    time_s: float
    quaternion_wxyz: Quat
    euler_rad: Vec3  # roll, pitch, yaw (true north if declination known, else magnetic)
    angular_rate_rad_s: Vec3  # bias-corrected body rate of the last IMU sample
    altitude_amsl_m: float
    altitude_relative_m: float  # relative to the power-on height
    climb_rate_m_s: float  # positive up
    velocity_ned_m_s: Vec3
    gyro_bias_rad_s: Vec3
    accel_bias_m_s2: Vec3
    mag_bias_gauss: Vec3
    sigma_roll_rad: float
    sigma_pitch_rad: float
    sigma_yaw_rad: float
    sigma_altitude_m: float
    sigma_climb_rate_m_s: float
    flags: HealthFlags
    aid_status: dict[str, AidStatus]

    @property
    def attitude_valid(self) -> bool:
        return bool(self.flags & HealthFlags.ATTITUDE_VALID)

    @property
    def heading_valid(self) -> bool:
        return bool(self.flags & HealthFlags.HEADING_VALID)

    @property
    def altitude_valid(self) -> bool:
        return bool(self.flags & HealthFlags.ALTITUDE_VALID)


@dataclass
class EstimatorState:
    """Everything mutable. ``Estimator.get_state`` / ``set_state`` copy it whole."""

    nominal: NominalState = field(default_factory=NominalState)
    filt: FilterState = field(default_factory=FilterState)
    aligned: bool = False
    aligner: Aligner = field(default_factory=Aligner)
    alignment: AlignmentResult | None = None
    imu_time_s: float | None = None
    prev_dtheta: Vec3 = (0.0, 0.0, 0.0)
    prev_dvel: Vec3 = (0.0, 0.0, 0.0)
    last_rate_rad_s: Vec3 = (0.0, 0.0, 0.0)
    # Accumulated over the current filter interval.
    interval_s: float = 0.0
    interval_accel_sum: Vec3 = (0.0, 0.0, 0.0)
    interval_fned_sum: Vec3 = (0.0, 0.0, 0.0)
    interval_n: int = 0
    interval_yaw_rate_sum: float = 0.0
    interval_rate_sq_sum: float = 0.0
    pending_mag: tuple[float, Vec3] | None = None
    pending_baro: tuple[float, float] | None = None
    pending_gnss: tuple[float, gnss.GnssFix] | None = None
    last_gnss_s: float | None = None
    gnss_position_reset: bool = False
    accel_ned_m_s2: Vec3 = (0.0, 0.0, 0.0)  # mean over the last filter interval, gravity removed
    # Horizontal acceleration that the aided (post-update) velocity shows, low-passed (m/s^2).
    motion_accel_m_s2: float = 0.0
    last_aided_velocity: tuple[float, Vec3] | None = None
    last_mag_s: float | None = None
    last_mag_fused_input_s: float | None = None
    last_constraint_s: float = -math.inf
    sigma_cache: tuple[float, float, float] | None = None
    sigma_cache_step: int = -1
    last_baro_s: float | None = None
    earth: earth_model.LocalEarth | None = None
    origin_lat_rad: float = 0.0
    origin_lon_rad: float = 0.0
    power_on_height_m: float = 0.0
    declination_rad: float = 0.0
    declination_known: bool = False
    # A site learned after start (set_site): latitude, longitude (deg), altitude (m), decimal year.
    learned_site: tuple[float, float, float, float] | None = None
    gravity: gravity.GravityControl | None = None
    mag: mag_heading.MagHeadingControl | None = None
    baro: baro_height.BaroHeightControl | None = None
    gnss: gnss.GnssControl | None = None
    drag: drag.DragControl | None = None
    mag_learner: mag_fit.MagLearner | None = None
    # The WMM's field strength (gauss) and inclination (rad) at the site, the learner's priors.
    wmm_field: tuple[float, float] | None = None
    hard_iron_suspect_checked: bool = False
    status: dict[str, AidStatus] = field(default_factory=lambda: {n: AidStatus(n) for n in AID_NAMES})
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(_COUNTER_NAMES, 0))
    last_bad_input_s: float = -math.inf
    last_time_jump_s: float = -math.inf
    last_clip_s: float = -math.inf
    covariance_reset_s: float = -math.inf
    disrupted_s: float = -math.inf  # last gap / reboot / near-full-scale IMU / covariance reset
    heading_sigma_ok_since_s: float | None = None
    tilt_confirm_s: float | None = None  # first tilt-aid fusion after the last disruption
    heading_confirm_s: float | None = None  # first agreeing compass fusion after it
    agreeing: dict[str, bool] = field(default_factory=dict)  # aid -> its last fusion agreed
    aligned_s: float = -math.inf
    aligned_with_mag_s: float = -math.inf


class Estimator:
    """Error-state Kalman AHRS. See the module docstring and README "Public API"."""

    def __init__(self, params: EstimatorParams | None = None, kernels: str = "numpy") -> None:
        """``kernels``: the update's backend, "numpy" (the reference) or "numba" (compiled now; the
        ``fast`` extra), see mav_ahrs.core.kernels."""
        self.params = params if params is not None else EstimatorParams()
        self._configured_params = self.params  # a learned site (in the state) goes on top of these
        self.coeffs = Coefficients.from_params(self.params)
        self._vehicle_model_detected = "other"
        self._armed: bool | None = None
        self._s = self._fresh_state()
        self._kernels = kernel_backends.backend(kernels)  # compiled now, not at the first filter step

    # ------------------------------------------------------------------ state handling
    def _fresh_state(self) -> EstimatorState:
        p = self.params
        s = EstimatorState()
        s.gravity = gravity.GravityControl(p)
        s.mag = mag_heading.MagHeadingControl(p)
        s.baro = baro_height.BaroHeightControl(p)
        s.gnss = gnss.GnssControl(p)
        s.drag = drag.DragControl(p)
        s.drag.detected = self._vehicle_model_detected
        s.drag.armed = self._armed
        s.mag_learner = mag_fit.MagLearner(
            mag_fit.MagFitConfig(
                soft_iron=p.enable_mag_learner_soft_iron,
                soft_iron_vertical=False,
                field_prior_sigma=p.mag_learner_field_prior_fraction,
                max_sigma_gauss=p.mag_learner_max_sigma_gauss,
                max_rms_gauss=p.mag_learner_max_rms_gauss,
                min_heading_sectors=p.mag_learner_min_heading_sectors,
            ),
            p.mag_learner_sample_interval_s,
            p.mag_learner_window_s,
            p.mag_learner_fit_interval_s,
        )
        s.nominal.latitude_rad = self.coeffs.latitude_rad
        s.nominal.longitude_rad = math.radians(p.longitude_deg) if p.longitude_deg is not None else 0.0
        s.nominal.height_m = p.altitude_m if p.altitude_m is not None else 0.0
        s.nominal.mag_bias_gauss = p.mag_bias_initial_gauss
        if p.declination_deg is not None:
            s.declination_rad, s.declination_known = math.radians(p.declination_deg), True
        field_model = None
        if p.latitude_deg is not None and p.longitude_deg is not None:
            field_model = geomagnetic_field(
                p.latitude_deg, p.longitude_deg, p.altitude_m or 0.0, p.decimal_year
            )
            if not s.declination_known:
                s.declination_rad, s.declination_known = math.radians(field_model.declination_deg), True
            s.wmm_field = (field_model.total_nt * 1e-5, math.radians(field_model.inclination_deg))
        norm = p.mag_field_gauss
        incl = math.radians(p.mag_inclination_deg) if p.mag_inclination_deg is not None else None
        if field_model is not None:
            norm = norm if norm is not None else field_model.total_nt * 1e-5
            incl = incl if incl is not None else math.radians(field_model.inclination_deg)
        s.mag.reference_norm_gauss = norm
        s.mag.reference_inclination_rad = incl
        return s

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
        self._vehicle_model_detected = drag.vehicle_model_from_mav_type(mav_type)
        assert self._s.drag is not None
        self._s.drag.detected = self._vehicle_model_detected

    def set_armed(self, armed: bool) -> None:
        """The autopilot's arming state: the drag aid needs thrust along body z."""
        if self._armed is not None and armed != self._armed and self._s.mag_learner is not None:
            # Motor current changes the compass offset (interference): a new window for the learner.
            self._s.mag_learner.clear()
        self._armed = armed
        assert self._s.drag is not None
        self._s.drag.armed = armed

    @property
    def vehicle_model(self) -> str:
        assert self._s.drag is not None
        return self._s.drag.vehicle_model

    def reset_mag_bias(self) -> None:
        """Forget the hard-iron estimate: the compass input has changed (a new calibration applied).

        The states learned the residual offset of the old input; with the new one they would be wrong
        until re-learned, which needs rotation. Zero, with the initial uncertainty and no correlations.
        """
        s = self._s
        s.nominal.mag_bias_gauss = (0.0, 0.0, 0.0)
        if s.mag_learner is not None:  # its samples and fit were of the old input
            s.mag_learner = mag_fit.MagLearner(
                s.mag_learner.config,
                s.mag_learner.sample_interval_s,
                s.mag_learner.capacity * s.mag_learner.sample_interval_s,
                s.mag_learner.fit_interval_s,
            )
        cov = s.filt.covariance
        cov[MAG_BIAS, :] = 0.0
        cov[:, MAG_BIAS] = 0.0
        _set_diag(cov, MAG_BIAS, [self.params.mag_bias_initial_sigma_gauss**2] * 3)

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
        s.declination_rad, s.declination_known = decl, True
        if s.aligned and turn != 0.0:
            self._turn_heading(turn)

    def _turn_heading(self, turn: float) -> None:
        """Turn the attitude about the down axis by ``turn`` (rad); roll and pitch do not move, the
        NED velocity and the NED blocks of P (position, velocity, attitude) turn with it."""
        s = self._s
        x = s.nominal
        x.quat_wxyz = quat_normalize(quat_multiply(quat_from_rotvec(0.0, 0.0, turn), x.quat_wxyz))
        c, sn = math.cos(turn), math.sin(turn)
        rz = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        v = rz @ np.asarray(x.velocity_ned_m_s)
        x.velocity_ned_m_s = (float(v[0]), float(v[1]), float(v[2]))
        t = np.eye(ERROR_STATE_SIZE)
        for block in (POS, VEL, ATT):
            t[block, block] = rz
        cov = t @ s.filt.covariance @ t.T
        s.filt.covariance = 0.5 * (cov + cov.T)
        s.sigma_cache = None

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
                        self._inflate_attitude(REBOOT_TILT_SIGMA_RAD, REBOOT_YAW_SIGMA_RAD)
                    s.last_mag_s = s.last_baro_s = None
                    s.pending_mag = s.pending_baro = None
                    return False
                return self._bad(c, "imu_rejected_time", t)
        c["imu_accepted"] += 1
        s.imu_time_s = t
        gyro = (gx, gy, gz)
        accel = (fx, fy, fz)
        if not s.aligned:
            result = s.aligner.add_imu(t, gyro, accel, p)
            if result is not None:
                self._initialise(t, result)
            return True
        assert prev is not None
        dt = t - prev
        if dt > p.imu_max_dt_s:
            c["imu_time_jumps"] += 1
            s.last_time_jump_s = s.disrupted_s = t
            # Not integrated: the attitude change over the gap is unknown. Grow P for the gap, and
            # the attitude by what the last rate (plus a margin) could have turned it meanwhile.
            self._propagate_covariance(min(dt, 5.0))
            lr = s.last_rate_rad_s
            turn = (math.sqrt(lr[0] * lr[0] + lr[1] * lr[1] + lr[2] * lr[2]) + GAP_RATE_MARGIN_RAD_S) * dt
            self._inflate_attitude(min(turn, math.pi), min(turn, math.pi))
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
        if s.imu_time_s is not None and s.imu_time_s - t > self.params.baro_timeout_s:
            # Older than the timeout: not a current height, and compared with the height of its
            # time it would move the climb rate by its age times its residual.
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

    def gnss_in_use(self) -> bool:
        s = self._s
        st = s.status["gnss"]
        t = s.imu_time_s
        return (
            st.time_last_fused_s is not None
            and t is not None
            and t - st.time_last_fused_s <= self.params.gnss_timeout_s
        )

    def _bad(self, counters: dict[str, int], name: str, t: object) -> bool:
        counters[name] += 1
        if isinstance(t, int | float) and math.isfinite(t):
            self._s.last_bad_input_s = float(t)
        elif self._s.imu_time_s is not None:
            self._s.last_bad_input_s = self._s.imu_time_s
        return False

    # ------------------------------------------------------------------ alignment
    def _initialise(self, t: float, a: AlignmentResult) -> None:
        s = self._s
        p = self.params
        x = s.nominal
        assert s.baro is not None
        yaw = 0.0
        if a.mean_baro_height_m is not None:
            x.height_m = a.mean_baro_height_m
            s.baro.started = True
        s.power_on_height_m = x.height_m
        s.origin_lat_rad, s.origin_lon_rad = x.latitude_rad, x.longitude_rad
        s.earth = earth_model.local_earth(x.latitude_rad, x.height_m, self.coeffs.earth_rate_enabled)
        q_level = euler_to_quat(a.roll_rad, a.pitch_rad, 0.0)
        if a.mean_mag is not None:
            corrected = _sub(a.mean_mag, x.mag_bias_gauss)
            yaw = mag_heading.tilt_compensated_heading(corrected, a.roll_rad, a.pitch_rad) + s.declination_rad
            assert s.mag is not None
            if s.mag.reference_norm_gauss is None or s.mag.reference_inclination_rad is None:
                norm, incl = mag_heading.field_norm_and_inclination(q_level, corrected)
                if s.mag.reference_norm_gauss is None:
                    s.mag.reference_norm_gauss = norm
                if s.mag.reference_inclination_rad is None:
                    s.mag.reference_inclination_rad = incl
        x.quat_wxyz = euler_to_quat(a.roll_rad, a.pitch_rad, yaw)
        if a.stationary:
            earth_body = quat_rotate(_conj(x.quat_wxyz), s.earth.earth_rate_ned)
            x.gyro_bias_rad_s = _sub(a.mean_gyro_rad_s, earth_body)
        x.velocity_ned_m_s = (0.0, 0.0, 0.0)

        cov = s.filt.covariance
        cov[:, :] = 0.0
        _set_diag(cov, POS, [1.0, 1.0, p.baro_noise_m**2 if s.baro.started else 100.0])
        _set_diag(cov, VEL, [0.1**2 if a.stationary else 5.0**2] * 3)
        _set_diag(cov, ATT, [math.radians(20.0) ** 2, math.radians(20.0) ** 2, math.pi**2])
        bg_sigma = (
            math.hypot(p.gyro_noise_rad_s_sqrt_hz / math.sqrt(max(a.window_s, 1e-3)), 1e-4)
            if a.stationary
            else p.gyro_bias_initial_sigma_rad_s
        )
        _set_diag(cov, GYRO_BIAS, [bg_sigma**2] * 3)
        _set_diag(cov, ACCEL_BIAS, [p.accel_bias_initial_sigma_m_s2**2] * 3)
        _set_diag(cov, MAG_BIAS, [p.mag_bias_initial_sigma_gauss**2] * 3)
        s.filt.time_s = t
        s.sigma_cache = None
        s.aligned = True
        s.alignment = a
        s.aligned_s = t
        if a.mean_mag is not None:
            s.aligned_with_mag_s = t
        # The levelling and the heading are measurements: fusing them (residual 0 by construction)
        # gives P the right tilt/accel-bias and heading/hard-iron correlations.
        obs = gravity.observe(
            x.quat_wxyz, x.accel_bias_m_s2, a.mean_accel_m_s2, s.earth.gravity_m_s2, 0.05**2
        )
        self._fuse_unconditionally(obs)
        if a.mean_mag is not None:
            obs = mag_heading.observe(
                x.quat_wxyz, a.mean_mag, x.mag_bias_gauss, s.declination_rad, p.mag_heading_noise_rad**2
            )
            self._fuse_unconditionally(obs)

    def _fuse_unconditionally(self, obs: Observation) -> None:
        s, _, _ = gate(obs, self._s.filt.covariance, 1.0, kernels=self._kernels)
        dx = joseph_update(self._s.filt.covariance, obs, s, kernels=self._kernels)
        self._inject(dx)

    # ------------------------------------------------------------------ propagation
    def _propagate_nominal(self, gyro: Vec3, accel: Vec3, dt: float) -> None:
        s = self._s
        x = s.nominal
        bg, ba = x.gyro_bias_rad_s, x.accel_bias_m_s2
        rate = (gyro[0] - bg[0], gyro[1] - bg[1], gyro[2] - bg[2])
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
        # Yaw rate in NED for the hard-iron observability test.
        w, qx, qy, qz = x.quat_wxyz
        s.interval_yaw_rate_sum += (
            2.0 * (qx * qz - w * qy) * rate[0]
            + 2.0 * (qy * qz + w * qx) * rate[1]
            + (1.0 - 2.0 * (qx * qx + qy * qy)) * rate[2]
        ) * dt

    def _propagate_covariance(self, dt: float, f_ned: Vec3 | None = None, mean_rate_sq: float = 0.0) -> None:
        s = self._s
        assert s.earth is not None
        if f_ned is None:
            f_ned = (0.0, 0.0, -s.earth.gravity_m_s2)
        f = error_dynamics(s.nominal, s.earth, f_ned, self.coeffs)
        phi = transition_matrix(f, dt, self.coeffs)
        cov = phi @ s.filt.covariance @ phi.T
        cov[np.diag_indices(ERROR_STATE_SIZE)] += process_noise_diagonal(self.params, dt, mean_rate_sq)
        s.filt.covariance = 0.5 * (cov + cov.T)

    def _filter_step(self) -> None:
        s = self._s
        p = self.params
        x = s.nominal
        t = s.imu_time_s
        assert t is not None and s.gravity is not None and s.mag is not None and s.baro is not None
        dt = s.interval_s
        n = s.interval_n
        fs = s.interval_fned_sum
        f_ned_mean = (fs[0] / dt, fs[1] / dt, fs[2] / dt)
        self._propagate_covariance(dt, f_ned_mean, s.interval_rate_sq_sum / dt)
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
        s.counters["filter_steps"] += 1
        s.filt.time_s = t
        s.earth = earth_model.local_earth(x.latitude_rad, x.height_m, self.coeffs.earth_rate_enabled)

        if s.pending_gnss is not None:
            self._fuse_gnss(t)
        gnss_in_use = self.gnss_in_use()
        assert s.drag is not None
        drag_on = p.enable_drag_aid and not s.drag.precheck(gnss_in_use, x.velocity_ned_m_s)
        velocity_aided = gnss_in_use or drag_on
        if drag_on:
            self._fuse_drag(t, mean_accel)
        else:  # not a stale "fused" in the health record while another aid carries the velocity
            s.status["drag"].active = s.status["drag"].fused = False

        # Gravity / level.
        status = s.status["gravity"]
        status.active = p.enable_gravity_aid
        corrected = _sub(mean_accel, x.accel_bias_m_s2)
        reason = s.gravity.precheck(corrected, s.earth.gravity_m_s2) if p.enable_gravity_aid else "disabled"
        if reason:
            reject(status, reason)
        else:
            noise = correlated_noise_variance(p.gravity_noise_m_s2, p.gravity_error_correlation_s, dt)
            gate_var = s.gravity.noise_var
            if velocity_aided:
                # What the aided velocity says the vehicle accelerates by is not gravity.
                extra = (p.gravity_motion_inflation * s.motion_accel_m_s2) ** 2
                noise += extra * (noise / gate_var)
                gate_var += extra
            obs = gravity.observe(
                x.quat_wxyz, x.accel_bias_m_s2, mean_accel, s.earth.gravity_m_s2, noise, gate_var
            )
            self._gate_and_fuse(status, obs, s.gravity.gate, t, _MASK_NO_MAG_BIAS)

        # Magnetic heading, at the magnetometer's own rate.
        if s.pending_mag is not None:
            t_mag, m = s.pending_mag
            s.pending_mag = None
            mag_interval = t_mag - s.last_mag_fused_input_s if s.last_mag_fused_input_s is not None else 0.0
            s.last_mag_fused_input_s = t_mag
            status = s.status["mag_heading"]
            status.active = p.enable_mag_aid
            # P as fused so far in this step, not cached: the cache is keyed on the step, and the
            # fusions below change P again (a cached value would be the output's stale sigma).
            sig_roll, sig_pitch, _ = self._attitude_sigmas()
            tilt_trusted = max(sig_roll, sig_pitch) < p.attitude_valid_sigma_rad
            learner = s.mag_learner if p.enable_mag_learner else None
            if learner is not None and tilt_trusted and learner.due(t):
                self._run_mag_learner(t, m)
            soft = learner.soft_iron if learner is not None and learner.accepted else None
            suspect = (
                soft is None and learner is not None and s.wmm_field is not None and self._hard_iron_suspect()
            )
            corrected_m = _sub(m, x.mag_bias_gauss)
            if soft is not None:
                cm = soft @ np.asarray(corrected_m)
                corrected_m = (float(cm[0]), float(cm[1]), float(cm[2]))
            _, pitch, _ = quat_to_euler(x.quat_wxyz)
            reason = (
                s.mag.precheck(x.quat_wxyz, corrected_m, pitch, t_mag, tilt_trusted)
                if p.enable_mag_aid
                else "disabled"
            )
            if suspect and not reason:
                reason = "hard iron unknown (field strength off the WMM)"
            # The learner takes the samples the compass check passes (a disturbance is not the
            # installation's iron); before its first fit every sample, and its residual test guards.
            if learner is not None and tilt_trusted and (not learner.accepted or reason in ("", "disabled")):
                _, _, yaw_now = quat_to_euler(x.quat_wxyz)
                learner.add(t_mag, m, quat_rotate(_conj(x.quat_wxyz), (0.0, 0.0, 1.0)), yaw_now)
            if reason:
                reject(status, reason)
            else:
                noise = correlated_noise_variance(
                    p.mag_heading_noise_rad, p.mag_error_correlation_s, mag_interval
                )
                fit_noise = learner.heading_noise_var if learner is not None and soft is not None else 0.0
                # The learned correction leaves the fit's residual unexplained: part of the noise.
                noise += correlated_noise_variance(
                    math.sqrt(fit_noise), p.mag_error_correlation_s, mag_interval
                ) if fit_noise > 0.0 else 0.0
                lag_s = s.mag.delay.lag_s
                obs = mag_heading.observe(
                    x.quat_wxyz,
                    m,
                    x.mag_bias_gauss,
                    s.declination_rad,
                    noise,
                    s.mag.noise_var,
                    yaw_rate_rad_s=yaw_rate,
                    age_s=max(0.0, t - t_mag) + lag_s,
                    soft_iron=soft,
                )
                if gnss_in_use:  # else tilt errors in turns would pass for compass lag
                    s.mag.learn_delay(t, float(obs.residual[0]), yaw_rate, lag_s)
                # Unobservable hard iron stays a Schmidt "consider" state: no gain, but its
                # correlation with heading is kept, so its uncertainty stays in the heading sigma.
                mask = None if s.mag.bias_observable else _MASK_NO_MAG_BIAS
                if self._gate_and_fuse(status, obs, s.mag.gate, t, mask):
                    s.mag.confirm()

        # Barometric height, at the baro's own rate.
        if s.pending_baro is not None:
            t_baro, height = s.pending_baro
            s.pending_baro = None
            status = s.status["baro_height"]
            action = s.baro.action()
            status.active = action != "disabled"
            if action == "disabled":
                reject(status, "disabled")
            elif action == "start":
                # First baro after an unaided start: take its height rather than fuse a huge step.
                x.height_m = height
                s.power_on_height_m = height
                cov = s.filt.covariance
                cov[POS_D, :] = 0.0
                cov[:, POS_D] = 0.0
                cov[POS_D, POS_D] = s.baro.noise_var
                s.baro.started = True
                accept(status, t)
            else:
                # The sample waited for this filter step: compare it with the height of its time.
                age_s = max(0.0, t - t_baro) + s.baro.delay_s
                obs = baro_height.observe(x.height_m, height, s.baro.noise_var, x.velocity_ned_m_s[2], age_s)
                self._gate_and_fuse(status, obs, s.baro.gate, t, _MASK_NO_MAG_BIAS)

        if (
            p.enable_horizontal_constraint
            and not gnss_in_use
            and t - s.last_constraint_s >= 1.0 / p.horizontal_constraint_rate_hz - 1e-6
        ):
            s.last_constraint_s = t
            self._horizontal_constraint(t, drag_on)
        self._track_motion(t, velocity_aided)
        self._check_covariance(t)

    def _hard_iron_suspect(self) -> bool:
        """Before any accepted fit: a field reference that the data have moved far off the WMM's
        strength (mag_hard_iron_suspect_fraction) means an uncompensated hard iron of at least the
        difference (a passing disturbance does not move the reference). The hard-iron sigma grows
        to that difference and the yaw sigma to the heading error it can cause, and the heading is
        not fused until the learner has a fit."""
        s = self._s
        assert s.wmm_field is not None and s.mag is not None
        wmm_norm, wmm_incl = s.wmm_field
        ref = s.mag.reference_norm_gauss
        if ref is None:
            return False
        off = abs(ref - wmm_norm)
        if off <= self.params.mag_hard_iron_suspect_fraction * wmm_norm:
            return False
        if not s.hard_iron_suspect_checked:
            s.hard_iron_suspect_checked = True
            s.counters["mag_hard_iron_suspect"] += 1
            cov = s.filt.covariance
            for i in range(MAG_BIAS.start, MAG_BIAS.stop):
                cov[i, :] = 0.0
                cov[:, i] = 0.0
                cov[i, i] = off * off
            horizontal = wmm_norm * math.cos(wmm_incl)
            turn = math.asin(min(1.0, off / max(horizontal, 1e-6)))
            a = ATT.start + 2
            cov[a, a] = max(cov[a, a], turn * turn)
            s.sigma_cache = None
        return True

    def _run_mag_learner(self, t: float, m: Vec3) -> None:
        """Fit the learner's window and give an accepted fit to the filter (mav_ahrs.core.mag_learner).

        * The filter's hard iron agrees with the fit (Mahalanobis distance^2 <= 25 over both
          covariances) and the fit knows it better (half the variance or less): the fit is fused
          as a measurement of the MAG_BIAS states (independent of the heading, so with its own
          covariance), which keeps their correlations with the yaw.
        * It disagrees, or the soft iron changed: the filter's hard iron was wrong (never learned, or
          learned through a wrong heading). The fit replaces it with its covariance and no
          correlations, and a yaw more than 3 sigma off the heading the compass now gives is reset
          to it (as EKF3's yaw reset does; the velocity turns with it, so that the vehicle-model aids
          do not pull the old yaw back). The field reference becomes the fit's strength and dip.
        """
        s = self._s
        x = s.nominal
        learner = s.mag_learner
        assert learner is not None and s.mag is not None
        prior_f, prior_incl = s.wmm_field if s.wmm_field is not None else (None, None)
        had_fit = learner.accepted > 0
        old_b = np.asarray(x.mag_bias_gauss)
        f = learner.run(t, prior_f, prior_incl, old_b if had_fit else None)
        s.counters["mag_learner_fits"] += 1
        if not f.accepted:
            return
        s.counters["mag_learner_accepted"] += 1
        cov = s.filt.covariance
        new_b = f.hard_iron_gauss
        new_soft = f.significant_soft_iron(learner.soft_iron)
        cov_b = f.hard_iron_cov + np.eye(3) * 1e-8
        diff = new_b - old_b
        held = cov[MAG_BIAS, MAG_BIAS]
        try:
            d2 = float(diff @ np.linalg.solve(held + cov_b, diff))
        except np.linalg.LinAlgError:
            d2 = math.inf
        soft_change = float(np.max(np.abs(new_soft - learner.soft_iron)))
        horizontal = math.sqrt(max(f.field_gauss**2 - f.vertical_gauss**2, 1e-6))
        excess = max(0.0, f.rms_gauss**2 - learner.config.noise_gauss**2)
        if d2 <= 25.0 and soft_change <= 0.02:
            if float(np.trace(held)) <= 2.0 * float(np.trace(cov_b)):
                return  # the filter knows it as well already
            # Decorrelated: R must be diagonal (cov_b = V diag(w) V^T, measure V^T b).
            w, vecs = np.linalg.eigh(cov_b)
            h = np.zeros((3, ERROR_STATE_SIZE))
            h[:, MAG_BIAS] = vecs.T
            obs = Observation(residual=vecs.T @ diff, jacobian=h, noise_variance=np.maximum(w, 1e-10))
            sm, _, _ = gate(obs, cov, 1.0, kernels=self._kernels)
            self._inject(joseph_update(cov, obs, sm, kernels=self._kernels))
            learner.heading_noise_var = excess / horizontal**2
            s.sigma_cache = None
            s.counters["mag_learner_fused"] += 1
            return
        x.mag_bias_gauss = (float(new_b[0]), float(new_b[1]), float(new_b[2]))
        learner.soft_iron = new_soft
        learner.heading_noise_var = excess / horizontal**2
        cov[MAG_BIAS, :] = 0.0
        cov[:, MAG_BIAS] = 0.0
        cov[MAG_BIAS, MAG_BIAS] = cov_b
        roll, pitch, yaw = quat_to_euler(x.quat_wxyz)
        heading = mag_heading.tilt_compensated_heading(
            tuple(new_soft @ (np.asarray(m) - new_b)), roll, pitch
        ) + s.declination_rad
        turn = math.remainder(heading - yaw, 2.0 * math.pi)
        sig_b = math.sqrt(max(float(cov_b[0, 0]), float(cov_b[1, 1])))
        heading_var = (sig_b / horizontal) ** 2 + self.params.mag_heading_noise_rad**2
        a = ATT.start + 2
        if turn * turn > 9.0 * (float(cov[a, a]) + heading_var):
            self._turn_heading(turn)
            cov = s.filt.covariance
            cov[a, :] = 0.0
            cov[:, a] = 0.0
            cov[a, a] = heading_var
            s.counters["mag_learner_yaw_resets"] += 1
        s.sigma_cache = None
        # The reference: the field as the new correction gives it (the fit's F is of its own scale).
        ref_norm, ref_incl = mag_heading.field_norm_and_inclination(
            x.quat_wxyz, tuple(new_soft @ (np.asarray(m) - new_b))
        )
        s.mag.set_reference(ref_norm, ref_incl)
        s.mag.reference_confirmed = True
        learner.handoffs += 1
        s.counters["mag_learner_handoffs"] += 1

    def _fuse_drag(self, t: float, mean_accel: Vec3) -> None:
        s = self._s
        x = s.nominal
        assert s.drag is not None
        status = s.status["drag"]
        status.active = True
        obs = drag.observe(
            x.quat_wxyz,
            x.velocity_ned_m_s,
            x.accel_bias_m_s2,
            mean_accel,
            s.drag.linear_per_s,
            s.drag.quadratic_per_m,
            s.drag.noise_var,
            s.drag.offset_m_s2,
        )
        if self._gate_and_fuse(status, obs, s.drag.gate, t, _MASK_NO_MAG_BIAS):  # no outlier in the mean
            s.drag.learn_offset(t, (float(obs.residual[0]), float(obs.residual[1])))

    def _track_motion(self, t: float, velocity_aided: bool, tau_s: float = 1.0) -> None:
        """Low-passed horizontal acceleration of the aided velocity (see gravity_motion_inflation)."""
        s = self._s
        v = s.nominal.velocity_ned_m_s
        last = s.last_aided_velocity
        s.last_aided_velocity = (t, v) if velocity_aided else None
        if last is None or t <= last[0]:
            s.motion_accel_m_s2 = 0.0
            return
        dt = t - last[0]
        a = math.hypot(v[0] - last[1][0], v[1] - last[1][1]) / dt
        s.motion_accel_m_s2 += min(1.0, dt / tau_s) * (a - s.motion_accel_m_s2)

    def _horizontal_offset(self, latitude_rad: float, longitude_rad: float) -> tuple[float, float]:
        """Nominal horizontal position north/east of a point, in metres (small-offset, local radii)."""
        s = self._s
        x = s.nominal
        assert s.earth is not None
        north = (x.latitude_rad - latitude_rad) * (s.earth.meridian_radius_m + x.height_m)
        east = math.remainder(x.longitude_rad - longitude_rad, 2.0 * math.pi) * (
            (s.earth.transverse_radius_m + x.height_m) * s.earth.cos_latitude
        )
        return north, east

    def _fuse_gnss(self, t: float) -> None:
        s = self._s
        p = self.params
        x = s.nominal
        assert s.pending_gnss is not None and s.gnss is not None
        t_fix, fix = s.pending_gnss
        s.pending_gnss = None
        status = s.status["gnss"]
        status.active = p.enable_gnss_aid
        reason = s.gnss.precheck(fix) if p.enable_gnss_aid else "disabled"
        if reason:
            reject(status, reason)
            return
        lat, lon = math.radians(fix.latitude_deg), math.radians(fix.longitude_deg)
        if not self.gnss_in_use():
            # (Re)start: take the fix's horizontal position rather than fuse a jump of kilometres.
            x.latitude_rad, x.longitude_rad = lat, lon
            cov = s.filt.covariance
            for i in (POS.start, POS.start + 1):
                cov[i, :] = 0.0
                cov[:, i] = 0.0
                cov[i, i] = s.gnss.position_var(fix)
        north, east = self._horizontal_offset(lat, lon)
        age_s = max(0.0, t - t_fix)  # the fix waited for this filter step
        if self.gnss_in_use():
            s.gnss.learn_delay(t, fix, x.velocity_ned_m_s, s.accel_ned_m_s2, age_s)
        obs = gnss.observe(
            fix,
            north,
            east,
            x.velocity_ned_m_s,
            s.accel_ned_m_s2,
            s.gnss.delay_s + age_s,
            s.gnss.velocity_var(fix),
            s.gnss.position_var(fix),
            fuse_position=True,
        )
        sm, _, ratio = gate(obs, s.filt.covariance, s.gnss.gate_sigma, kernels=self._kernels)
        record(status, obs, sm, ratio)
        if ratio > 1.0 and self.gnss_in_use():
            reject(status, "innovation gate")
            return
        self._inject(joseph_update(s.filt.covariance, obs, sm, _MASK_NO_MAG_BIAS, kernels=self._kernels))
        accept(status, t)

    def _horizontal_constraint(self, t: float, drag_on: bool = False) -> None:
        """Bounds P; corrects only position and velocity."""
        s = self._s
        p = self.params
        x = s.nominal
        assert s.earth is not None
        status = s.status["horizontal_constraint"]
        status.active = True
        earth = s.earth
        offset_n = (x.latitude_rad - s.origin_lat_rad) * (earth.meridian_radius_m + x.height_m)
        offset_e = (
            (x.longitude_rad - s.origin_lon_rad)
            * (earth.transverse_radius_m + x.height_m)
            * earth.cos_latitude
        )
        obs = horizontal_constraint.observe(
            x.velocity_ned_m_s[0],
            x.velocity_ned_m_s[1],
            offset_n,
            offset_e,
            # With the drag aid the velocity is the air velocity, observed: only P is bounded.
            (100.0 * p.horizontal_velocity_sigma_m_s) ** 2 if drag_on else p.horizontal_velocity_sigma_m_s**2,
            p.horizontal_position_sigma_m**2,
        )
        sm, _, ratio = gate(obs, s.filt.covariance, 1.0, kernels=self._kernels)
        record(status, obs, sm, ratio)
        self._inject(joseph_update(s.filt.covariance, obs, sm, _MASK_HORIZONTAL, kernels=self._kernels))
        accept(status, t)

    def _gate_and_fuse(
        self,
        status: AidStatus,
        obs: Observation,
        gate_rec: GateRecovery,
        t: float,
        mask: FloatArray | None = None,
    ) -> bool:
        sm, _, ratio = gate(obs, self._s.filt.covariance, gate_rec.gate_for(t), kernels=self._kernels)
        record(status, obs, sm, ratio)
        passed = ratio <= 1.0
        gate_rec.after_gate(passed, t)
        if not passed:
            reject(status, "innovation gate")
            return False
        # Agreement with the solution, judged against the measurement's own noise (with its motion
        # inflation), not against P: after a disruption P is wide and passes anything.
        noise = obs.gate_noise_variance if obs.gate_noise_variance is not None else obs.noise_variance
        limit = _AGREE_SIGMA.get(status.name, 3.0) * np.sqrt(noise)
        self._s.agreeing[status.name] = bool(np.all(np.abs(obs.residual) < limit))
        self._inject(joseph_update(self._s.filt.covariance, obs, sm, mask, kernels=self._kernels))
        accept(status, t)
        return True

    def _inject(self, dx: FloatArray) -> None:
        """x_nominal <- x_nominal (+) dx, then reset the error state (and rotate P for the attitude reset)."""
        s = self._s
        x = s.nominal
        assert s.earth is not None
        rm_h = s.earth.meridian_radius_m + x.height_m
        rn_h = s.earth.transverse_radius_m + x.height_m
        dn, de, dd = float(dx[POS.start]), float(dx[POS.start + 1]), float(dx[POS.start + 2])
        x.latitude_rad += dn / rm_h
        x.longitude_rad += de / (rn_h * s.earth.cos_latitude)
        x.height_m -= dd
        v = x.velocity_ned_m_s
        x.velocity_ned_m_s = (
            v[0] + float(dx[VEL.start]),
            v[1] + float(dx[VEL.start + 1]),
            v[2] + float(dx[VEL_D]),
        )
        phi = (float(dx[ATT.start]), float(dx[ATT.start + 1]), float(dx[ATT.start + 2]))
        x.quat_wxyz = quat_normalize(quat_multiply(quat_from_rotvec(*phi), x.quat_wxyz))
        x.gyro_bias_rad_s = _add(x.gyro_bias_rad_s, dx[GYRO_BIAS])
        x.accel_bias_m_s2 = _add(x.accel_bias_m_s2, dx[ACCEL_BIAS])
        x.mag_bias_gauss = _add(x.mag_bias_gauss, dx[MAG_BIAS])
        # Reset Jacobian for a left (NED) attitude error: G_att = I + [phi/2 x] (Sola 2017, sec. 7.2 adapted).
        if abs(phi[0]) + abs(phi[1]) + abs(phi[2]) > 1e-9:
            self._kernels.reset_attitude(s.filt.covariance, ATT.start, *phi)

    def _inflate_attitude(self, tilt_sigma_rad: float, yaw_sigma_rad: float) -> None:
        """Add independent attitude uncertainty (a gap, a reboot): honest sigma until the aids return."""
        cov = self._s.filt.covariance
        a = ATT.start
        cov[a, a] += tilt_sigma_rad**2
        cov[a + 1, a + 1] += tilt_sigma_rad**2
        cov[a + 2, a + 2] += yaw_sigma_rad**2
        self._s.sigma_cache = None

    def _check_covariance(self, t: float) -> None:
        """Keep P symmetric positive definite; rebuild the diagonal if it is not (flagged)."""
        cov = self._s.filt.covariance
        diag = np.diag(cov)
        # One reduction each: a NaN or inf anywhere makes the sum non-finite.
        if math.isfinite(float(cov.sum())) and float(diag.min()) > 0.0:
            return
        self._s.counters["covariance_resets"] += 1
        self._s.covariance_reset_s = self._s.disrupted_s = t
        safe = np.where(np.isfinite(diag) & (diag > 0.0), diag, 1.0)
        self._s.filt.covariance = np.diag(safe)

    # ------------------------------------------------------------------ outputs
    def flags(self) -> HealthFlags:
        return self._flags(self._sigmas())

    def _flags(self, sigmas: tuple[float, float, float]) -> HealthFlags:
        s = self._s
        p = self.params
        f = 0  # plain int: IntFlag arithmetic is slow on the per-sample path
        t = s.imu_time_s if s.imu_time_s is not None else 0.0
        if not p.site_known:
            f |= _F.SITE_UNKNOWN
        if not s.declination_known:
            f |= _F.HEADING_MAGNETIC
        if t - s.last_bad_input_s < RECENT_EVENT_S:
            f |= _F.BAD_INPUT
        if t - s.last_time_jump_s < RECENT_EVENT_S:
            f |= _F.TIME_JUMP
        if t - s.last_clip_s < RECENT_EVENT_S:
            f |= _F.IMU_CLIPPING
        if t - s.covariance_reset_s < RECENT_EVENT_S:
            f |= _F.COVARIANCE_RESET
        mag_status = s.status["mag_heading"]
        if s.last_mag_s is None or t - s.last_mag_s > 2.0:
            f |= _F.NO_MAG
        assert s.baro is not None
        if not s.baro.within_timeout(t, s.last_baro_s):
            f |= _F.NO_BARO
        if not s.aligned:
            return HealthFlags(f | _F.ALIGNING)
        if s.alignment is not None and not s.alignment.stationary:
            f |= _F.ALIGNED_IN_MOTION
        sig_roll, sig_pitch, sig_yaw = sigmas
        # Valid = honest sigma small enough AND an aid has confirmed the solution since the last
        # disruption (gap, reboot, near-full-scale IMU, covariance reset): sigma alone can be small
        # while the state is wrong.
        since = s.disrupted_s
        tilt_aid_s = max(
            _or_neg_inf(s.status["gravity"].time_last_fused_s),
            _or_neg_inf(s.status["gnss"].time_last_fused_s),
            s.aligned_s,  # the alignment's levelling is a gravity measurement too
        )
        # After a disruption one fusion is not enough: a widened P lets a wrong tilt's first
        # innovations through, and a linearised update shrinks P faster than a large error. The
        # aid must have agreed (small innovations, no gate trips) for the confirmation time.
        s.tilt_confirm_s = _agreeing_since(
            s.tilt_confirm_s, tilt_aid_s, since, s.status["gravity"], s.agreeing.get("gravity", True)
        )
        confirmed = s.aligned_s > since or (
            s.tilt_confirm_s is not None and t - s.tilt_confirm_s >= p.attitude_valid_confirm_s
        )
        if max(sig_roll, sig_pitch) < p.attitude_valid_sigma_rad and tilt_aid_s > since and confirmed:
            f |= _F.ATTITUDE_VALID
        mag_fused_s = max(_or_neg_inf(mag_status.time_last_fused_s), s.aligned_with_mag_s)
        if sig_yaw < p.heading_valid_sigma_rad:
            if s.heading_sigma_ok_since_s is None:
                s.heading_sigma_ok_since_s = t
        else:
            s.heading_sigma_ok_since_s = None
        # (a compass's gate trips are common near motors: only its fused disagreements count)
        s.heading_confirm_s = _agreeing_since(
            s.heading_confirm_s, mag_fused_s, since, mag_status, s.agreeing.get("mag_heading", True), False
        )
        heading_confirmed = s.aligned_with_mag_s > since or (
            s.heading_confirm_s is not None and t - s.heading_confirm_s >= p.heading_valid_confirm_s
        )
        if (
            s.heading_sigma_ok_since_s is not None
            and t - s.heading_sigma_ok_since_s >= p.heading_valid_confirm_s
            and mag_fused_s > since
            and heading_confirmed
            and t - mag_fused_s <= p.heading_gyro_only_max_s
        ):
            f |= _F.HEADING_VALID
        if mag_status.time_last_fused_s is None or t - mag_status.time_last_fused_s > 5.0:
            f |= _F.HEADING_GYRO_ONLY
        if mag_status.rejected and mag_status.reject_reason not in _NOT_A_DISTURBANCE:
            f |= _F.MAG_DISTURBED
        gravity_status = s.status["gravity"]
        if gravity_status.rejected and gravity_status.reject_reason != "disabled":
            f |= _F.ACCEL_DYNAMIC
        if s.mag is not None and s.mag.bias_observable and mag_status.fused:
            f |= _F.MAG_BIAS_LEARNING
        if self.gnss_in_use():
            f |= _F.GNSS_AIDING
        baro_status = s.status["baro_height"]
        if s.baro.within_timeout(t, baro_status.time_last_fused_s):
            f |= _F.ALTITUDE_VALID
        return HealthFlags(f)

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
        cov = self._s.filt.covariance[ATT, ATT]
        _, pitch, yaw = quat_to_euler(self._s.nominal.quat_wxyz)
        cy, sy = math.cos(yaw), math.sin(yaw)
        fwd = np.array([cy, sy, 0.0])
        right = np.array([-sy, cy, 0.0])
        tp = math.tan(max(-1.4, min(1.4, pitch)))
        yaw_row = np.array([tp * cy, tp * sy, 1.0])
        return (
            math.sqrt(max(float(fwd @ cov @ fwd), 0.0)),
            math.sqrt(max(float(right @ cov @ right), 0.0)),
            math.sqrt(max(float(yaw_row @ cov @ yaw_row), 0.0)),
        )

    def output(self, with_aid_status: bool = True) -> EstimatorOutput:
        """The current solution. ``with_aid_status=False`` skips copying the per-aid records (faster)."""
        s = self._s
        x = s.nominal
        cov = s.filt.covariance
        sig_roll, sig_pitch, sig_yaw = self._sigmas()
        return EstimatorOutput(
            time_s=s.imu_time_s if s.imu_time_s is not None else 0.0,
            quaternion_wxyz=x.quat_wxyz,
            euler_rad=quat_to_euler(x.quat_wxyz),
            angular_rate_rad_s=s.last_rate_rad_s,
            altitude_amsl_m=x.height_m,
            altitude_relative_m=x.height_m - s.power_on_height_m,
            climb_rate_m_s=-x.velocity_ned_m_s[2],
            velocity_ned_m_s=x.velocity_ned_m_s,
            gyro_bias_rad_s=x.gyro_bias_rad_s,
            accel_bias_m_s2=x.accel_bias_m_s2,
            mag_bias_gauss=x.mag_bias_gauss,
            sigma_roll_rad=sig_roll,
            sigma_pitch_rad=sig_pitch,
            sigma_yaw_rad=sig_yaw,
            sigma_altitude_m=math.sqrt(max(float(cov[POS_D, POS_D]), 0.0)) if s.aligned else math.inf,
            sigma_climb_rate_m_s=math.sqrt(max(float(cov[VEL_D, VEL_D]), 0.0)) if s.aligned else math.inf,
            flags=self._flags((sig_roll, sig_pitch, sig_yaw)),
            aid_status=self._aid_status_copy() if with_aid_status else {},
        )

    def _aid_status_copy(self) -> dict[str, AidStatus]:
        return {k: v.snapshot() for k, v in self._s.status.items()}


# A fused residual within this many sigmas of the measurement noise agrees with the solution: at
# rest 1.5 m/s^2 (about 9 deg of tilt); 15 deg of heading (a real compass's innovations reach 10).
_AGREE_SIGMA = {"gravity": 2.5, "mag_heading": 5.0}


def _agreeing_since(
    start_s: float | None,
    fused_s: float,
    since_s: float,
    status: AidStatus,
    agreed: bool,
    gate_trips_count: bool = True,
) -> float | None:
    """Since when an aid has agreed with the solution after the disruption at ``since_s`` (None:
    not fused since, or its last fusion disagreed or its gate tripped)."""
    gated = gate_trips_count and status.rejected and status.reject_reason == "innovation gate"
    big = status.fused and not agreed
    if fused_s <= since_s or gated or big:
        return None
    return fused_s if start_s is None else start_s


def _mask(keep: list[slice]) -> FloatArray:
    m = np.zeros(ERROR_STATE_SIZE)
    for sl in keep:
        m[sl] = 1.0
    return m


# Hard iron learns only from the magnetometer, and only while observable; other aids would
# otherwise move it through its correlation with heading.
_MASK_NO_MAG_BIAS = _mask([slice(0, MAG_BIAS.start)])
_MASK_HORIZONTAL = _mask([horizontal_constraint.CORRECTABLE])


def _or_neg_inf(t: float | None) -> float:
    return -math.inf if t is None else t


def _repeats_or_steps_back(last_s: float | None, t: float) -> bool:
    """A repeated or slightly earlier stamp is rejected; a big step back is a reboot and is taken."""
    return last_s is not None and last_s - TIME_RESET_S <= t <= last_s


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _add(a: Vec3, d: FloatArray) -> Vec3:
    return (a[0] + float(d[0]), a[1] + float(d[1]), a[2] + float(d[2]))


def _conj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def _set_diag(cov: FloatArray, block: slice, values: list[float]) -> None:
    for i, v in enumerate(values):
        cov[block.start + i, block.start + i] = v
