"""Fast rotation freezes the horizontal accelerometer-bias learning (accel_bias_learn_max_rate_rad_s)."""

from __future__ import annotations

import math

import pytest

from mav_ahrs import Estimator, EstimatorParams
from mav_ahrs.replay.sitl_eval import evaluate

G = 9.80665
BIAS_X = 0.2  # m/s^2 on the accelerometer's x, which a turn about the vertical makes observable


def _at_rest(est: Estimator, t0: float, t1: float, yaw_rate_rad_s: float, rate_hz: float = 100.0) -> float:
    """Level, turning about the vertical at ``yaw_rate_rad_s``, the accelerometer reading BIAS_X on x."""
    t = t0
    for k in range(round((t1 - t0) * rate_hz)):
        t = t0 + (k + 1) / rate_hz
        est.push_imu(t, (0.0, 0.0, yaw_rate_rad_s), (BIAS_X, 0.0, -G))
    return t


def _learned(yaw_rate_rad_s: float, limit_rad_s: float) -> Estimator:
    est = Estimator(EstimatorParams(accel_bias_learn_max_rate_rad_s=limit_rad_s, enable_mag_aid=False))
    t = _at_rest(est, 0.0, 5.0, 0.0)
    assert est.aligned
    _at_rest(est, t, 65.0, yaw_rate_rad_s)
    return est


def test_given_a_fast_turn_then_the_horizontal_accel_bias_is_frozen_and_counted() -> None:
    # GIVEN a level IMU whose x accelerometer reads 0.2 m/s^2 off, turning about the vertical at
    # 1 rad/s for a minute: the turn tells the bias from a tilt
    free = _learned(1.0, 0.0)  # 0: never frozen
    frozen = _learned(1.0, 0.5)
    # THEN without the limit the bias is learned (most of it), and with it the x and y states stay
    # where alignment left them, every filter step of the turn counted
    assert free.output().accel_bias_m_s2[0] > 0.5 * BIAS_X
    assert free.counters["accel_bias_frozen_steps"] == 0
    bx, by, _ = frozen.output().accel_bias_m_s2
    assert abs(bx) < 0.01 and abs(by) < 0.01, (bx, by)
    assert frozen.counters["accel_bias_frozen_steps"] > 0.9 * 60.0 * frozen.params.filter_rate_hz


def test_given_a_slow_turn_then_the_bias_still_learns() -> None:
    # GIVEN the same IMU turning at 0.3 rad/s, below the 0.5 rad/s limit
    est = _learned(0.3, 0.5)
    # THEN the bias is learned as without the limit, and nothing was frozen
    assert est.output().accel_bias_m_s2[0] > 0.5 * BIAS_X
    assert est.counters["accel_bias_frozen_steps"] == 0


def test_given_bad_limits_then_params_refuse_them() -> None:
    with pytest.raises(ValueError, match="accel_bias_learn_max_rate_rad_s"):
        EstimatorParams(accel_bias_learn_max_rate_rad_s=-1.0)
    with pytest.raises(ValueError, match="accel_bias_learn_max_rate_rad_s"):
        EstimatorParams(accel_bias_learn_max_rate_rad_s=math.nan)


def test_sitl_wobble_with_the_freeze_is_no_worse_than_without() -> None:
    # GIVEN our SITL's swing bursts (50 Hz IMU, 20 Hz low-pass, IMU 7 cm off the centre of rotation)
    on, _, res_on = evaluate("copter_wobble", seed=1)
    off, _, _ = evaluate("copter_wobble", seed=1, accel_bias_learn_max_rate_rad_s=0.0)
    # THEN the bursts froze the bias (measured 214 steps), and tilt is no worse with the freeze
    # (measured 0.40 against 0.43 deg; log171 is where it matters: 1.30 -> 0.74 deg roll)
    assert res_on.counters["accel_bias_frozen_steps"] > 100
    assert on.roll_pitch_rmse_deg <= off.roll_pitch_rmse_deg + 0.02
    assert on.roll_pitch_rmse_deg < 0.6 and on.consistency_2sigma > 0.9
