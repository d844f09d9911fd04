"""Specs of the rotor-drag aid's observation model and of the lag learner (mav_ahrs.core)."""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.aid_sources import drag
from mav_ahrs.core.aid_sources.vehicle import vehicle_model_from_mav_type
from mav_ahrs.core.latency import LagEstimator
from mav_ahrs.core.rotation import euler_to_quat, quat_from_rotvec, quat_multiply
from mav_ahrs.core.state import ACCEL_BIAS, ATT, VEL

K1, K2 = 0.25, 0.035


def _predicted(quat, vel, bias):  # type: ignore[no-untyped-def]
    obs = drag.observe(quat, tuple(vel), tuple(bias), (0.0, 0.0, 0.0), K1, K2, 1.0)
    return -obs.residual  # residual = z - h with z = 0


def test_drag_jacobian_matches_finite_differences() -> None:
    # GIVEN a tilted, yawed vehicle flying with an air velocity that has every component
    quat = euler_to_quat(math.radians(12.0), math.radians(-8.0), math.radians(130.0))
    vel = np.array([6.0, -3.0, 1.0])
    bias = np.array([0.05, -0.02, 0.01])
    h = drag.observe(quat, tuple(vel), tuple(bias), (0.0, 0.0, 0.0), K1, K2, 1.0).jacobian
    base = _predicted(quat, vel, bias)
    eps = 1e-6
    for i in range(3):
        # WHEN each error state is perturbed (attitude as C = Exp(phi) C_nom, NED frame)
        d = np.zeros(3)
        d[i] = eps
        dq = quat_multiply(quat_from_rotvec(*d), quat)
        d_att = (_predicted(dq, vel, bias) - base) / eps
        d_vel = (_predicted(quat, vel + d, bias) - base) / eps
        d_bias = (_predicted(quat, vel, bias + d) - base) / eps
        # THEN the analytic Jacobian columns agree
        assert np.allclose(h[:, ATT.start + i], d_att, atol=1e-5), (i, h[:, ATT.start + i], d_att)
        assert np.allclose(h[:, VEL.start + i], d_vel, atol=1e-5)
        assert np.allclose(h[:, ACCEL_BIAS.start + i], d_bias, atol=1e-5)


def test_drag_of_level_flight_is_against_the_body_air_velocity() -> None:
    # A level vehicle heading east at 10 m/s east reads f_x = -(k1 + k2 * 10) * 10, f_y = 0.
    quat = euler_to_quat(0.0, 0.0, math.radians(90.0))
    f = _predicted(quat, np.array([0.0, 10.0, 0.0]), np.zeros(3))
    assert math.isclose(f[0], -(K1 + K2 * 10.0) * 10.0, rel_tol=1e-12)
    assert abs(f[1]) < 1e-12


def test_drag_control_needs_a_multirotor_armed_and_no_gnss() -> None:
    from mav_ahrs.core.params import EstimatorParams

    c = drag.DragControl(EstimatorParams())
    v = (1.0, 0.0, 0.0)
    assert c.precheck(False, v) == "not a multirotor"
    c.vehicle.detected = vehicle_model_from_mav_type(2)  # MAV_TYPE_QUADROTOR
    assert c.precheck(False, v) == "disarmed"  # never said: a detected multirotor may be on the ground
    c.vehicle.armed = True
    assert c.precheck(False, v) == "" and c.precheck(True, v) == "GNSS in use"
    assert vehicle_model_from_mav_type(1) == "fixed_wing"
    assert vehicle_model_from_mav_type(0) == "other"


def test_lag_learner_finds_a_known_lag_and_keeps_the_default_without_evidence() -> None:
    # GIVEN a signal whose measurement is 0.15 s late, sampled at 5 Hz with 0.05 noise
    rng = np.random.default_rng(3)
    est = LagEstimator(default_s=0.1, max_s=0.6)
    idle = LagEstimator(default_s=0.1, max_s=0.6)
    for k in range(600):
        t = 0.2 * k
        rate = math.cos(0.3 * t)  # d/dt of the true signal sin(0.3 t) / 0.3
        truth_late = math.sin(0.3 * (t - 0.15)) / 0.3
        z = truth_late + rng.normal(0.0, 0.05)
        now = math.sin(0.3 * t) / 0.3
        est.update(t, lambda lag, z=z, now=now, rate=rate: z - (now - rate * lag), 0.05**2)
        idle.update(t, lambda lag: rng.normal(0.0, 0.05), 0.05**2)  # no lag information at all
    # THEN the lag is learned to a step, and a signal that says nothing leaves the default
    assert abs(est.lag_s - 0.15) <= LagEstimator.STEP_S + 1e-9
    assert idle.lag_s == 0.1


def test_a_gnss_fix_with_a_non_finite_vertical_velocity_is_refused() -> None:
    from mav_ahrs.core.aid_sources.gnss import GnssControl, GnssFix
    from mav_ahrs.core.params import EstimatorParams

    control = GnssControl(EstimatorParams())
    fix = GnssFix(3, 47.0, 8.0, 500.0, (1.0, 2.0, math.nan), satellites=10)
    assert control.precheck(fix) == "non-finite fix"
    assert control.precheck(GnssFix(3, 47.0, 8.0, 500.0, (1.0, 2.0, 0.5), satellites=10)) == ""
