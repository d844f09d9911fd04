"""Error-state dynamics F, the discrete transition and process noise.

The phi-angle error model in the local-level frame (the paper's eqs. 6-8, written as Titterton &
Weston ch. 12 and Groves ch. 14.2 have them; the paper's printed matrices are garbled). With the
error defined as *true minus nominal* and the attitude error on the left in NED
(C_true = Exp(phi) C_nominal), first order:

    d(dr)/dt   = F_rr dr + dv                                         (NED metres)
    d(dv)/dt   = -[f^n x] phi - C db_a - [(2 w_ie + w_en) x] dv
                 + [v x] (2 dw_ie + dw_en) + dg - C n_a
    d(phi)/dt  = -[w_in x] phi - C db_g - (dw_ie + dw_en) - C n_g
    d(db)/dt   = -db / tau + w           (first-order Gauss-Markov, eqs. 1-2)
    d(dm)/dt   = w_m                     (hard iron: random walk)

where dw_ie, dw_en are the changes of earth and transport rate with position and velocity error,
and dg = (d gravity / d height) dh is what makes the unaided vertical channel unstable.
Every block is checked against finite differences of the nonlinear model in tests/test_error_model.py.
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.earth import EARTH_RATE_RAD_S, LocalEarth
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.rotation import FloatArray, Vec3, quat_to_dcm, skew
from mav_ahrs.core.state import (
    ACCEL_BIAS,
    ATT,
    ERROR_STATE_SIZE,
    GYRO_BIAS,
    MAG_BIAS,
    POS,
    VEL,
    NominalState,
)

_I3 = np.eye(3)
_BIAS_DIAG = np.arange(3)


def error_dynamics(
    x: NominalState, earth: LocalEarth, specific_force_ned: Vec3, coeffs: Coefficients
) -> FloatArray:
    """Continuous-time F (18 x 18) at the nominal state."""
    lat = x.latitude_rad
    h = x.height_m
    vn, ve, vd = x.velocity_ned_m_s
    rm_h = earth.meridian_radius_m + h
    rn_h = earth.transverse_radius_m + h
    tan_lat = earth.tan_latitude
    sec2_lat = 1.0 + tan_lat * tan_lat
    c_bn = quat_to_dcm(x.quat_wxyz)
    v = np.array([vn, ve, vd])
    w_ie = np.array(earth.earth_rate_ned)
    w_en = np.array([ve / rn_h, -vn / rm_h, -ve * tan_lat / rn_h])

    # d w_ie / d dr and d w_en / d dr: columns are (dN, dE, dD); dN = (R_M + h) dlat, dD = -dh.
    omega = EARTH_RATE_RAD_S if coeffs.earth_rate_enabled else 0.0
    d_wie_dr = np.zeros((3, 3))
    d_wie_dr[:, 0] = np.array([-omega * math.sin(lat), 0.0, -omega * math.cos(lat)]) / rm_h
    d_wen_dr = np.zeros((3, 3))
    d_wen_dr[2, 0] = -ve * sec2_lat / (rn_h * rm_h)
    d_wen_dr[:, 2] = [ve / rn_h**2, -vn / rm_h**2, -ve * tan_lat / rn_h**2]
    # d w_en / d dv.
    d_wen_dv = np.array([[0.0, 1.0 / rn_h, 0.0], [-1.0 / rm_h, 0.0, 0.0], [0.0, -tan_lat / rn_h, 0.0]])

    f = np.zeros((ERROR_STATE_SIZE, ERROR_STATE_SIZE))
    # Position (NED metres, from the curvilinear lat/lon/h rates).
    f_rr = f[POS, POS]
    f_rr[0, 0] = -vd / rm_h
    f_rr[0, 2] = vn / rm_h
    f_rr[1, 0] = ve * tan_lat / rm_h
    f_rr[1, 1] = -vd / rn_h - vn * tan_lat / rm_h
    f_rr[1, 2] = ve / rn_h
    f[POS, VEL] = _I3

    v_cross = skew(v)
    f[VEL, POS] = v_cross @ (2.0 * d_wie_dr + d_wen_dr)
    f[VEL.start + 2, POS.start + 2] += -earth.gravity_height_gradient
    f[VEL, VEL] = -skew(2.0 * w_ie + w_en) + v_cross @ d_wen_dv
    f[VEL, ATT] = -skew(specific_force_ned)
    f[VEL, ACCEL_BIAS] = -c_bn

    f[ATT, POS] = -(d_wie_dr + d_wen_dr)
    f[ATT, VEL] = -d_wen_dv
    f[ATT, ATT] = -skew(w_ie + w_en)
    f[ATT, GYRO_BIAS] = -c_bn

    idx = _BIAS_DIAG
    f[GYRO_BIAS.start + idx, GYRO_BIAS.start + idx] = -np.asarray(coeffs.gyro_bias_inv_tau)
    f[ACCEL_BIAS.start + idx, ACCEL_BIAS.start + idx] = -np.asarray(coeffs.accel_bias_inv_tau)
    return f


def transition_matrix(f: FloatArray, dt_s: float, coeffs: Coefficients) -> FloatArray:
    """Phi = expm(F dt), to second order, with the Gauss-Markov bias blocks exact."""
    fdt = f * dt_s
    phi = np.eye(ERROR_STATE_SIZE) + fdt + 0.5 * (fdt @ fdt)
    for block, inv_tau in ((GYRO_BIAS, coeffs.gyro_bias_inv_tau), (ACCEL_BIAS, coeffs.accel_bias_inv_tau)):
        phi[block, block] = 0.0
        phi[block.start + _BIAS_DIAG, block.start + _BIAS_DIAG] = np.exp(-np.asarray(inv_tau) * dt_s)
    return phi


def gauss_markov_discrete(sigma: float, tau_s: float, dt_s: float) -> tuple[float, float]:
    """Exact discretisation of db/dt = -b/tau + w with steady-state std sigma.

    Returns (a, q): b_{k+1} = a b_k + w_k, var(w_k) = q = sigma^2 (1 - a^2), a = exp(-dt/tau).
    """
    a = math.exp(-dt_s / tau_s)
    return a, sigma * sigma * (1.0 - a * a)


def process_noise_diagonal(params: EstimatorParams, dt_s: float, mean_rate_sq: float = 0.0) -> FloatArray:
    """Diagonal of the discrete Q over dt.

    Sensor white noise enters velocity and attitude through C_b^n, which is orthonormal, so an
    isotropic density stays diagonal: Q_v = sigma_a^2 dt I, Q_phi = sigma_g^2 dt I. Gyro scale and
    misalignment errors (not states) add attitude noise in proportion to the rotation rate:
    (k |w|)^2 dt over a one-second correlation, with ``mean_rate_sq`` the mean |w|^2 over dt.
    """
    q = np.zeros(ERROR_STATE_SIZE)
    q[VEL] = params.accel_noise_m_s2_sqrt_hz**2 * dt_s
    k = params.gyro_scale_misalignment
    q[ATT] = (params.gyro_noise_rad_s_sqrt_hz**2 + k * k * mean_rate_sq) * dt_s
    for i in range(3):
        q[GYRO_BIAS.start + i] = gauss_markov_discrete(
            params.gyro_bias_sigma_rad_s[i], params.gyro_bias_tau_s[i], dt_s
        )[1]
        q[ACCEL_BIAS.start + i] = gauss_markov_discrete(
            params.accel_bias_sigma_m_s2[i], params.accel_bias_tau_s[i], dt_s
        )[1]
    q[MAG_BIAS] = params.mag_bias_noise_gauss_sqrt_s**2 * dt_s
    return q
