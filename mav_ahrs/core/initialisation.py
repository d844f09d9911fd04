"""A fresh estimator state from the parameters, and the initialisation at the end of the alignment:
the levelled attitude, the compass heading, the gyro bias at rest, and the initial covariance."""

from __future__ import annotations

import math

from mav_ahrs.core import covariance
from mav_ahrs.core import earth as earth_model
from mav_ahrs.core.aid_sources import (
    airspeed,
    baro_height,
    drag,
    gnss,
    gravity,
    horizontal_constraint,
    mag_heading,
)
from mav_ahrs.core.aid_sources.vehicle import Vehicle
from mav_ahrs.core.alignment import AlignmentResult
from mav_ahrs.core.amsl_datum import AmslDatum
from mav_ahrs.core.estimator_state import EstimatorState
from mav_ahrs.core.kernels import Kernels
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.rotation import Vec3, euler_to_quat, quat_conjugate, quat_rotate
from mav_ahrs.core.state import (
    ACCEL_BIAS,
    ATT,
    DECLINATION,
    GYRO_BIAS,
    GYRO_SCALE_Z,
    MAG_BIAS,
    POS,
    VEL,
    WIND_SHEAR,
)
from mav_ahrs.core.wmm import geomagnetic_field


def fresh_state(
    p: EstimatorParams, coeffs: Coefficients, vehicle_model: str, armed: bool | None
) -> EstimatorState:
    """Unaligned, at the configured site (if any), with the WMM's declination and field."""
    s = EstimatorState()
    s.vehicle = Vehicle(p.vehicle_model, vehicle_model, armed)
    s.gravity = gravity.GravityControl(p, s.vehicle)
    s.mag = mag_heading.MagHeadingControl(p)
    s.baro = baro_height.BaroHeightControl(p)
    s.gnss = gnss.GnssControl(p)
    s.amsl = AmslDatum(p)
    s.drag = drag.DragControl(p, s.vehicle)
    s.airspeed = airspeed.AirspeedControl(p, s.vehicle)
    s.horizontal = horizontal_constraint.HorizontalConstraintControl()
    s.nominal.latitude_rad = coeffs.latitude_rad
    s.nominal.longitude_rad = math.radians(p.longitude_deg) if p.longitude_deg is not None else 0.0
    s.nominal.height_m = p.altitude_m if p.altitude_m is not None else 0.0
    s.nominal.mag_bias_gauss = p.mag_bias_initial_gauss
    if p.declination_deg is not None:
        s.declination_rad, s.declination_known = math.radians(p.declination_deg), True
    field_model = None
    if p.latitude_deg is not None and p.longitude_deg is not None:
        field_model = geomagnetic_field(p.latitude_deg, p.longitude_deg, p.altitude_m or 0.0, p.decimal_year)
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


def initialise(
    s: EstimatorState,
    t: float,
    a: AlignmentResult,
    p: EstimatorParams,
    coeffs: Coefficients,
    kernels: Kernels,
) -> None:
    """Start the filter from the alignment's result at time ``t``."""
    x = s.nominal
    assert s.baro is not None and s.mag is not None
    yaw = 0.0
    if a.mean_baro_height_m is not None:
        x.height_m = a.mean_baro_height_m
        s.baro.started = True
    s.power_on_height_m = x.height_m
    s.origin_lat_rad, s.origin_lon_rad = x.latitude_rad, x.longitude_rad
    s.earth = earth_model.local_earth(x.latitude_rad, x.height_m, coeffs.earth_rate_enabled)
    q_level = euler_to_quat(a.roll_rad, a.pitch_rad, 0.0)
    declination = s.declination_rad + s.declination_correction_rad  # as the mag heading aid reads it
    if a.mean_mag is not None:
        corrected = _sub(a.mean_mag, x.mag_bias_gauss)
        yaw = mag_heading.tilt_compensated_heading(corrected, a.roll_rad, a.pitch_rad) + declination
        if s.mag.reference_norm_gauss is None or s.mag.reference_inclination_rad is None:
            norm, incl = mag_heading.field_norm_and_inclination(q_level, corrected)
            if s.mag.reference_norm_gauss is None:
                s.mag.reference_norm_gauss = norm
            if s.mag.reference_inclination_rad is None:
                s.mag.reference_inclination_rad = incl
    x.quat_wxyz = euler_to_quat(a.roll_rad, a.pitch_rad, yaw)
    if a.stationary:
        earth_body = quat_rotate(quat_conjugate(x.quat_wxyz), s.earth.earth_rate_ned)
        x.gyro_bias_rad_s = _sub(a.mean_gyro_rad_s, earth_body)
    x.velocity_ned_m_s = (0.0, 0.0, 0.0)
    _initial_covariance(s, a, p)
    s.filt.time_s = t
    s.sigma_cache = None
    s.aligned = True
    s.alignment = a
    s.aligned_s = t
    if a.mean_mag is not None:
        s.aligned_with_mag_s = t
    # The levelling and the heading are measurements: fusing them (residual 0 by construction)
    # gives P the right tilt/accel-bias and heading/hard-iron correlations.
    obs = gravity.observe(x.quat_wxyz, x.accel_bias_m_s2, a.mean_accel_m_s2, s.earth.gravity_m_s2, 0.05**2)
    covariance.fuse_unconditionally(s, obs, kernels)
    if a.mean_mag is not None:
        obs = mag_heading.observe(
            x.quat_wxyz, a.mean_mag, x.mag_bias_gauss, declination, p.mag_heading_noise_rad**2
        )
        covariance.fuse_unconditionally(s, obs, kernels)


def _initial_covariance(s: EstimatorState, a: AlignmentResult, p: EstimatorParams) -> None:
    assert s.baro is not None
    cov = s.filt.covariance
    cov[:, :] = 0.0
    covariance.set_diag(cov, POS, [1.0, 1.0, p.baro_noise_m**2 if s.baro.started else 100.0])
    covariance.set_diag(cov, VEL, [0.1**2 if a.stationary else 5.0**2] * 3)
    covariance.set_diag(cov, ATT, [math.radians(20.0) ** 2, math.radians(20.0) ** 2, math.pi**2])
    bg_sigma = (
        math.hypot(p.gyro_noise_rad_s_sqrt_hz / math.sqrt(max(a.window_s, 1e-3)), 1e-4)
        if a.stationary
        else p.gyro_bias_initial_sigma_rad_s
    )
    covariance.set_diag(cov, GYRO_BIAS, [bg_sigma**2] * 3)
    covariance.set_diag(cov, ACCEL_BIAS, [p.accel_bias_initial_sigma_m_s2**2] * 3)
    covariance.set_diag(cov, GYRO_SCALE_Z, [p.gyro_scale_z_initial_sigma**2])
    covariance.set_diag(cov, DECLINATION, [math.radians(p.mag_declination_sigma_deg) ** 2])
    covariance.set_diag(cov, MAG_BIAS, [p.mag_bias_initial_sigma_gauss**2] * 3)
    covariance.set_diag(cov, WIND_SHEAR, [p.wind_shear_sigma_per_s**2] * 2)


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])
