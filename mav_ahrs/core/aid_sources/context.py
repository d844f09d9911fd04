"""What an aid source's control sees of the filter at a filter step: a narrow, explicit view.

The estimator makes one :class:`AidContext` per filter step and asks each source in turn; a control
decides start, stop, reset and rejection, and which states may learn from it (the gain mask), and
uses the context to gate, fuse and reset. Controls keep their own memory (timers, learned lags) in
themselves, never the context: the context is of one step only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mav_ahrs.core.earth import LocalEarth
from mav_ahrs.core.kalman import AidStatus, GateRecovery, Observation
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray, Vec3
from mav_ahrs.core.state import ATT, DECLINATION, ERROR_STATE_SIZE, MAG_BIAS, WIND_SHEAR, NominalState


@dataclass(frozen=True, slots=True)
class StepInputs:
    """The IMU's summary of the filter interval that just ended."""

    time_s: float  # the IMU time of the step
    interval_s: float
    mean_accel_m_s2: Vec3  # body specific force, mean over the interval (bias not removed)
    yaw_rate_rad_s: float  # NED yaw rate, mean over the interval (bias-corrected gyro)
    mean_rate_sq: float = 0.0  # |body rate|^2, mean over the interval (bias-corrected gyro)


class AidContext(Protocol):
    """The filter as an aid source's control may use it during one filter step."""

    @property
    def inputs(self) -> StepInputs: ...

    @property
    def params(self) -> EstimatorParams: ...

    @property
    def nominal(self) -> NominalState: ...

    @property
    def earth(self) -> LocalEarth: ...

    @property
    def covariance(self) -> FloatArray:
        """P, changed in place by the fusions (a heading turn replaces it: read it again after)."""
        ...

    @property
    def counters(self) -> dict[str, int]: ...

    @property
    def declination_rad(self) -> float:
        """The WMM's (or configured) declination plus the correction learned in flight."""
        ...

    @property
    def wmm_field(self) -> tuple[float, float] | None:
        """The WMM's field strength (gauss) and inclination (rad) at the site, if known."""
        ...

    @property
    def origin_rad(self) -> tuple[float, float]:
        """Latitude and longitude of the horizontal origin (the power-on position)."""
        ...

    @property
    def accel_ned_m_s2(self) -> Vec3:
        """Mean NED acceleration over the interval, gravity removed."""
        ...

    @property
    def motion_accel_m_s2(self) -> float:
        """Low-passed horizontal acceleration of the aided velocity."""
        ...

    drag_on: bool  # set by the drag control: the rotor-drag aid carries the velocity this step
    airspeed_on: bool  # set by the airspeed control: airspeed and sideslip carry the velocity

    def status(self, name: str) -> AidStatus: ...

    def gnss_in_use(self) -> bool: ...

    @property
    def velocity_was_air_relative(self) -> bool:
        """The last step's velocity came from the drag or airspeed aid (the air's, not the ground's)."""
        ...

    def velocity_aided(self) -> bool: ...

    def attitude_sigmas(self) -> tuple[float, float, float]:
        """Roll, pitch, yaw 1-sigma of P as fused so far in this step."""
        ...

    def gate(self, status: AidStatus, obs: Observation, gate_sigma: float) -> tuple[FloatArray, float]:
        """S and the largest test ratio of ``obs``, recorded in ``status``; nothing is fused."""
        ...

    def fuse(self, obs: Observation, s: FloatArray, mask: FloatArray | None) -> None:
        """Joseph update with gain ``mask`` (None: all states) and injection of the correction."""
        ...

    def gate_and_fuse(
        self, status: AidStatus, obs: Observation, gate_rec: GateRecovery, mask: FloatArray | None
    ) -> bool:
        """Gate (with recovery), record, and fuse if it passes; True if fused."""
        ...

    def fuse_unconditionally(self, obs: Observation) -> None: ...

    def reset_states(self, states: slice, variance: float) -> None:
        """Forget the correlations of ``states``: zero their rows and columns, ``variance`` on the
        diagonal."""
        ...

    def turn_heading(self, turn_rad: float) -> None: ...

    def covariance_changed(self) -> None:
        """P was edited directly: the cached sigmas are stale."""
        ...

    def set_power_on_height(self, height_m: float) -> None: ...


def gain_mask(keep: list[slice]) -> FloatArray:
    """1 on the states that may learn from a measurement, 0 elsewhere."""
    m = np.zeros(ERROR_STATE_SIZE)
    for sl in keep:
        m[sl] = 1.0
    return m


# Hard iron learns only from the magnetometer, and only while observable; other aids would
# otherwise move it through its correlation with heading.
MASK_NO_MAG_BIAS = gain_mask([slice(0, MAG_BIAS.start), WIND_SHEAR])
# Nor the yaw (and the declination, which only the yaw can tell), for an aid that cannot tell it (a
# vehicle-model aid: its reading is the same for the whole flight turned about the local down axis).
MASK_NO_YAW = MASK_NO_MAG_BIAS.copy()
MASK_NO_YAW[ATT.start + 2] = 0.0
MASK_NO_YAW[DECLINATION] = 0.0
