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

A hand-held body (vehicle_model 'handheld', configured) with no velocity aid fuses instead the
specific force rotated to NED and low-passed there over ``gravity_lowpass_tau_s`` (as VQF does):
an oscillating acceleration cancels in the NED frame while gravity stays put, so a shaken device
keeps its tilt instead of running on the gyro. A vehicle's sustained accelerations (a 3 s push at
0.5 g, a turn) do not cancel; held in the low-pass after they end, they would read as tilt, so
vehicles keep the per-interval test and their model aids (drag, airspeed, GNSS).
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.aid_sources.context import MASK_NO_MAG_BIAS, AidContext
from mav_ahrs.core.aid_sources.vehicle import Vehicle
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

    def __init__(self, params: EstimatorParams, vehicle: Vehicle | None = None) -> None:
        self.norm_tolerance = params.gravity_norm_tolerance_m_s2
        self.gate = GateRecovery(params.gravity_gate_sigma, recovery_s=params.gravity_recovery_s)
        self.noise_var = params.gravity_noise_m_s2**2
        self.vehicle = vehicle if vehicle is not None else Vehicle(params.vehicle_model)
        self.lowpassed_ned: np.ndarray | None = None
        """The NED specific force low-passed (None: not running; restarts from the next interval)."""

    def body_specific_force(self, ctx: AidContext) -> Vec3:
        """What the observation takes as the body's specific force: the interval's mean, or, for a
        hand-held body with no velocity aid, the NED low-pass rotated back to body."""
        tau = ctx.params.gravity_lowpass_tau_s
        if tau <= 0.0 or self.vehicle.model != "handheld" or ctx.velocity_aided():
            self.lowpassed_ned = None
            return ctx.inputs.mean_accel_m_s2
        a = ctx.accel_ned_m_s2
        f_ned = np.array([a[0], a[1], a[2] - ctx.earth.gravity_m_s2])
        lp = self.lowpassed_ned
        if lp is None:
            lp = f_ned
        else:
            lp = lp + (1.0 - math.exp(-ctx.inputs.interval_s / tau)) * (f_ned - lp)
        self.lowpassed_ned = lp
        ba = ctx.nominal.accel_bias_m_s2
        fb = quat_to_dcm(ctx.nominal.quat_wxyz).T @ lp  # bias-corrected, as f_ned was
        return (float(fb[0]) + ba[0], float(fb[1]) + ba[1], float(fb[2]) + ba[2])

    def step(self, ctx: AidContext) -> None:
        """Fuse the interval's mean specific force as a tilt measurement, unless accelerating or gated.

        The hard iron gets no gain (MASK_NO_MAG_BIAS). With an aided velocity, the acceleration it
        shows (not gravity) inflates the noise and the gate.
        """
        p = ctx.params
        x = ctx.nominal
        status = ctx.status("gravity")
        status.active = p.enable_gravity_aid
        mean_accel = self.body_specific_force(ctx)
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
