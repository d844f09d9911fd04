"""GIVEN/WHEN/THEN spec of the gravity / level aid (mav_ahrs/core/aid_sources/gravity.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from aid_harness import Harness, learns_mag_bias, mask_keeps

from mav_ahrs.core.aid_sources import gravity
from mav_ahrs.core.rotation import euler_to_quat, quat_to_dcm
from mav_ahrs.core.state import ACCEL_BIAS, ATT, ERROR_STATE_SIZE, MAG_BIAS

G = 9.80665


def _reads(roll: float, pitch: float) -> tuple[float, float, float]:
    """What a still accelerometer reads at this roll and pitch: -C^T g (body FRD, g down)."""
    f = -quat_to_dcm(euler_to_quat(roll, pitch, 0.3)).T @ np.array([0.0, 0.0, G])
    return (float(f[0]), float(f[1]), float(f[2]))


def test_given_a_level_estimate_when_the_truth_is_rolled_then_the_residual_is_h_times_the_error() -> None:
    """GIVEN a level nominal attitude (yaw 0.3 rad) WHEN the accelerometer reads a vehicle rolled by
    0.01 rad THEN the residual is H phi to first order, and the yaw column of H is zero (gravity says
    nothing of heading)."""
    q = euler_to_quat(0.0, 0.0, 0.3)
    obs = gravity.observe(q, (0.0, 0.0, 0.0), _reads(0.01, 0.0), G, 0.1)
    # a roll of the body is a rotation about the nose, (cos 0.3, sin 0.3, 0) in NED
    phi = 0.01 * np.array([math.cos(0.3), math.sin(0.3), 0.0])
    predicted = obs.jacobian[:, ATT] @ phi
    np.testing.assert_allclose(obs.residual, predicted, atol=G * 0.01**2)  # second order
    assert abs(obs.residual[1]) > 0.09  # g sin(0.01): the sample really differs
    assert np.all(obs.jacobian[:, ATT.start + 2] == 0.0)
    np.testing.assert_array_equal(obs.jacobian[:, ACCEL_BIAS], np.eye(3))


def test_given_a_still_vehicle_when_the_step_runs_then_it_fuses_without_the_hard_iron() -> None:
    """GIVEN a level, still vehicle WHEN the filter step asks the gravity control THEN the sample is
    fused, with a gain mask that keeps the hard iron out and everything else in."""
    h = Harness()
    assert h.s.gravity is not None
    h.s.gravity.step(h.ctx)
    status = h.s.status["gravity"]
    assert status.active and status.fused and status.fused_count == 1
    ((_, mask),) = h.fused
    assert not learns_mag_bias(mask)
    assert mask_keeps(mask) == set(range(ERROR_STATE_SIZE)) - set(range(MAG_BIAS.start, MAG_BIAS.stop))


def test_given_a_specific_force_off_gravity_when_the_step_runs_then_it_is_rejected_as_accelerating() -> None:
    """GIVEN |f| 1.5 m/s^2 above g (beyond gravity_norm_tolerance_m_s2) WHEN the step runs THEN the
    sample is rejected as "accelerating" before any gate, and nothing is fused."""
    h = Harness()
    assert h.s.gravity is not None
    tolerance = h.params.gravity_norm_tolerance_m_s2
    assert tolerance < 1.5
    h.step(100.0, mean_accel_m_s2=(0.0, 0.0, -(h.gravity + 1.5)))
    h.s.gravity.step(h.ctx)
    status = h.s.status["gravity"]
    assert status.rejected and status.reject_reason == "accelerating"
    assert h.fused == [] and h.gated == []


def test_given_the_aid_disabled_when_the_step_runs_then_it_is_inactive_and_says_so() -> None:
    """GIVEN enable_gravity_aid=False WHEN the step runs THEN the aid is inactive, rejected as
    "disabled", and nothing is fused."""
    h = Harness(dataclasses.replace(Harness().params, enable_gravity_aid=False))
    assert h.s.gravity is not None
    h.s.gravity.step(h.ctx)
    status = h.s.status["gravity"]
    assert not status.active and status.reject_reason == "disabled" and h.fused == []


def test_given_an_aided_velocity_that_accelerates_when_the_step_runs_then_the_noise_grows() -> None:
    """GIVEN GNSS in use and the aided velocity accelerating at 2 m/s^2 WHEN the step runs THEN the
    gate's noise is the sample noise plus (inflation x 2 m/s^2)^2, and R grows in proportion."""
    h = Harness()
    assert h.s.gravity is not None
    h.use_gnss()
    h.s.motion_accel_m_s2 = 2.0
    h.s.gravity.step(h.ctx)
    ((obs, _),) = h.fused
    p = h.params
    extra = (p.gravity_motion_inflation * 2.0) ** 2
    sample_var = p.gravity_noise_m_s2**2
    assert obs.gate_noise_variance is not None
    np.testing.assert_allclose(obs.gate_noise_variance, sample_var + extra)
    assert np.all(obs.noise_variance > extra)


