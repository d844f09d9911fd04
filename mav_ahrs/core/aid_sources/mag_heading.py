"""Magnetic heading aid: tilt-compensated heading (the paper's eq. 4) with hard-iron states.

Fusion: the calibrated field m = m_meas - b_m is levelled with the filter's roll and pitch,
m_h = Ry(pitch) Rx(roll) m, and heading is psi_m = atan2(-m_h,y, m_h,x) + declination (eq. 4:
psi = -arctan(h_y / h_x), written with atan2 for all quadrants). Residual = wrap(psi_m - psi).
Jacobian: d psi / d phi = [tan(pitch) cos(psi), tan(pitch) sin(psi), 1] for a NED-frame attitude
error, and d residual / d b_m = [m_h,y, -m_h,x, 0] Ry Rx / |m_h,xy|^2.

Control: rejected when the field norm or inclination differs from the reference (a disturbance,
not the earth's field), when pitch is too steep for a heading, or by the gate; heading then runs
on the gyro (HEADING_GYRO_ONLY after a while, MAG_DISTURBED now). The hard-iron states learn only
while the vehicle rotates enough to make them observable; otherwise their gain rows are zeroed,
so a steady heading error cannot be absorbed into a fake offset.

The reference is learned, not fixed: the WMM (or the field measured at alignment) is only its prior.
While the filter trusts its tilt, accepted samples pull the reference toward what the compass
really reads (a calibrated compass that reads 13 % low, a dip 6 deg off the model). A field that
departs from the reference is a disturbance, but only for a bounded time: a candidate reference
follows the samples, and once it has held steady for ``mag_reference_new_s`` (the first time:
``mag_reference_first_s``) it becomes the reference (as VQF's magnetic disturbance rejection does).
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.kalman import GateRecovery, Observation
from mav_ahrs.core.latency import LagEstimator
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import Quat, Vec3, quat_rotate, quat_to_euler, wrap_pi
from mav_ahrs.core.state import ATT, ERROR_STATE_SIZE, MAG_BIAS

MAX_PITCH_FOR_HEADING_RAD = math.radians(75.0)


def level_matrix(roll: float, pitch: float) -> np.ndarray:
    """C_b^h = Ry(pitch) Rx(roll): body -> heading frame (level, x along the nose's heading)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


def tilt_compensated_heading(mag_body: Vec3, roll: float, pitch: float) -> float:
    """Eq. 4: magnetic heading (rad) from a calibrated body-frame field and roll, pitch."""
    m_h = level_matrix(roll, pitch) @ np.asarray(mag_body)
    return math.atan2(-m_h[1], m_h[0])


def observe(
    quat_wxyz: Quat,
    mag_meas_gauss: Vec3,
    mag_bias_gauss: Vec3,
    declination_rad: float,
    noise_var: float,
    gate_noise_var: float | None = None,
    yaw_rate_rad_s: float = 0.0,
    age_s: float = 0.0,
    soft_iron: np.ndarray | None = None,
) -> Observation:
    """``age_s``: how long before the current state the field was sensed (the sample's wait for the
    filter step plus the sensor's latency); the heading is compared with the yaw of that time,
    taken back at ``yaw_rate_rad_s``. ``soft_iron``: S of the learned correction m = S (u - b)
    (mav_ahrs.core.mag_learner); None is S = I."""
    roll, pitch, yaw = quat_to_euler(quat_wxyz)
    c_bh = level_matrix(roll, pitch)
    m = np.asarray(mag_meas_gauss) - np.asarray(mag_bias_gauss)
    if soft_iron is not None:
        m = soft_iron @ m
        c_bh_b = c_bh @ soft_iron  # d m_h / d(-b)
    else:
        c_bh_b = c_bh
    m_h = c_bh @ m
    horizontal_sq = float(m_h[0] ** 2 + m_h[1] ** 2)
    heading = math.atan2(-m_h[1], m_h[0]) + declination_rad
    residual = wrap_pi(heading - (yaw - yaw_rate_rad_s * age_s))
    h = np.zeros((1, ERROR_STATE_SIZE))
    tan_pitch = math.tan(pitch)
    h[0, ATT] = [tan_pitch * math.cos(yaw), tan_pitch * math.sin(yaw), 1.0]
    h[0, MAG_BIAS] = np.array([m_h[1], -m_h[0], 0.0]) @ c_bh_b / max(horizontal_sq, 1e-12)
    return Observation(
        residual=np.array([residual]),
        jacobian=h,
        noise_variance=np.array([noise_var]),
        gate_noise_variance=None if gate_noise_var is None else np.array([gate_noise_var]),
        extra={"heading_rad": heading, "horizontal_gauss": math.sqrt(horizontal_sq)},
    )


def field_norm_and_inclination(quat_wxyz: Quat, mag_corrected_gauss: Vec3) -> tuple[float, float]:
    """|m| and inclination (rad, down positive) of a calibrated field resolved in NED."""
    mn, me, md = quat_rotate(quat_wxyz, mag_corrected_gauss)
    horizontal = math.hypot(mn, me)
    return math.sqrt(horizontal * horizontal + md * md), math.atan2(md, horizontal)


class MagHeadingControl:
    """Start / reject / recover policy for the magnetic heading, and hard-iron observability."""

    def __init__(self, params: EstimatorParams) -> None:
        self.gate = GateRecovery(params.mag_gate_sigma, recovery_s=10.0)
        self.noise_var = params.mag_heading_noise_rad**2
        self.norm_tolerance = params.mag_norm_tolerance
        self.inclination_tolerance_rad = math.radians(params.mag_inclination_tolerance_deg)
        self.learn_min_rate_rad_s = params.mag_bias_learn_min_rate_rad_s
        self.delay = LagEstimator(params.mag_delay_s, max_s=0.3)
        self.reference_norm_gauss: float | None = None
        self.reference_inclination_rad: float | None = None
        self.rotation_rate_lp_rad_s = 0.0
        self.learn_tau_s = params.mag_reference_learn_s
        self.new_reference_s = params.mag_reference_new_s
        self.first_reference_s = params.mag_reference_first_s
        self.reference_confirmed = False  # a reference has been accepted from the data once
        self.reference_changes = 0
        self._candidate: tuple[float, float] | None = None
        self._candidate_since_s = 0.0
        self._last_t_s: float | None = None

    def set_reference(self, norm_gauss: float, inclination_rad: float) -> None:
        self.reference_norm_gauss = norm_gauss
        self.reference_inclination_rad = inclination_rad

    def _off(self, norm: float, inclination: float, ref: tuple[float | None, float | None]) -> str:
        ref_norm, ref_incl = ref
        if ref_norm is not None and abs(norm / ref_norm - 1.0) > self.norm_tolerance:
            return "field norm off reference"
        if ref_incl is not None and abs(inclination - ref_incl) > self.inclination_tolerance_rad:
            return "inclination off reference"
        return ""

    def precheck(
        self,
        quat_wxyz: Quat,
        corrected_gauss: Vec3,
        pitch_rad: float,
        time_s: float = 0.0,
        tilt_trusted: bool = True,
    ) -> str:
        """Empty if usable, else why not. Learns the reference from usable samples (see the docstring)."""
        if abs(pitch_rad) > MAX_PITCH_FOR_HEADING_RAD:
            return "pitch too steep for heading"
        norm, inclination = field_norm_and_inclination(quat_wxyz, corrected_gauss)
        dt = 0.0 if self._last_t_s is None else max(0.0, time_s - self._last_t_s)
        self._last_t_s = time_s
        cand = self._candidate
        if cand is None or self._off(norm, inclination, cand):
            self._candidate, self._candidate_since_s = (norm, inclination), time_s
        else:
            a = min(1.0, dt / 2.0)
            self._candidate = (cand[0] + a * (norm - cand[0]), cand[1] + a * (inclination - cand[1]))
        reason = self._off(norm, inclination, (self.reference_norm_gauss, self.reference_inclination_rad))
        if not reason:
            ref_norm, ref_incl = self.reference_norm_gauss, self.reference_inclination_rad
            if tilt_trusted and ref_norm is not None and ref_incl is not None:
                a = min(1.0, dt / self.learn_tau_s)
                self.reference_norm_gauss = ref_norm + a * (norm - ref_norm)
                self.reference_inclination_rad = ref_incl + a * (inclination - ref_incl)
            return ""
        hold_s = self.new_reference_s if self.reference_confirmed else self.first_reference_s
        if tilt_trusted and self._candidate is not None and time_s - self._candidate_since_s >= hold_s:
            # A lasting change (another site, a new installation, a model that is off): adopt it.
            self.reference_norm_gauss, self.reference_inclination_rad = self._candidate
            self.reference_confirmed = True
            self.reference_changes += 1
            return ""
        return reason

    def learn_delay(self, t_s: float, residual_rad: float, yaw_rate_rad_s: float, used_lag_s: float) -> None:
        """Scores the compass lags (mav_ahrs.core.latency) while turning: the heading residual grows
        by the yaw rate per second of lag."""
        if abs(yaw_rate_rad_s) < 0.05:
            return

        def residual_at(lag: float) -> float:
            return residual_rad + yaw_rate_rad_s * (lag - used_lag_s)

        self.delay.update(t_s, residual_at, self.noise_var)

    def confirm(self) -> None:
        """A sample was fused against the reference: it now stands on data, not on the prior alone."""
        self.reference_confirmed = True

    def update_rotation_rate(self, yaw_rate_rad_s: float, dt_s: float, tau_s: float = 5.0) -> None:
        alpha = min(1.0, dt_s / tau_s)
        self.rotation_rate_lp_rad_s += alpha * (abs(yaw_rate_rad_s) - self.rotation_rate_lp_rad_s)

    @property
    def bias_observable(self) -> bool:
        return self.rotation_rate_lp_rad_s >= self.learn_min_rate_rad_s
