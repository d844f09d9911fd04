"""GIVEN/WHEN/THEN spec of the airspeed aid (mav_ahrs/core/aid_sources/airspeed.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from aid_harness import Harness

from mav_ahrs.core.aid_sources import airspeed
from mav_ahrs.core.rotation import euler_to_quat, quat_from_rotvec, quat_multiply, quat_to_dcm
from mav_ahrs.core.state import ATT, GYRO_BIAS, MAG_BIAS, VEL


def _fixed_wing(**changes: object) -> Harness:
    h = Harness(dataclasses.replace(Harness().params, vehicle_model="fixed_wing", **changes))
    assert h.s.airspeed is not None
    h.s.airspeed.vehicle.armed = True
    return h


def test_given_sea_level_and_3000_m_when_eas_is_converted_then_tas_follows_the_isa_density() -> None:
    """GIVEN 20 m/s equivalent airspeed WHEN converted at 0 m and at 3000 m THEN TAS is 20 m/s at sea
    level and 20 sqrt(1.225 / 0.9093) = 23.21 m/s at 3000 m (ISA density table)."""
    assert airspeed.true_airspeed_m_s(20.0, 0.0) == pytest.approx(20.0, abs=0.01)
    expected_3000 = 20.0 * math.sqrt(1.225 / 0.9093)
    assert airspeed.true_airspeed_m_s(20.0, 3000.0) == pytest.approx(expected_3000, abs=0.02)


def test_given_a_plane_flying_nose_first_when_observed_then_both_residuals_are_zero() -> None:
    """GIVEN a plane banked 30 deg, heading 40 deg, whose air velocity is 22 m/s along its nose
    WHEN the airspeed reads 22 m/s THEN the speed and sideslip residuals are zero."""
    q = euler_to_quat(math.radians(30.0), math.radians(3.0), math.radians(40.0))
    v = tuple(float(c) for c in quat_to_dcm(q)[:, 0] * 22.0)
    obs = airspeed.observe(q, v, 22.0, 1.0, 0.1)  # type: ignore[arg-type]
    np.testing.assert_allclose(obs.residual, [0.0, 0.0], atol=1e-9)


def test_given_a_small_attitude_error_when_observed_then_the_jacobian_predicts_the_sideslip() -> None:
    """GIVEN a plane flying north-east, and the true attitude a small NED rotation phi off the
    estimate (C_true = Exp(phi) C_nom) WHEN the sideslip is computed both ways THEN H[ATT] phi and
    H[VEL] dv predict the change of the body-lateral air velocity to first order."""
    q = euler_to_quat(math.radians(-20.0), math.radians(2.0), math.radians(45.0))
    v = (15.0, 14.0, -1.0)
    obs = airspeed.observe(q, v, 20.0, 1.0, 0.1)
    phi = np.array([2e-4, -3e-4, 5e-4])
    dv = np.array([0.01, -0.02, 0.005])
    q_true = quat_multiply(quat_from_rotvec(*phi), q)
    v_true = tuple(np.asarray(v) + dv)
    obs_true = airspeed.observe(q_true, v_true, 20.0, 1.0, 0.1)  # type: ignore[arg-type]
    # residual = z - h(x): h(true) - h(nom) = -(residual_true - residual_nom) = H dx
    predicted = obs.jacobian[:, ATT] @ phi + obs.jacobian[:, VEL] @ dv
    # (second-order terms: |dv|^2 / |v| ~ 1e-5 m/s, against first-order changes of 7e-3 and 3e-2)
    np.testing.assert_allclose(obs.residual - obs_true.residual, predicted, rtol=0, atol=5e-5)


@pytest.mark.parametrize(
    ("configured", "armed", "gnss", "eas", "reason"),
    [
        ("multirotor", True, False, 20.0, "not a fixed-wing"),
        ("fixed_wing", True, True, 20.0, "GNSS in use"),
        ("fixed_wing", False, False, 20.0, "disarmed"),
        ("fixed_wing", True, False, 5.0, "below the minimum airspeed"),
        ("auto", None, False, 20.0, "not a fixed-wing"),
    ],
)
def test_given_a_vehicle_not_flying_on_airspeed_when_the_step_runs_then_the_aid_stays_off(
    configured: str, armed: bool | None, gnss: bool, eas: float, reason: str
) -> None:
    """GIVEN not a fixed-wing, GNSS in use, disarmed, or too slow WHEN the step runs with a fresh
    airspeed THEN the aid is off for the reason precheck gives, and nothing is fused."""
    h = Harness(dataclasses.replace(Harness().params, vehicle_model=configured))
    control = h.s.airspeed
    assert control is not None
    control.vehicle.armed = armed
    if gnss:
        h.use_gnss()
    t = h.ctx.inputs.time_s
    assert control.precheck(True, h.ctx.gnss_in_use(), t, (t, eas)) == reason
    control.step(h.ctx, (t, eas))
    assert not h.ctx.airspeed_on and not h.s.status["airspeed"].active and h.fused == []


def test_given_an_armed_plane_without_gnss_when_it_starts_then_the_velocity_is_along_the_nose() -> None:
    """GIVEN an armed fixed-wing without GNSS, at rest in the filter, heading 90 deg WHEN the first
    22 m/s airspeed arrives THEN the aid starts: the velocity is 22 m/s east (TAS at the site's
    height), the fusion runs with no gain on the hard iron, the yaw or the gyro's z bias, and the
    context says the velocity is aided (so the gravity aid and the horizontal constraint step back)."""
    h = _fixed_wing()
    h.s.nominal.quat_wxyz = euler_to_quat(0.0, 0.0, math.radians(90.0))
    control = h.s.airspeed
    assert control is not None
    t = h.ctx.inputs.time_s
    control.step(h.ctx, (t, 22.0))
    v = h.s.nominal.velocity_ned_m_s
    tas = airspeed.true_airspeed_m_s(22.0, h.s.nominal.height_m)
    assert v[1] == pytest.approx(tas, rel=1e-6) and abs(v[0]) < 1e-6 and h.s.counters["airspeed_starts"] == 1
    assert h.ctx.airspeed_on and h.ctx.velocity_aided() and h.s.status["airspeed"].fused
    ((_, mask),) = h.fused
    assert mask[ATT.start + 2] == 0.0 and mask[GYRO_BIAS.start + 2] == 0.0 and not mask[MAG_BIAS].any()
    assert mask[ATT.start] == 1.0 and mask[VEL].all()


def test_given_the_aid_running_when_a_step_has_no_new_sample_then_it_still_carries_the_velocity() -> None:
    """GIVEN the aid fused a sample WHEN the next step brings none (a 10 Hz pitot, 12.5 Hz steps)
    THEN the velocity still counts as aided; after airspeed_timeout_s without one it does not."""
    h = _fixed_wing()
    control = h.s.airspeed
    assert control is not None
    t = h.ctx.inputs.time_s
    control.step(h.ctx, (t, 22.0))
    ctx = h.step(t + 0.08)
    control.step(ctx, None)
    assert ctx.airspeed_on
    late = h.step(t + h.params.airspeed_timeout_s + 0.5)
    control.step(late, None)
    assert not late.airspeed_on and not h.s.status["airspeed"].active


def test_given_a_pitot_reading_low_when_the_plane_turns_then_the_scale_is_learned() -> None:
    """GIVEN a pitot whose TAS reads 5 % low WHEN the plane turns steadily (|a_h| = V omega with the
    true V = 21 m/s) THEN the learned scale approaches 1/0.95, and straight flight teaches nothing."""
    control = airspeed.AirspeedControl(_fixed_wing().params)
    v_true, omega = 21.0, 0.3
    for _ in range(200):  # 16 s of straight flight
        control.learn_scale(0.95 * v_true, (0.0, 0.0, 0.0), 0.0, 0.08)
    assert control.scale == 1.0
    for _ in range(2000):  # 160 s of turning
        control.learn_scale(0.95 * v_true, (v_true * omega, 0.0, 0.0), omega, 0.08)
    assert control.scale == pytest.approx(1.0 / 0.95, rel=0.01)


@pytest.mark.parametrize("bad", [math.inf, -1.0, 500.0, "fast"])
def test_given_a_bad_airspeed_when_pushed_then_it_is_refused_and_counted(bad: object) -> None:
    """GIVEN a fixed-wing estimator WHEN an infinite, negative, absurd or non-numeric airspeed, or a
    time going back, arrives THEN push_airspeed refuses it, counts it, and nothing is pending."""
    from mav_ahrs.core.estimator import Estimator
    from mav_ahrs.core.params import EstimatorParams

    est = Estimator(EstimatorParams(vehicle_model="fixed_wing"))
    assert est.push_airspeed(1.0, 20.0) and est.counters["airspeed_accepted"] == 1
    assert not est.push_airspeed(2.0, bad)  # type: ignore[arg-type]
    assert est.counters["airspeed_rejected"] == 1 and est._s.pending_airspeed is None
    assert not est.push_airspeed(0.5, 20.0)  # time going back
    assert est.counters["airspeed_rejected"] == 2
    assert est.push_airspeed(1.0, 20.0)  # the same stamp again (VFR_HUD takes the IMU's): no fault


def test_given_no_airspeed_to_use_when_pushed_then_it_is_ignored_not_a_fault() -> None:
    """GIVEN a multirotor (whose VFR_HUD airspeed is no input) and a fixed-wing sent NaN (PX4: no
    airspeed sensor) WHEN they are pushed THEN they are ignored and counted, and BAD_INPUT stays clear."""
    from mav_ahrs.core.estimator import Estimator
    from mav_ahrs.core.health import HealthFlags
    from mav_ahrs.core.params import EstimatorParams

    for params, value in ((EstimatorParams(vehicle_model="multirotor"), 20.0), (EstimatorParams(), 7.0),
                          (EstimatorParams(vehicle_model="fixed_wing"), math.nan)):  # fmt: skip
        est = Estimator(params)
        for k in range(5):
            assert not est.push_airspeed(1.0 + k, value)
        assert est.counters["airspeed_ignored"] == 5 and est.counters["airspeed_rejected"] == 0
        assert not est.flags() & HealthFlags.BAD_INPUT and est._s.last_bad_input_s == -math.inf


def test_given_an_autopilot_reboot_when_its_clock_restarts_then_airspeeds_are_taken_again() -> None:
    """GIVEN a fixed-wing estimator that took airspeeds at t = 100 s WHEN the stamps restart at 2 s
    (a reboot: more than TIME_RESET_S back) THEN the new samples are accepted, not refused as faults."""
    from mav_ahrs.core.estimator import Estimator
    from mav_ahrs.core.params import EstimatorParams

    est = Estimator(EstimatorParams(vehicle_model="fixed_wing"))
    assert est.push_airspeed(100.0, 20.0)
    assert est.push_airspeed(2.0, 20.0) and est.push_airspeed(2.1, 20.0)
    assert est.counters["airspeed_rejected"] == 0


def test_given_our_sitl_plane_without_gnss_when_the_aid_is_on_then_tilt_holds_better_in_long_turns() -> None:
    """GIVEN our SITL's fixed-wing flying two 60 s coordinated turns (38 and -35 deg bank), GNSS off
    WHEN it is replayed with and without the airspeed aid THEN the aid lowers the roll/pitch RMSE
    and the largest roll/pitch error (SITL figures: 0.46 -> 0.38 deg RMSE, 2.27 -> 1.10 deg max)."""
    from mav_ahrs.replay.sitl_eval import evaluate

    off, _, _ = evaluate("fw_turns", seed=1, enable_gnss_aid=False, enable_airspeed_aid=False)
    on, _, result = evaluate("fw_turns", seed=1, enable_gnss_aid=False)
    assert on.roll_pitch_rmse_deg < 0.9 * off.roll_pitch_rmse_deg
    assert on.roll_pitch_max_deg < 0.7 * off.roll_pitch_max_deg
    assert on.consistency_2sigma >= 0.9
    assert result.counters["airspeed_starts"] >= 1 and result.counters["airspeed_accepted"] > 1000


def test_given_the_aid_running_when_the_velocity_state_is_near_zero_then_it_restarts_not_divides() -> None:
    """GIVEN the aid fused a moment ago WHEN something has left the velocity state at rest THEN the
    next step starts the velocity from the airspeed again (|v| has no slope at 0: no NaN in H)."""
    h = _fixed_wing()
    control = h.s.airspeed
    assert control is not None
    t = h.ctx.inputs.time_s
    control.step(h.ctx, (t, 22.0))
    h.s.nominal.velocity_ned_m_s = (0.0, 0.0, 0.0)
    ctx = h.step(t + 0.08)
    control.step(ctx, (t + 0.08, 22.0))
    assert h.s.counters["airspeed_starts"] == 2
    assert all(np.isfinite(obs.jacobian).all() for obs, _ in h.fused)
    assert math.hypot(*h.s.nominal.velocity_ned_m_s) > 20.0


def test_given_a_saved_state_when_restored_then_both_model_aids_still_see_one_vehicle() -> None:
    """GIVEN an estimator's state saved and restored WHEN the autopilot then says it is armed THEN the
    drag and airspeed controls see it alike: they share one Vehicle, also after the copy."""
    from mav_ahrs.core.estimator import Estimator
    from mav_ahrs.core.params import EstimatorParams

    est = Estimator(EstimatorParams(vehicle_model="fixed_wing"))
    est.set_state(est.get_state())
    est.set_armed(True)
    s = est._s
    assert s.drag is not None and s.airspeed is not None
    assert s.drag.vehicle is s.airspeed.vehicle and s.airspeed.vehicle.armed is True
    assert est.vehicle_model == "fixed_wing"