def test_given_a_wrong_tilt_when_rejections_last_the_recovery_time_then_the_gate_opens_once() -> None:
    """GIVEN an estimate 20 deg off in roll with a confident P WHEN the still vehicle's samples are
    gated THEN they are rejected by the innovation gate until gravity_recovery_s have passed, and
    then fused (the tilt, not the vehicle, was wrong)."""
    h = Harness()
    assert h.s.gravity is not None
    h.s.nominal.quat_wxyz = euler_to_quat(math.radians(20.0), 0.0, 0.0)
    recovery = h.params.gravity_recovery_s
    t = 100.0
    h.s.gravity.step(h.step(t))
    assert h.s.status["gravity"].reject_reason == "innovation gate"
    h.s.gravity.step(h.step(t + 0.5 * recovery))
    assert h.s.status["gravity"].reject_reason == "innovation gate" and h.fused == []
    h.s.gravity.step(h.step(t + recovery + 0.1))
    assert h.s.status["gravity"].fused and len(h.fused) == 1


def _shaken(vehicle_model: str) -> tuple[Harness, list[float], int]:
    """A level body shaken north-south at 2 Hz, +/-5 m/s^2, for 10 s of 80 ms filter steps: the
    horizontal residuals of what the control fused, and how many steps it rejected as accelerating."""
    h = Harness(dataclasses.replace(Harness().params, vehicle_model=vehicle_model))
    assert h.s.gravity is not None
    g = h.gravity
    residuals, rejected = [], 0
    for k in range(125):
        t = 100.0 + 0.08 * k
        a_north = 5.0 * math.sin(2.0 * math.pi * 2.0 * t + 0.3)
        h.step(t, mean_accel_m_s2=(a_north, 0.0, -g))
        h.s.accel_ned_m_s2 = (a_north, 0.0, 0.0)  # what the strapdown says the interval did
        before = len(h.fused)
        h.s.gravity.step(h.ctx)
        if len(h.fused) > before:
            residuals.append(float(np.hypot(*h.fused[-1][0].residual[:2])))
        rejected += h.s.status["gravity"].reject_reason == "accelerating" and len(h.fused) == before
    return h, residuals, rejected


def test_given_a_shaken_hand_held_body_when_it_oscillates_then_the_ned_low_pass_cancels_the_motion() -> None:
    """GIVEN vehicle_model 'handheld' and no velocity aid WHEN the body is shaken at 2 Hz, +/-5 m/s^2
    (|f| off g by up to 1.2 m/s^2 at the peaks) THEN every step after the first seconds fuses the
    NED low-pass (gravity_lowpass_tau_s), whose horizontal residual is a fraction of the shaking;
    AND a vehicle ('other') keeps the interval mean: rejected at the peaks, the gate passing up to
    1.6 m/s^2 of the shaking between them as tilt (measured: 50 rejected, 30 fused)."""
    h, res, rejected = _shaken("handheld")
    assert h.s.gravity is not None and h.s.gravity.lowpassed_ned is not None
    assert rejected == 0 and len(res) == 125
    # the low-pass: 5 m/s^2 / (2 pi 2 Hz 3 s) = 0.13 m/s^2, plus what is left of its start
    assert max(res[100:]) < 0.4
    h_other, res_other, rejected_other = _shaken("other")
    assert h_other.s.gravity is not None and h_other.s.gravity.lowpassed_ned is None
    assert rejected_other > 20 and max(res_other) > 1.0
