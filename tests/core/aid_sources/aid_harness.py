"""One filter step over a real estimator state, for the aid-source specs: the controls run against
the production FilterStepContext, and every fusion it makes is recorded (observation and gain mask)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mav_ahrs.core import kernels
from mav_ahrs.core.aid_sources.context import StepInputs
from mav_ahrs.core.earth import local_earth
from mav_ahrs.core.estimator_state import EstimatorState
from mav_ahrs.core.initialisation import fresh_state
from mav_ahrs.core.kalman import Observation
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.rotation import Vec3
from mav_ahrs.core.state import ERROR_STATE_SIZE, MAG_BIAS
from mav_ahrs.core.step_context import FilterStepContext

SITE = {"latitude_deg": 47.0, "longitude_deg": 8.0, "altitude_m": 400.0}
# A settled filter: 1 m, 0.1 m/s, ~0.6 deg tilt, ~3 deg yaw, small biases, 10 mG hard iron.
SETTLED_SIGMAS = (
    [1.0] * 3 + [0.1] * 3 + [0.01, 0.01, 0.05] + [1e-4] * 3 + [0.02] * 3 + [0.002] + [0.009] + [0.01] * 3
    + [0.1] * 2
)  # position, velocity, attitude, gyro bias, accel bias, z gyro scale, declination, hard iron, wind shear
assert len(SETTLED_SIGMAS) == ERROR_STATE_SIZE


class Harness:
    """An aligned estimator state at ``t_s`` and the context of a filter step on it."""

    def __init__(self, params: EstimatorParams | None = None, t_s: float = 100.0) -> None:
        self.params = params if params is not None else EstimatorParams(**SITE)
        s: EstimatorState = fresh_state(self.params, Coefficients.from_params(self.params), "other", None)
        x = s.nominal
        s.aligned = True
        s.imu_time_s = t_s
        s.origin_lat_rad, s.origin_lon_rad = x.latitude_rad, x.longitude_rad
        s.earth = local_earth(x.latitude_rad, x.height_m, True)
        s.filt.covariance = np.diag(np.square(SETTLED_SIGMAS))
        self.s = s
        self.fused: list[tuple[Observation, Any]] = []  # (observation, gain mask) of every fusion
        self.gated: list[Observation] = []
        self.ctx = self.step(t_s)

    @property
    def gravity(self) -> float:
        assert self.s.earth is not None
        return self.s.earth.gravity_m_s2

    def step(
        self,
        t_s: float,
        mean_accel_m_s2: Vec3 | None = None,
        yaw_rate_rad_s: float = 0.0,
        interval_s: float = 0.08,
    ) -> FilterStepContext:
        """The context of a filter step at ``t_s`` (at rest, level, unless told)."""
        self.s.imu_time_s = t_s
        accel = mean_accel_m_s2 if mean_accel_m_s2 is not None else (0.0, 0.0, -self.gravity)
        ctx = FilterStepContext(
            self.s, self.params, kernels.NUMPY, StepInputs(t_s, interval_s, accel, yaw_rate_rad_s)
        )
        real_fuse, real_gate = ctx.fuse, ctx.gate

        def fuse(obs: Observation, sm: Any, mask: Any) -> None:
            self.fused.append((obs, mask))
            real_fuse(obs, sm, mask)

        def gate(status: Any, obs: Observation, gate_sigma: float) -> Any:
            self.gated.append(obs)
            return real_gate(status, obs, gate_sigma)

        ctx.fuse = fuse  # type: ignore[method-assign]
        ctx.gate = gate  # type: ignore[method-assign]
        self.ctx = ctx
        return ctx

    def use_gnss(self) -> None:
        """GNSS counts as in use: a fix was fused at this step's time."""
        self.s.status["gnss"].time_last_fused_s = self.s.imu_time_s


def learns_mag_bias(mask: Any) -> bool:
    """Whether a gain mask lets the hard-iron states learn (None: every state does)."""
    return mask is None or bool(np.all(np.asarray(mask)[MAG_BIAS] == 1.0))


def mask_keeps(mask: Any) -> set[int]:
    """The states a gain mask lets learn."""
    if mask is None:
        return set(range(ERROR_STATE_SIZE))
    return {i for i in range(ERROR_STATE_SIZE) if mask[i] == 1.0}


def deg(x: float) -> float:
    return math.degrees(x)
