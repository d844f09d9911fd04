"""Barometric height aid (the paper's eq. 3, pressure in Pa): the baro-inertial vertical channel.

Fusion: residual = h_baro - h_nominal; the height error is -dD in the NED position error, so
H has -1 there. Through the covariance it corrects vertical velocity (climb rate) and the
vertical accelerometer bias: the classic third-order baro-inertial loop, with its gains set by
the Kalman filter instead of by hand.

Control: starts on the first valid sample (resetting height to it if the vertical channel has
never been aided), gates outliers, reopens the gate after ``recovery_s`` of rejections (a baro
step after a reboot, say), refuses a sample stamped more than ``baro_timeout_s`` behind the IMU,
and flags the altitude invalid after ``baro_timeout_s`` without data.
"""

from __future__ import annotations

import numpy as np

from mav_ahrs.core.aid_sources.context import MASK_NO_MAG_BIAS, AidContext
from mav_ahrs.core.kalman import GateRecovery, Observation, accept, reject
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.state import ERROR_STATE_SIZE, POS_D, VEL_D


def observe(
    height_nominal_m: float,
    baro_height_m: float,
    noise_var: float,
    velocity_down_m_s: float = 0.0,
    age_s: float = 0.0,
) -> Observation:
    """``age_s``: how long before the current state the pressure was sensed (the sample's wait plus
    the sensor's latency); the baro is compared with the height of that time, h + v_D * age."""
    h = np.zeros((1, ERROR_STATE_SIZE))
    h[0, POS_D] = -1.0
    h[0, VEL_D] = age_s
    return Observation(
        residual=np.array([baro_height_m - (height_nominal_m + velocity_down_m_s * age_s)]),
        jacobian=h,
        noise_variance=np.array([noise_var]),
    )


class BaroHeightControl:
    """Start, fuse or refuse each sample, and whether the height is still baro-aided."""

    def __init__(self, params: EstimatorParams) -> None:
        self.enabled = params.enable_baro_aid
        self.gate = GateRecovery(params.baro_gate_sigma, recovery_s=2.0)
        self.noise_var = params.baro_noise_m**2
        self.timeout_s = params.baro_timeout_s
        self.started = False  # the vertical channel has been set from a baro height
        self.delay_s = params.baro_delay_s

    def action(self) -> str:
        """What to do with a new sample: ``disabled``, ``start`` (take its height) or ``fuse``."""
        if not self.enabled:
            return "disabled"
        return "fuse" if self.started else "start"

    def too_old(self, imu_time_s: float | None, sample_time_s: float) -> bool:
        """Older than the timeout: not a current height, and compared with the height of its time it
        would move the climb rate by its age times its residual."""
        return imu_time_s is not None and imu_time_s - sample_time_s > self.timeout_s

    def within_timeout(self, t_s: float, last_s: float | None) -> bool:
        """A sample (received or fused) at ``last_s`` is recent enough at ``t_s`` for the height to count
        as baro-aided."""
        return last_s is not None and t_s - last_s <= self.timeout_s

    def step(self, ctx: AidContext, sample: tuple[float, float] | None) -> None:
        """The newest sample (its time, its height in m), if one came since the last filter step."""
        if sample is None:
            return
        t_baro, height = sample
        t = ctx.inputs.time_s
        x = ctx.nominal
        status = ctx.status("baro_height")
        action = self.action()
        status.active = action != "disabled"
        if action == "disabled":
            reject(status, "disabled")
        elif action == "start":
            # First baro after an unaided start: take its height rather than fuse a huge step.
            x.height_m = height
            ctx.set_power_on_height(height)
            ctx.reset_states(slice(POS_D, POS_D + 1), self.noise_var)
            self.started = True
            accept(status, t)
        else:
            # The sample waited for this filter step: compare it with the height of its time.
            age_s = max(0.0, t - t_baro) + self.delay_s
            obs = observe(x.height_m, height, self.noise_var, x.velocity_ned_m_s[2], age_s)
            ctx.gate_and_fuse(status, obs, self.gate, MASK_NO_MAG_BIAS)
