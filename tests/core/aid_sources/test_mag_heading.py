"""GIVEN/WHEN/THEN spec of the magnetic heading aid (mav_ahrs/core/aid_sources/mag_heading.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from aid_harness import Harness, learns_mag_bias

from mav_ahrs.core.aid_sources import mag_heading
from mav_ahrs.core.rotation import (
    Quat,
    Vec3,
    euler_to_quat,
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
)
from mav_ahrs.core.state import ATT, MAG_BIAS


def _reads(q_true: Quat, declination_rad: float, field_gauss: float, inclination_rad: float) -> Vec3:
    """What a compass without iron reads in the body of a vehicle at attitude ``q_true``."""
    horizontal = field_gauss * math.cos(inclination_rad)
    ned = (horizontal * math.cos(declination_rad), horizontal * math.sin(declination_rad),
           field_gauss * math.sin(inclination_rad))  # fmt: skip
    return quat_rotate(quat_conjugate(q_true), ned)


def _site_field(h: Harness) -> tuple[float, float]:
    assert h.s.mag is not None
    norm, incl = h.s.mag.reference_norm_gauss, h.s.mag.reference_inclination_rad
    assert norm is not None and incl is not None
    return norm, incl


def _sample(
    h: Harness, yaw_deg: float = 0.0, pitch_deg: float = 0.0, scale: float = 1.0
) -> tuple[float, Vec3]:
    norm, incl = _site_field(h)
    q = euler_to_quat(0.0, math.radians(pitch_deg), math.radians(yaw_deg))
    return 99.98, _reads(q, h.s.declination_rad, scale * norm, incl)


def test_given_a_vehicle_yawed_10_deg_when_the_estimate_says_0_then_the_residual_is_10_deg() -> None:
    """GIVEN a level estimate at yaw 0 and 3 deg of declination WHEN the compass reads the field of a
    vehicle yawed 10 deg THEN the residual is +10 deg, and an error about down moves it one for one."""
    decl = math.radians(3.0)
    m = _reads(euler_to_quat(0.0, 0.0, math.radians(10.0)), decl, 0.5, math.radians(60.0))
    obs = mag_heading.observe(euler_to_quat(0.0, 0.0, 0.0), m, (0.0, 0.0, 0.0), decl, 0.01)
    assert math.degrees(obs.residual[0]) == pytest.approx(10.0, abs=1e-9)
    assert obs.jacobian[0, ATT.start + 2] == 1.0


def test_given_a_tilted_vehicle_when_the_heading_is_tilt_compensated_then_it_is_the_yaw() -> None:
    """GIVEN a vehicle rolled 20 deg, pitched -15 deg, yawed 130 deg WHEN eq. 4 levels its compass with
    that roll and pitch THEN the magnetic heading is 130 deg (no declination)."""
    q = euler_to_quat(math.radians(20.0), math.radians(-15.0), math.radians(130.0))
    m = _reads(q, 0.0, 0.5, math.radians(65.0))
    heading = mag_heading.tilt_compensated_heading(m, math.radians(20.0), math.radians(-15.0))
    assert math.degrees(heading) == pytest.approx(130.0, abs=1e-9)


def test_given_no_rotation_when_a_good_sample_is_fused_then_the_hard_iron_gets_no_gain() -> None:
    """GIVEN a still vehicle (the hard iron unobservable) WHEN a sample agreeing with the reference comes
    THEN it is fused with the hard iron masked out (a Schmidt consider state), and the reference is
    confirmed by data."""
    h = Harness()
    assert h.s.mag is not None and not h.s.mag.bias_observable
    h.s.mag.step(h.ctx, _sample(h))
    assert h.s.status["mag_heading"].fused and h.s.mag.reference_confirmed
    ((_, mask),) = h.fused
    assert not learns_mag_bias(mask) and mask[ATT.start + 2] == 1.0


def test_given_a_turning_vehicle_when_a_good_sample_is_fused_then_the_hard_iron_learns() -> None:
    """GIVEN a vehicle that has been turning faster than mag_bias_learn_min_rate_rad_s WHEN a sample is
    fused THEN no state is masked out."""
    h = Harness()
    assert h.s.mag is not None
    for _ in range(200):
        h.s.mag.update_rotation_rate(0.5, 0.08)
    assert h.s.mag.bias_observable
    h.s.mag.step(h.ctx, _sample(h))
    ((_, mask),) = h.fused
    assert mask is None


@pytest.mark.parametrize(
    ("scale", "pitch_deg", "reason"),
    [(1.3, 0.0, "field norm off reference"), (1.0, 80.0, "pitch too steep for heading")],
)
def test_given_a_disturbed_field_or_a_steep_pitch_when_the_step_runs_then_it_is_rejected(
    scale: float, pitch_deg: float, reason: str
) -> None:
    """GIVEN a field 30 % stronger than the reference, or a pitch beyond 75 deg, WHEN the step runs THEN
    the sample is rejected for that reason before any gate, and nothing is fused."""
    h = Harness()
    assert h.s.mag is not None
    h.s.nominal.quat_wxyz = euler_to_quat(0.0, math.radians(pitch_deg), 0.0)
    h.s.mag.step(h.ctx, _sample(h, pitch_deg=pitch_deg, scale=scale))
    status = h.s.status["mag_heading"]
    assert status.rejected and status.reject_reason == reason and h.gated == []


def test_given_the_aid_disabled_when_a_sample_comes_then_it_is_inactive_and_says_so() -> None:
    """GIVEN enable_mag_aid=False WHEN a sample comes THEN the aid is inactive, rejected as "disabled"."""
    h = Harness(dataclasses.replace(Harness().params, enable_mag_aid=False))
    assert h.s.mag is not None
    h.s.mag.step(h.ctx, _sample(h))
    status = h.s.status["mag_heading"]
    assert not status.active and status.reject_reason == "disabled" and h.fused == []


def test_given_a_confident_yaw_when_the_compass_says_90_deg_more_then_the_gate_refuses_it() -> None:
    """GIVEN a yaw sigma of ~3 deg WHEN a (clean) sample of a vehicle yawed 90 deg comes THEN it is
    rejected by the innovation gate and the yaw does not move."""
    h = Harness()
    assert h.s.mag is not None
    q = h.s.nominal.quat_wxyz
    h.s.mag.last_fused_input_s = 99.9  # a stream at 10 Hz: R is not widened for a first sample
    h.s.mag.step(h.ctx, _sample(h, yaw_deg=90.0))
    status = h.s.status["mag_heading"]
    assert status.rejected and status.reject_reason == "innovation gate" and h.s.nominal.quat_wxyz == q


def test_given_a_reference_far_off_the_wmm_when_samples_come_then_the_hard_iron_is_suspected_once() -> None:
    """GIVEN a field reference 40 % stronger than the WMM's (beyond mag_hard_iron_suspect_fraction)
    and no accepted learner fit WHEN two samples agreeing with that reference come THEN both are
    refused ("hard iron unknown"), and once only the hard iron's P is reset to the difference squared,
    uncorrelated, and the yaw variance grows to at least the heading error that hard iron can make."""
    h = Harness()
    mag = h.s.mag
    assert mag is not None and h.s.wmm_field is not None
    wmm_norm, wmm_incl = h.s.wmm_field
    mag.set_reference(1.4 * wmm_norm, wmm_incl)
    cov = h.s.filt.covariance
    cov[MAG_BIAS.start, ATT.start + 2] = cov[ATT.start + 2, MAG_BIAS.start] = 1e-4
    for t in (99.98, 100.06):
        mag.step(h.step(t + 0.02), (t, _sample(h)[1]))
        status = h.s.status["mag_heading"]
        assert status.rejected and status.reject_reason == "hard iron unknown (field off the WMM)"
    assert h.s.counters["mag_hard_iron_suspect"] == 1
    off = 0.4 * wmm_norm
    np.testing.assert_allclose(np.diag(cov)[MAG_BIAS], off * off, rtol=1e-9)
    assert cov[MAG_BIAS.start, ATT.start + 2] == 0.0
    yaw_sigma_min = math.asin(off / (wmm_norm * math.cos(wmm_incl)))
    assert cov[ATT.start + 2, ATT.start + 2] >= yaw_sigma_min**2 > 0.05**2
    assert h.fused == []


def test_given_a_horizontal_field_far_below_the_wmms_when_samples_come_then_the_heading_is_unknown() -> None:
    """GIVEN a field reference of the WMM's strength whose horizontal part is 40 % of the WMM's (ArduPilot
    SITL's uncompensated hard iron at Helsinki reads 43 %: the norm test alone passes it) WHEN a sample
    comes THEN it is refused ("hard iron unknown"), the hard iron's P is reset to the squared distance
    between the two fields, and the yaw variance to (pi/2)^2: a hard iron of at least 0.6 H on a
    field read as 0.4 H can turn the heading by any angle."""
    h = Harness()
    mag = h.s.mag
    assert mag is not None and h.s.wmm_field is not None
    wmm_norm, wmm_incl = h.s.wmm_field
    wmm_h, wmm_v = wmm_norm * math.cos(wmm_incl), wmm_norm * math.sin(wmm_incl)
    ref_incl = math.acos(0.4 * math.cos(wmm_incl))
    mag.set_reference(wmm_norm, ref_incl)
    mag.step(h.step(100.0), (99.98, _sample(h)[1]))
    status = h.s.status["mag_heading"]
    assert status.rejected and status.reject_reason == "hard iron unknown (field off the WMM)"
    assert h.s.counters["mag_hard_iron_suspect"] == 1
    cov = h.s.filt.covariance
    least_sq = (0.4 * wmm_h - wmm_h) ** 2 + (wmm_norm * math.sin(ref_incl) - wmm_v) ** 2
    np.testing.assert_allclose(np.diag(cov)[MAG_BIAS], least_sq, rtol=1e-9)
    assert cov[ATT.start + 2, ATT.start + 2] == pytest.approx((math.pi / 2.0) ** 2)
    assert h.fused == []


def test_given_a_dip_6_deg_off_the_wmms_when_samples_come_then_no_hard_iron_is_suspected() -> None:
    """GIVEN a field reference of the WMM's strength whose dip is 6 deg steeper than the WMM's 63 deg
    (the real Pixhawk log's dip is 6 deg off; here that puts the horizontal field 21 % below the WMM's,
    within mag_hard_iron_suspect_horizontal_fraction) WHEN a sample comes THEN no hard iron is
    suspected."""
    h = Harness()
    mag = h.s.mag
    assert mag is not None and h.s.wmm_field is not None
    wmm_norm, wmm_incl = h.s.wmm_field
    mag.set_reference(wmm_norm, wmm_incl + math.radians(6.0))
    mag.step(h.step(100.0), (99.98, _sample(h)[1]))
    assert h.s.counters["mag_hard_iron_suspect"] == 0
    assert h.s.status["mag_heading"].reject_reason != "hard iron unknown (field off the WMM)"


@pytest.mark.parametrize(("yaw_sigma_deg", "reset"), [(90.0, True), (10.0, False)])
def test_given_a_learned_fit_when_the_yaw_is_unknown_then_the_heading_is_reset_to_the_compass(
    yaw_sigma_deg: float, reset: bool
) -> None:
    """GIVEN a level vehicle whose estimate says yaw 0 while the compass reads yaw 20 deg, and a yaw
    sigma of 90 deg (unknown: beyond heading_valid_sigma_rad) or 10 deg WHEN the learner's fit is taken
    THEN with the unknown yaw the heading is reset to the compass's, its variance to what the fit gives,
    although 20 deg is within 3 sigma; with the known one (20 < 3 x 10 deg) it is left to the fusion."""
    h = Harness()
    mag = h.s.mag
    assert mag is not None and mag.learner is not None
    a = ATT.start + 2
    h.s.filt.covariance[a, a] = math.radians(yaw_sigma_deg) ** 2
    _, m = _sample(h, yaw_deg=20.0)
    norm, incl = _site_field(h)
    fit = (np.zeros(3), np.eye(3), np.eye(3) * 1e-6)
    mag._take_fit(h.ctx, mag.learner, m, fit, 0.0, norm * math.cos(incl))
    _, _, yaw = quat_to_euler(h.s.nominal.quat_wxyz)
    if reset:
        assert math.degrees(yaw) == pytest.approx(20.0, abs=1e-6)
        heading_var = (1e-3 / (norm * math.cos(incl))) ** 2 + h.params.mag_heading_noise_rad**2
        assert h.s.filt.covariance[a, a] == pytest.approx(heading_var, rel=1e-9)
        assert h.s.counters["mag_learner_yaw_resets"] == 1
    else:
        assert yaw == pytest.approx(0.0, abs=1e-12)
        assert h.s.counters["mag_learner_yaw_resets"] == 0


@pytest.mark.parametrize("rpy_deg", [(0.0, 0.0, 30.0), (12.0, -8.0, 130.0), (-25.0, 30.0, -70.0)])
def test_given_a_tilt_error_when_the_heading_is_tilt_compensated_then_the_jacobian_carries_the_dip(
    rpy_deg: tuple[float, float, float],
) -> None:
    # GIVEN a compass in a 0.5 G field dipping 64 deg, and a nominal attitude
    q_nom = euler_to_quat(*(math.radians(a) for a in rpy_deg))
    declination, inclination = math.radians(7.0), math.radians(64.0)
    h = mag_heading.observe(q_nom, _reads(q_nom, declination, 0.5, inclination), (0.0, 0.0, 0.0),
                            declination, 1e-4).jacobian[0, ATT]  # fmt: skip
    eps = 1e-6
    for i in range(3):
        # WHEN the true attitude is off by a small rotation about NED axis i (C = Exp(phi) C_nom)
        phi = [0.0, 0.0, 0.0]
        phi[i] = eps
        q_true = quat_multiply(quat_from_rotvec(*phi), q_nom)
        obs = mag_heading.observe(q_nom, _reads(q_true, declination, 0.5, inclination), (0.0, 0.0, 0.0),
                                  declination, 1e-4)  # fmt: skip
        # THEN the residual moves as H says: a tilt error leaks in through tan(dip), not tan(pitch)
        assert math.isclose(obs.residual[0] / eps, h[i], abs_tol=1e-4), (i, obs.residual[0] / eps, h[i])
    assert math.isclose(math.hypot(h[0], h[1]), math.tan(inclination), rel_tol=1e-9)
