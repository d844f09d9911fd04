"""The error state's covariance P: its propagation, the injection of a correction into the nominal
state (with the attitude reset of P), and the edits that keep P honest (a gap's inflation, a heading
turn, a rebuild when it stops being positive definite)."""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core import wind_shear
from mav_ahrs.core.error_model import error_dynamics, process_noise_diagonal, transition_matrix
from mav_ahrs.core.estimator_state import EstimatorState
from mav_ahrs.core.kalman import Observation, gate, joseph_update
from mav_ahrs.core.kernels import Kernels
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.rotation import (
    FloatArray,
    Vec3,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_to_euler,
)
from mav_ahrs.core.state import (
    ACCEL_BIAS,
    ATT,
    DECLINATION,
    ERROR_STATE_SIZE,
    GYRO_BIAS,
    GYRO_SCALE_Z,
    MAG_BIAS,
    POS,
    VEL,
    VEL_D,
    WIND_SHEAR,
)

# The z gyro's scale estimate is held within this fraction (a wild update cannot flip a turn).
GYRO_SCALE_Z_LIMIT = 0.1


def propagate(
    s: EstimatorState,
    params: EstimatorParams,
    coeffs: Coefficients,
    dt: float,
    f_ned: Vec3 | None = None,
    mean_rate_sq: float = 0.0,
    body_rate_z_rad_s: float = 0.0,
) -> None:
    """P <- Phi P Phi^T + Q over ``dt`` at the mean specific force ``f_ned`` (None: at rest) and the
    mean body z rate (which makes the z gyro's scale factor show)."""
    assert s.earth is not None
    if f_ned is None:
        f_ned = (0.0, 0.0, -s.earth.gravity_m_s2)
    f = error_dynamics(s.nominal, s.earth, f_ned, coeffs, body_rate_z_rad_s)
    wind_shear.track_ground(s)
    if s.air_relative_velocity:
        wind_shear.update_factor(s, params)
        wind_shear.add_dynamics(f, s, params)
    phi = transition_matrix(f, dt, coeffs)
    cov = phi @ s.filt.covariance @ phi.T
    cov[np.diag_indices(ERROR_STATE_SIZE)] += process_noise_diagonal(params, dt, mean_rate_sq)
    since_motor_change = (s.imu_time_s or 0.0) - s.motor_change_s
    if 0.0 <= since_motor_change < params.motor_bias_shift_window_s and (
        params.motor_gyro_bias_shift_sigma_rad_s > 0.0 or params.motor_accel_bias_shift_sigma_m_s2 > 0.0
    ):
        # The IMU's biases shift with the motors (vibration, currents): the shift's variance is let in
        # over the window, as a random walk, so that the states follow it and sigma covers it.
        share = dt / params.motor_bias_shift_window_s
        q_gyro = params.motor_gyro_bias_shift_sigma_rad_s**2 * share
        q_accel = params.motor_accel_bias_shift_sigma_m_s2**2 * share
        for i in range(3):
            cov[GYRO_BIAS.start + i, GYRO_BIAS.start + i] += q_gyro
            cov[ACCEL_BIAS.start + i, ACCEL_BIAS.start + i] += q_accel
    if s.air_relative_velocity:  # gusts: the air's velocity changes where the vehicle's does not
        q_gust = params.air_velocity_noise_m_s2_sqrt_hz**2 * dt
        cov[VEL.start, VEL.start] += q_gust
        cov[VEL.start + 1, VEL.start + 1] += q_gust
        wind_shear.decay(s.nominal, params, dt)
        q_shear = wind_shear.process_noise(params, s.nominal.velocity_ned_m_s[2], dt)
        cov[WIND_SHEAR.start, WIND_SHEAR.start] += q_shear
        cov[WIND_SHEAR.start + 1, WIND_SHEAR.start + 1] += q_shear
    else:  # the velocity is the ground's: the shear plays no part, held at zero with its prior
        s.nominal.wind_shear_per_s = (0.0, 0.0)
        reset_states(cov, WIND_SHEAR, params.wind_shear_sigma_per_s**2)
    s.filt.covariance = 0.5 * (cov + cov.T)


