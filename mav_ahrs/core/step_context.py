"""The filter as the aid sources see it during one filter step (the AidContext of
mav_ahrs.core.aid_sources.context), made over the estimator's state."""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core import covariance
from mav_ahrs.core.aid_sources import gnss
from mav_ahrs.core.aid_sources.context import StepInputs
from mav_ahrs.core.earth import LocalEarth
from mav_ahrs.core.estimator_state import EstimatorState
from mav_ahrs.core.kalman import (
    AidStatus,
    GateRecovery,
    Observation,
    accept,
    gate,
    joseph_update,
    record,
    reject,
)
from mav_ahrs.core.kernels import Kernels
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray, Vec3
from mav_ahrs.core.state import ACCEL_BIAS, ERROR_STATE_SIZE, NominalState

# A fused residual within this many sigmas of the measurement noise agrees with the solution: at
# rest 1.5 m/s^2 (about 9 deg of tilt); 15 deg of heading (a real compass's innovations reach 10).
AGREE_SIGMA = {"gravity": 2.5, "mag_heading": 5.0}


ROTATION_RATE_TAU_S = 0.5  # as PX4's EKF2_ABL_TAU
_NO_HORIZONTAL_ACCEL_BIAS = np.ones(ERROR_STATE_SIZE)
_NO_HORIZONTAL_ACCEL_BIAS[ACCEL_BIAS.start : ACCEL_BIAS.start + 2] = 0.0


def low_pass_rotation_rate(s: EstimatorState, mean_rate_sq: float, dt: float) -> None:
    """The RMS body rate of the interval, low-passed over ROTATION_RATE_TAU_S: what freezes the
    horizontal accel bias (``accel_bias_learn_max_rate_rad_s``)."""
    a = min(1.0, dt / ROTATION_RATE_TAU_S)
    s.rotation_rate_lowpass_rad_s += a * (math.sqrt(mean_rate_sq) - s.rotation_rate_lowpass_rad_s)


def gnss_in_use(s: EstimatorState, params: EstimatorParams) -> bool:
    return gnss.in_use(s.status["gnss"], s.imu_time_s, params.gnss_timeout_s)


