"""One gate and one status record for every measurement, and the Joseph-form update.

Test ratio (per component) = innovation^2 / (gate^2 * S): above 1 the sample is rejected
(PX4 EKF2's EstimatorAidSource convention), so the same number reads the same for every aid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mav_ahrs.core.kernels import Kernels
from mav_ahrs.core.rotation import FloatArray
from mav_ahrs.core.state import ERROR_STATE_SIZE

_NO_MASK = np.ones(ERROR_STATE_SIZE)


@dataclass(slots=True)
class AidStatus:
    """Status of one aid source after its latest observation."""

    name: str
    innovation: tuple[float, ...] = ()
    innovation_variance: tuple[float, ...] = ()
    test_ratio: float = 0.0
    fused: bool = False
    rejected: bool = False
    reject_reason: str = ""
    time_last_fused_s: float | None = None
    fused_count: int = 0
    rejected_count: int = 0
    active: bool = False
    """Control has started this source (data present and usable)."""

    def snapshot(self) -> AidStatus:
        """A copy (every field is immutable), field by field: copy.copy is several times slower."""
        return AidStatus(
            self.name, self.innovation, self.innovation_variance, self.test_ratio, self.fused,
            self.rejected, self.reject_reason, self.time_last_fused_s, self.fused_count,
            self.rejected_count, self.active,
        )  # fmt: skip


@dataclass(slots=True)
class Observation:
    """A linearised measurement: residual = z - h(x_nominal) ~ H dx + noise(R)."""

    residual: FloatArray
    jacobian: FloatArray  # (m, ERROR_STATE_SIZE)
    noise_variance: FloatArray  # (m,) diagonal R used for the update
    extra: dict[str, float] = field(default_factory=dict)
    gate_noise_variance: FloatArray | None = None
    """Per-sample noise for the gate when R is inflated for time-correlated errors (None: R)."""


def gate(
    obs: Observation, covariance: FloatArray, gate_sigma: float, *, kernels: Kernels
) -> tuple[FloatArray, FloatArray, float]:
    """Innovation covariance S (for the update), per-component test ratios and their max.

    The ratios use the per-sample noise: inflating R for correlated errors must not widen the gate.
    """
    gate_var = obs.noise_variance if obs.gate_noise_variance is None else obs.gate_noise_variance
    s, ratios = kernels.innovation(
        covariance, obs.jacobian, obs.noise_variance, gate_var, obs.residual, float(gate_sigma)
    )
    return s, ratios, float(ratios.max())


def correlated_noise_variance(sigma: float, correlation_s: float, interval_s: float) -> float:
    """R for one of a stream of samples whose errors stay correlated for ``correlation_s``.

    Fusing every sample as if independent would shrink P by sqrt(rate * correlation) too much
    (an overconfident heading or tilt). Scaling R by correlation / interval gives the stream the
    weight of one independent sample per correlation time.
    """
    return sigma * sigma * max(1.0, correlation_s / max(interval_s, 1e-6))


def record(status: AidStatus, obs: Observation, s: FloatArray, test_ratio: float) -> None:
    status.innovation = tuple(obs.residual.tolist())
    status.innovation_variance = tuple(s.diagonal().tolist())
    status.test_ratio = test_ratio


def reject(status: AidStatus, reason: str) -> None:
    status.fused = False
    status.rejected = True
    status.reject_reason = reason
    status.rejected_count += 1


def joseph_update(
    covariance: FloatArray,
    obs: Observation,
    s: FloatArray,
    gain_mask: FloatArray | None = None,
    *,
    kernels: Kernels,
) -> FloatArray:
    """Kalman update of ``covariance`` in place (Joseph form); returns the error-state estimate dx.

    ``gain_mask`` (0/1 per state) zeroes the gain rows of states that must not learn from this
    measurement (unobservable now). The Joseph form keeps P correct for such a suboptimal gain.
    """
    mask = _NO_MASK if gain_mask is None else gain_mask
    return kernels.joseph(covariance, obs.jacobian, s, obs.noise_variance, obs.residual, mask)


def accept(status: AidStatus, time_s: float) -> None:
    status.fused = True
    status.rejected = False
    status.reject_reason = ""
    status.time_last_fused_s = time_s
    status.fused_count += 1


class GateRecovery:
    """Opens a gate once rejections have lasted ``recovery_s``: the state, not the sensor, is wrong."""

    def __init__(self, gate_sigma: float, recovery_s: float) -> None:
        self.gate_sigma = gate_sigma
        self.recovery_s = recovery_s
        self.first_reject_s: float | None = None

    def gate_for(self, time_s: float) -> float:
        if self.first_reject_s is not None and time_s - self.first_reject_s > self.recovery_s:
            return float("inf")
        return self.gate_sigma

    def after_gate(self, passed: bool, time_s: float) -> None:
        if passed:
            self.first_reject_s = None
        elif self.first_reject_s is None:
            self.first_reject_s = time_s