def inject(s: EstimatorState, dx: FloatArray, kernels: Kernels) -> None:
    """x_nominal <- x_nominal (+) dx, then reset the error state (and rotate P for the attitude reset)."""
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
    s.declination_correction_rad += float(dx[DECLINATION.start])
    scale = x.gyro_scale_z + float(dx[GYRO_SCALE_Z.start])
    x.gyro_scale_z = min(max(scale, -GYRO_SCALE_Z_LIMIT), GYRO_SCALE_Z_LIMIT)
    wind_shear.inject(x, dx)
    # Reset Jacobian for a left (NED) attitude error: G_att = I + [phi/2 x] (Sola 2017, sec. 7.2 adapted).
    if abs(phi[0]) + abs(phi[1]) + abs(phi[2]) > 1e-9:
        kernels.reset_attitude(s.filt.covariance, ATT.start, *phi)


def fuse_unconditionally(s: EstimatorState, obs: Observation, kernels: Kernels) -> None:
    """Fuse without a gate (a measurement that is right by construction) and inject."""
    sm, _, _ = gate(obs, s.filt.covariance, 1.0, kernels=kernels)
    dx = joseph_update(s.filt.covariance, obs, sm, kernels=kernels)
    inject(s, dx, kernels)


def inflate_attitude(s: EstimatorState, tilt_sigma_rad: float, yaw_sigma_rad: float) -> None:
    """Add independent attitude uncertainty (a gap, a reboot): honest sigma until the aids return."""
    cov = s.filt.covariance
    a = ATT.start
    cov[a, a] += tilt_sigma_rad**2
    cov[a + 1, a + 1] += tilt_sigma_rad**2
    cov[a + 2, a + 2] += yaw_sigma_rad**2
    s.sigma_cache = None


def check(s: EstimatorState, t: float) -> None:
    """Keep P symmetric positive definite; rebuild the diagonal if it is not (flagged)."""
    cov = s.filt.covariance
    diag = np.diag(cov)
    # One reduction each: a NaN or inf anywhere makes the sum non-finite.
    if math.isfinite(float(cov.sum())) and float(diag.min()) > 0.0:
        return
    s.counters["covariance_resets"] += 1
    s.covariance_reset_s = s.disrupted_s = t
    safe = np.where(np.isfinite(diag) & (diag > 0.0), diag, 1.0)
    s.filt.covariance = np.diag(safe)


def turn_heading(s: EstimatorState, turn: float) -> None:
    """Turn the attitude about the down axis by ``turn`` (rad); roll and pitch do not move, the
    NED velocity, the wind shear and the NED blocks of P (position, velocity, attitude, shear) turn
    with it."""
    x = s.nominal
    x.quat_wxyz = quat_normalize(quat_multiply(quat_from_rotvec(0.0, 0.0, turn), x.quat_wxyz))
    c, sn = math.cos(turn), math.sin(turn)
    rz = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    v = rz @ np.asarray(x.velocity_ned_m_s)
    x.velocity_ned_m_s = (float(v[0]), float(v[1]), float(v[2]))
    wind_shear.turn(x, rz[:2, :2])
    t = np.eye(ERROR_STATE_SIZE)
    for block in (POS, VEL, ATT):
        t[block, block] = rz
    t[WIND_SHEAR, WIND_SHEAR] = rz[:2, :2]
    cov = t @ s.filt.covariance @ t.T
    s.filt.covariance = 0.5 * (cov + cov.T)
    s.sigma_cache = None


def attitude_sigmas(s: EstimatorState) -> tuple[float, float, float]:
    """Roll, pitch and yaw 1-sigma of P now (uncached)."""
    cov = s.filt.covariance[ATT, ATT]
    _, pitch, yaw = quat_to_euler(s.nominal.quat_wxyz)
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


def reset_states(cov: FloatArray, states: slice, variance: float) -> None:
    """Forget the correlations of ``states``: zero their rows and columns, ``variance`` on the diagonal."""
    for i in range(states.start, states.stop):
        cov[i, :] = 0.0
        cov[:, i] = 0.0
        cov[i, i] = variance


def forget_declination(s: EstimatorState, variance: float) -> float:
    """A new declination prior: the correction learned against the old one is dropped (and returned),
    its state's correlations forgotten, ``variance`` on its diagonal."""
    dropped = s.declination_correction_rad
    s.declination_correction_rad = 0.0
    reset_states(s.filt.covariance, DECLINATION, variance)
    s.sigma_cache = None
    return dropped


def set_diag(cov: FloatArray, block: slice, values: list[float]) -> None:
    for i, v in enumerate(values):
        cov[block.start + i, block.start + i] = v


def _add(a: Vec3, d: FloatArray) -> Vec3:
    return (a[0] + float(d[0]), a[1] + float(d[1]), a[2] + float(d[2]))