class FilterStepContext:
    """One filter step's view of the estimator state for the aid sources' controls."""

    def __init__(
        self, s: EstimatorState, params: EstimatorParams, kernels: Kernels, inputs: StepInputs
    ) -> None:
        self._s = s
        self._params = params
        self._kernels = kernels
        self._inputs = inputs
        self.drag_on = False
        self.airspeed_on = False
        low_pass_rotation_rate(s, inputs.mean_rate_sq, inputs.interval_s)
        limit = params.accel_bias_learn_max_rate_rad_s
        # Fast rotation: the horizontal accel bias learns from no aid this step (params).
        self._freeze_horizontal_accel_bias = 0.0 < limit < s.rotation_rate_lowpass_rad_s
        if self._freeze_horizontal_accel_bias:
            s.counters["accel_bias_frozen_steps"] += 1

    @property
    def inputs(self) -> StepInputs:
        return self._inputs

    @property
    def params(self) -> EstimatorParams:
        return self._params

    @property
    def nominal(self) -> NominalState:
        return self._s.nominal

    @property
    def earth(self) -> LocalEarth:
        assert self._s.earth is not None
        return self._s.earth

    @property
    def covariance(self) -> FloatArray:
        return self._s.filt.covariance

    @property
    def counters(self) -> dict[str, int]:
        return self._s.counters

    @property
    def declination_rad(self) -> float:
        return self._s.declination_rad + self._s.declination_correction_rad

    @property
    def wmm_field(self) -> tuple[float, float] | None:
        return self._s.wmm_field

    @property
    def origin_rad(self) -> tuple[float, float]:
        return self._s.origin_lat_rad, self._s.origin_lon_rad

    @property
    def accel_ned_m_s2(self) -> Vec3:
        return self._s.accel_ned_m_s2

    @property
    def motion_accel_m_s2(self) -> float:
        return self._s.motion_accel_m_s2

    def status(self, name: str) -> AidStatus:
        return self._s.status[name]

    def gnss_in_use(self) -> bool:
        return gnss_in_use(self._s, self._params)

    @property
    def velocity_was_air_relative(self) -> bool:
        return self._s.air_relative_velocity

    def velocity_aided(self) -> bool:
        return self.gnss_in_use() or self.drag_on or self.airspeed_on

    def attitude_sigmas(self) -> tuple[float, float, float]:
        return covariance.attitude_sigmas(self._s)

    def gate(self, status: AidStatus, obs: Observation, gate_sigma: float) -> tuple[FloatArray, float]:
        sm, _, ratio = gate(obs, self._s.filt.covariance, gate_sigma, kernels=self._kernels)
        record(status, obs, sm, ratio)
        return sm, ratio

    def fuse(self, obs: Observation, s: FloatArray, mask: FloatArray | None) -> None:
        if self._freeze_horizontal_accel_bias:
            mask = _NO_HORIZONTAL_ACCEL_BIAS if mask is None else mask * _NO_HORIZONTAL_ACCEL_BIAS
        dx = joseph_update(self._s.filt.covariance, obs, s, mask, kernels=self._kernels)
        covariance.inject(self._s, dx, self._kernels)

    def gate_and_fuse(
        self, status: AidStatus, obs: Observation, gate_rec: GateRecovery, mask: FloatArray | None
    ) -> bool:
        t = self._inputs.time_s
        sm, ratio = self.gate(status, obs, gate_rec.gate_for(t))
        passed = ratio <= 1.0
        gate_rec.after_gate(passed, t)
        if not passed:
            reject(status, "innovation gate")
            return False
        # Agreement with the solution, judged against the measurement's own noise (with its motion
        # inflation), not against P: after a disruption P is wide and passes anything.
        noise = obs.gate_noise_variance if obs.gate_noise_variance is not None else obs.noise_variance
        limit = AGREE_SIGMA.get(status.name, 3.0) * np.sqrt(noise)
        self._s.agreeing[status.name] = bool(np.all(np.abs(obs.residual) < limit))
        self.fuse(obs, sm, mask)
        accept(status, t)
        return True

    def fuse_unconditionally(self, obs: Observation) -> None:
        covariance.fuse_unconditionally(self._s, obs, self._kernels)

    def reset_states(self, states: slice, variance: float) -> None:
        covariance.reset_states(self._s.filt.covariance, states, variance)

    def turn_heading(self, turn_rad: float) -> None:
        covariance.turn_heading(self._s, turn_rad)

    def covariance_changed(self) -> None:
        self._s.sigma_cache = None

    def set_power_on_height(self, height_m: float) -> None:
        self._s.power_on_height_m = height_m


def track_motion(s: EstimatorState, t: float, velocity_aided: bool, tau_s: float = 1.0) -> None:
    """Low-passed horizontal acceleration of the aided velocity (see gravity_motion_inflation)."""
    v = s.nominal.velocity_ned_m_s
    last = s.last_aided_velocity
    s.last_aided_velocity = (t, v) if velocity_aided else None
    if last is None or t <= last[0]:
        s.motion_accel_m_s2 = 0.0
        return
    dt = t - last[0]
    a = math.hypot(v[0] - last[1][0], v[1] - last[1][1]) / dt
    s.motion_accel_m_s2 += min(1.0, dt / tau_s) * (a - s.motion_accel_m_s2)


def end_step(s: EstimatorState, ctx: FilterStepContext) -> None:
    """What the next step must know of this one: the aided velocity's motion, and whether it was
    air-relative."""
    track_motion(s, ctx.inputs.time_s, ctx.velocity_aided())
    s.air_relative_velocity = ctx.drag_on or ctx.airspeed_on
