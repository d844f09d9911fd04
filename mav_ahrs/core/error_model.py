"""Error-state dynamics F, the discrete transition and process noise.

The phi-angle error model in the local-level frame (the paper's eqs. 6-8, written as Titterton &
Weston ch. 12 and Groves ch. 14.2 have them; the paper's printed matrices are garbled). With the
error defined as *true minus nominal* and the attitude error on the left in NED
(C_true = Exp(phi) C_nominal), first order:

    d(dr)/dt   = F_rr dr + dv                                         (NED metres)
    d(dv)/dt   = -[f^n x] phi - C db_a - [(2 w_ie + w_en) x] dv
                 + [v x] (2 dw_ie + dw_en) + dg - C n_a
    d(phi)/dt  = -[w_in x] phi - C db_g - C e_z w_z ds_z - (dw_ie + dw_en) - C n_g
    d(db)/dt   = -db / tau + w           (first-order Gauss-Markov, eqs. 1-2)
    d(ds_z)/dt = w_s                     (z gyro scale factor, reads (1 + s) w_z: random walk)
    d(dm)/dt   = w_m                     (hard iron: random walk)

where dw_ie, dw_en are the changes of earth and transport rate with position and velocity error,
and dg = (d gravity / d height) dh is what makes the unaided vertical channel unstable.
Every block is checked against finite differences of the nonlinear model in tests/core/test_error_model.py.
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.earth import EARTH_RATE_RAD_S, LocalEarth
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.rotation import FloatArray, Vec3, quat_to_dcm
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
    NominalState,
)

_I3 = np.eye(3)
_BIAS_DIAG = np.arange(3)
_F_TEMPLATE = np.zeros((ERROR_STATE_SIZE, ERROR_STATE_SIZE))
_F_TEMPLATE[POS, VEL] = _I3


def error_dynamics(
    x: NominalState,
    earth: LocalEarth,
    specific_force_ned: Vec3,
    coeffs: Coefficients,
    body_rate_z_rad_s: float = 0.0,
) -> FloatArray:
    """Continuous-time F (22 x 22; the wind shear's terms come from core.wind_shear) at the nominal state.

    Written out element by element (the products of the skew matrices with the sparse rate
    Jacobians below): numpy on 3 x 3 blocks is overhead-bound, and this runs at the filter rate.
    """
    lat = x.latitude_rad
    h = x.height_m
    vn, ve, vd = x.velocity_ned_m_s
    rm_h = earth.meridian_radius_m + h
    rn_h = earth.transverse_radius_m + h
    tan_lat = earth.tan_latitude
    sec2_lat = 1.0 + tan_lat * tan_lat
    wie_n, wie_e, wie_d = earth.earth_rate_ned
    wen_n, wen_e, wen_d = ve / rn_h, -vn / rm_h, -ve * tan_lat / rn_h
    omega = EARTH_RATE_RAD_S if coeffs.earth_rate_enabled else 0.0

    # d w_ie / d dr (columns dN, dE, dD; dN = (R_M + h) dlat, dD = -dh): only the dN column.
    ie_n0 = -omega * math.sin(lat) / rm_h
    ie_d0 = -omega * math.cos(lat) / rm_h
    # d w_en / d dr: (D, N) and the dD column.
    en_d0 = -ve * sec2_lat / (rn_h * rm_h)
    en_n2, en_e2, en_d2 = ve / rn_h**2, -vn / rm_h**2, -ve * tan_lat / rn_h**2
    # d w_en / d dv = [[0, 1/rn_h, 0], [-1/rm_h, 0, 0], [0, -tan/rn_h, 0]].
    inv_rm, inv_rn, tan_rn = 1.0 / rm_h, 1.0 / rn_h, tan_lat / rn_h

    f = _F_TEMPLATE.copy()
    p, v, a = POS.start, VEL.start, ATT.start
    # Position (NED metres, from the curvilinear lat/lon/h rates); f[POS, VEL] = I is in the template.
    f[p, p] = -vd / rm_h
    f[p, p + 2] = vn / rm_h
    f[p + 1, p] = ve * tan_lat / rm_h
    f[p + 1, p + 1] = -vd / rn_h - vn * tan_lat / rm_h
    f[p + 1, p + 2] = ve / rn_h

    # [v x] (2 dw_ie/dr + dw_en/dr), with M = 2 dw_ie/dr + dw_en/dr (columns 0 and 2 only).
    m00, m20 = 2.0 * ie_n0, 2.0 * ie_d0 + en_d0
    f[v, p] = ve * m20
    f[v + 1, p] = vd * m00 - vn * m20
    f[v + 2, p] = -ve * m00
    f[v, p + 2] = -vd * en_e2 + ve * en_d2
    f[v + 1, p + 2] = vd * en_n2 - vn * en_d2
    f[v + 2, p + 2] = -ve * en_n2 + vn * en_e2 - earth.gravity_height_gradient
    # -[(2 w_ie + w_en) x] + [v x] dw_en/dv.
    wx, wy, wz = 2.0 * wie_n + wen_n, 2.0 * wie_e + wen_e, 2.0 * wie_d + wen_d
    f[v, v] = vd * inv_rm
    f[v, v + 1] = wz - ve * tan_rn
    f[v, v + 2] = -wy
    f[v + 1, v] = -wz
    f[v + 1, v + 1] = (vd + vn * tan_lat) * inv_rn
    f[v + 1, v + 2] = wx
    f[v + 2, v] = wy - vn * inv_rm
    f[v + 2, v + 1] = -wx - ve * inv_rn
    _specific_force_block(f, specific_force_ned)

    # Attitude: -(dw_ie/dr + dw_en/dr), -dw_en/dv, -[w_in x].
    f[a, p] = -ie_n0
    f[a + 2, p] = -ie_d0 - en_d0
    f[a, p + 2] = -en_n2
    f[a + 1, p + 2] = -en_e2
    f[a + 2, p + 2] = -en_d2
    f[a, v + 1] = -inv_rn
    f[a + 1, v] = inv_rm
    f[a + 2, v + 1] = tan_rn
    ix, iy, iz = wie_n + wen_n, wie_e + wen_e, wie_d + wen_d
    f[a, a + 1] = iz
    f[a, a + 2] = -iy
    f[a + 1, a] = -iz
    f[a + 1, a + 2] = ix
    f[a + 2, a] = iy
    f[a + 2, a + 1] = -ix

    _bias_blocks(f, x, coeffs, body_rate_z_rad_s)
    return f


def _specific_force_block(f: FloatArray, specific_force_ned: Vec3) -> None:
    """-[f^n x] into the velocity rows' attitude columns."""
    v, a = VEL.start, ATT.start
    fn, fe, fd = specific_force_ned
    f[v, a + 1] = fd
    f[v, a + 2] = -fe
    f[v + 1, a] = -fd
    f[v + 1, a + 2] = fn
    f[v + 2, a] = fe
    f[v + 2, a + 1] = -fn


def _bias_blocks(f: FloatArray, x: NominalState, coeffs: Coefficients, body_rate_z_rad_s: float) -> None:
    """-C_b^n into the velocity (accel bias) and attitude (gyro bias) rows, -C_b^n e_z w_z / (1 + s)
    into the attitude rows' scale column (w_z = (w_meas - b_z) / (1 + s)); the biases' own decay."""
    c_bn = quat_to_dcm(x.quat_wxyz)
    f[VEL, ACCEL_BIAS] = -c_bn
    f[ATT, GYRO_BIAS] = -c_bn
    inv_scale = 1.0 / (1.0 + x.gyro_scale_z)
    f[ATT, GYRO_BIAS.start + 2] *= inv_scale
    f[ATT, GYRO_SCALE_Z.start] = -c_bn[:, 2] * (body_rate_z_rad_s * inv_scale)
    idx = _BIAS_DIAG
    f[GYRO_BIAS.start + idx, GYRO_BIAS.start + idx] = -np.asarray(coeffs.gyro_bias_inv_tau)
    f[ACCEL_BIAS.start + idx, ACCEL_BIAS.start + idx] = -np.asarray(coeffs.accel_bias_inv_tau)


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
    q[GYRO_SCALE_Z] = params.gyro_scale_z_noise_per_sqrt_s**2 * dt_s
    q[MAG_BIAS] = params.mag_bias_noise_gauss_sqrt_s**2 * dt_s
    q[DECLINATION] = params.mag_declination_noise_rad_sqrt_s**2 * dt_s
    return q
