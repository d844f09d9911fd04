"""Gravity / level aid: the accelerometer's specific force against gravity gives roll and pitch.

Fusion: unaccelerated, the accelerometer reads f = -C^T g^n + b_a. With C = Exp(phi) C_nom,
    residual = f_meas + C_nom^T g^n - b_a_nom ~ -C_nom^T [g^n x] phi + db_a
so yaw (the component of phi along gravity) is untouched, as it must be.

Control (acceleration rejection): the sample is used only if | |f| - g | is within
``gravity_norm_tolerance_m_s2`` *and* the innovation passes the gate. A multirotor accelerating,
or a fixed wing in a sustained coordinated turn (|f| = g / cos(bank): 1.15 g at 30 deg), fails
the norm test: the filter then holds roll and pitch on the bias-corrected gyro alone, with the
covariance growing honestly, and flags ACCEL_DYNAMIC until the vehicle flies straight again.
A turn shallow enough to pass the norm test (< ~20 deg) pulls the tilt toward the apparent
vertical; the gate bounds how far. After ``gravity_recovery_s`` of gate rejections with |f| ~ g
(the tilt itself is wrong, not the vehicle accelerating) the gate is opened once to recover.
"""

from __future__ import annotations

import numpy as np

from mav_ahrs.core.aid_sources.context import MASK_NO_MAG_BIAS, AidContext
from mav_ahrs.core.kalman import GateRecovery, Observation, correlated_noise_variance, reject
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import Quat, Vec3, quat_to_dcm, skew
from mav_ahrs.core.state import ACCEL_BIAS, ATT, ERROR_STATE_SIZE

_I3 = np.eye(3)


def observe(
    quat_wxyz: Quat,
    accel_bias_m_s2: Vec3,
    mean_accel_m_s2: Vec3,
    gravity_m_s2: float,
    noise_var: float,
    gate_noise_var: float | None = None,
) -> Observation:
    c_bn = quat_to_dcm(quat_wxyz)
    g_n = np.array([0.0, 0.0, gravity_m_s2])
    residual = np.asarray(mean_accel_m_s2) - np.asarray(accel_bias_m_s2) + c_bn.T @ g_n
    h = np.zeros((3, ERROR_STATE_SIZE))
    h[:, ATT] = -c_bn.T @ skew(g_n)
    h[:, ACCEL_BIAS] = _I3
    return Observation(
        residual=residual,
        jacobian=h,
        noise_variance=np.full(3, noise_var),
        gate_noise_variance=None if gate_noise_var is None else np.full(3, gate_noise_var),
    )


class GravityControl:
    """Decides whether a gravity observation is used, and with what noise."""

    def __init__(self, params: EstimatorParams) -> None:
        self.norm_tolerance = params.gravity_norm_tolerance_m_s2
        self.gate = GateRecovery(params.gravity_gate_sigma, recovery_s=params.gravity_recovery_s)
        self.noise_var = params.gravity_noise_m_s2**2

    def step(self, ctx: AidContext) -> None:
        """Fuse the interval's mean specific force as a tilt measurement, unless accelerating or gated.

        The hard iron gets no gain (MASK_NO_MAG_BIAS). With an aided velocity, the acceleration it
        shows (not gravity) inflates the noise and the gate.
        """
        p = ctx.params
        x = ctx.nominal
        status = ctx.status("gravity")
        status.active = p.enable_gravity_aid
        mean_accel = ctx.inputs.mean_accel_m_s2
        ba = x.accel_bias_m_s2
        corrected = (mean_accel[0] - ba[0], mean_accel[1] - ba[1], mean_accel[2] - ba[2])
        g = ctx.earth.gravity_m_s2
        reason = self.precheck(corrected, g) if p.enable_gravity_aid else "disabled"
        if reason:
            reject(status, reason)
            return
        dt = ctx.inputs.interval_s
        noise = correlated_noise_variance(p.gravity_noise_m_s2, p.gravity_error_correlation_s, dt)
        gate_var = self.noise_var
        if ctx.velocity_aided():
            # What the aided velocity says the vehicle accelerates by is not gravity.
            extra = (p.gravity_motion_inflation * ctx.motion_accel_m_s2) ** 2
            noise += extra * (noise / gate_var)
            gate_var += extra
        obs = observe(x.quat_wxyz, ba, mean_accel, g, noise, gate_var)
        ctx.gate_and_fuse(status, obs, self.gate, MASK_NO_MAG_BIAS)

    def precheck(self, corrected_accel: Vec3, gravity_m_s2: float) -> str:
        """Empty string if usable, else the reason it is not."""
        if self.norm_excess(corrected_accel, gravity_m_s2) > self.norm_tolerance:
            return "accelerating"
        return ""

    @staticmethod
    def norm_excess(corrected_accel: Vec3, gravity_m_s2: float) -> float:
        """| |f| - g |: a lower bound of the acceleration (or vibration) in the sample."""
        norm = float(np.sqrt(corrected_accel[0] ** 2 + corrected_accel[1] ** 2 + corrected_accel[2] ** 2))
        return abs(norm - gravity_m_s2)
