"""The optional motor-on bias shift: after an arming change the bias states take extra process noise."""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs import Estimator, EstimatorParams
from mav_ahrs.core.state import ACCEL_BIAS, GYRO_BIAS
from mav_ahrs.replay.sitl_eval import SCENARIO_PARAMS, params_for_site, run_scenario
from sitl import simulate

SHIFT = {"motor_gyro_bias_shift_sigma_rad_s": math.radians(0.5), "motor_accel_bias_shift_sigma_m_s2": 0.1}


def _static(est: Estimator, t0: float, t1: float, rate_hz: float = 100.0) -> float:
    t = t0
    for k in range(round((t1 - t0) * rate_hz)):
        t = t0 + (k + 1) / rate_hz
        est.push_imu(t, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665))
    return t


def _bias_variances(est: Estimator) -> tuple[float, float]:
    cov = est.covariance
    g, a = GYRO_BIAS.start, ACCEL_BIAS.start + 2
    return float(cov[g, g]), float(cov[a, a])


def test_given_the_shift_configured_when_the_vehicle_arms_then_bias_variance_grows_in_the_window() -> None:
    # GIVEN two estimators aligned at rest, one with the shift configured, both first told "disarmed"
    plain, shifted = Estimator(EstimatorParams()), Estimator(EstimatorParams(**SHIFT))
    for est in (plain, shifted):
        est.set_armed(False)
        _static(est, 0.0, 5.0)
        assert est.aligned
    # WHEN both arm and sit still for a third of the window
    for est in (plain, shifted):
        est.set_armed(True)
        _static(est, 5.0, 15.0)
    # THEN the shifted one's bias variances are larger by at most the third of sigma^2 let in so far
    # (gravity observes some of it meanwhile; measured: 0.55 and 0.72 of it)
    (g0, a0), (g1, a1) = _bias_variances(plain), _bias_variances(shifted)
    let_in_g = SHIFT["motor_gyro_bias_shift_sigma_rad_s"] ** 2 / 3
    let_in_a = SHIFT["motor_accel_bias_shift_sigma_m_s2"] ** 2 / 3
    assert 0.2 * let_in_g < g1 - g0 <= let_in_g * 1.05, (g1 - g0, let_in_g)
    assert 0.05 * let_in_a < a1 - a0 <= let_in_a * 1.05, (a1 - a0, let_in_a)
    # AND after the window the extra noise stops: the variance falls as the aids observe the bias
    _static(shifted, 15.0, 40.0)
    g_end, _ = _bias_variances(shifted)
    assert g_end < g1


def test_given_a_first_armed_report_before_alignment_then_no_window_opens() -> None:
    # GIVEN the shift configured and "armed" as the very first report (a service started in flight)
    est = Estimator(EstimatorParams(**SHIFT))
    est.set_armed(True)
    _static(est, 0.0, 12.0)
    ref = Estimator(EstimatorParams())
    ref.set_armed(True)
    _static(ref, 0.0, 12.0)
    # THEN nothing was let in: the filter is exactly the plain one's
    assert np.array_equal(est.covariance, ref.covariance)


def test_given_an_imu_that_shifts_with_the_motors_when_the_shift_is_configured_then_sigma_covers_it() -> None:
    # GIVEN our SITL's motor_bias flight (gyro x +0.6 deg/s and accel y -15 mg at hover throttle,
    # from arming at 15 s), the first 70 s at 100 Hz
    run = simulate("motor_bias", seed=1, imu_rate_hz=100.0, duration_s=70.0)
    truth_err: dict[str, tuple[float, float]] = {}
    for name, extra in (("default", {}), ("shift", SHIFT)):
        params = params_for_site(run, **SCENARIO_PARAMS["motor_bias"], **extra)
        res = run_scenario(run, params)
        after = res.t_s >= 15.0
        err = np.degrees(res.euler_rad[after, 0] - np.asarray(run.truth.euler_rad)[after, 0])
        inside = float(np.mean(np.abs(err) < 2.0 * np.degrees(res.sigma_rpy_rad[after, 0])))
        truth_err[name] = (float(np.sqrt(np.mean(err**2))), inside)
    # THEN with the shift configured roll is closer to truth and its sigma covers it far more often
    # (measured: roll RMSE 1.14 -> 0.79 deg, within 2 sigma 0.54 -> 0.94)
    (rms0, in0), (rms1, in1) = truth_err["default"], truth_err["shift"]
    assert rms1 < 0.85 * rms0, truth_err
    assert in1 > in0 + 0.2 and in1 > 0.85, truth_err
