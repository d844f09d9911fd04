"""The z gyro's scale-factor state: learned in sustained turns, applied to the rate, bounded."""

from __future__ import annotations

import math

from mav_ahrs import Estimator
from mav_ahrs.core.state import GYRO_SCALE_Z
from mav_ahrs.replay.sitl_eval import SCENARIO_PARAMS, params_for_site, run_scenario
from sitl import simulate


def test_given_minute_long_turns_when_the_z_gyro_reads_a_scale_error_then_the_filter_learns_it() -> None:
    # GIVEN our SITL's fixed-wing flying minute-long coordinated turns on a gyro whose z axis
    # reads (1 + s) times the true rate (its seed's scale error, 0.26 %)
    run = simulate("fw_turns", seed=1)
    true_scale = float(run.sensor_config.imu_errors.gyro_matrix[2, 2]) - 1.0
    assert abs(true_scale) > 0.001
    params = params_for_site(run, **SCENARIO_PARAMS.get("fw_turns", {}))
    est = Estimator(params)
    # WHEN the whole flight is fused
    run_scenario(run, params, estimator=est)
    learned = est.get_state().nominal.gyro_scale_z
    sigma = math.sqrt(float(est.covariance[GYRO_SCALE_Z.start, GYRO_SCALE_Z.start]))
    # THEN the estimate is on the truth's side of zero and within its own 2 sigma of it, and the
    # turns have taught the state (sigma well below the 0.5 % it starts from)
    assert abs(learned - true_scale) < 0.5 * abs(true_scale), (learned, true_scale)
    assert abs(learned - true_scale) < 2.0 * sigma
    assert sigma < 0.5 * params.gyro_scale_z_initial_sigma


def test_given_no_rotation_about_z_when_the_filter_runs_then_the_scale_stays_unlearned() -> None:
    # GIVEN a vehicle that sits still (the z rate is earth rate and noise)
    run = simulate("static", seed=1)
    params = params_for_site(run, **SCENARIO_PARAMS.get("static", {}))
    est = Estimator(params)
    # WHEN it is fused
    run_scenario(run, params, estimator=est)
    sigma = math.sqrt(float(est.covariance[GYRO_SCALE_Z.start, GYRO_SCALE_Z.start]))
    # THEN nothing was learned: the estimate stays near zero and its sigma near the prior
    assert abs(est.get_state().nominal.gyro_scale_z) < 1e-4
    assert sigma > 0.9 * params.gyro_scale_z_initial_sigma


def test_given_turns_faster_than_the_learning_limit_when_fused_then_the_scale_is_not_taught() -> None:
    # GIVEN the same turns, with the learning limit set below their rate (about 0.2 rad/s)
    run = simulate("fw_turns", seed=1)
    overrides = {**SCENARIO_PARAMS.get("fw_turns", {}), "gyro_scale_z_learn_max_rate_rad_s": 0.05}
    params = params_for_site(run, **overrides)
    est = Estimator(params)
    # WHEN the whole flight is fused
    run_scenario(run, params, estimator=est)
    sigma = math.sqrt(float(est.covariance[GYRO_SCALE_Z.start, GYRO_SCALE_Z.start]))
    # THEN a rate-proportional error was not put on the scale (it keeps its prior)
    assert sigma > 0.9 * params.gyro_scale_z_initial_sigma
    assert abs(est.get_state().nominal.gyro_scale_z) < 2e-4
