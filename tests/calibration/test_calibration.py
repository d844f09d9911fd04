"""Specs for mav_ahrs.calibration: the fits against SITL sensors with known errors.

GIVEN a SITL run with injected sensor errors (the truth says which), WHEN the calibration is fitted
from the sensor streams alone, THEN it recovers the injected errors; and the corrections pay off
(heading on `maneuver`, residual bias on `thermal`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import sitl
from mav_ahrs.calibration import (
    MagCalibration,
    find_static_windows,
    fit_mag,
    fit_six_position,
    fit_thermal_bias,
    gyro_bias_at_rest,
)
from mav_ahrs.calibration.mag import N_SECTORS, coverage
from mav_ahrs.calibration.thermal import block_means
from mav_ahrs.core.earth import normal_gravity


@pytest.fixture(scope="module")
def magcal_run() -> Any:
    return sitl.simulate("magcal", seed=1)


# ------------------------------------------------------------------------------------------ magnetometer
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_mag_fit_recovers_hard_and_soft_iron_within_2_percent(seed: int) -> None:
    # GIVEN the magcal tumble with a 0.25 G hard iron and 8 % / 4 % soft iron (per seed)
    run = sitl.simulate("magcal", seed=seed)
    B = run.site.field_strength_gauss
    # WHEN fitted, normalised to the site's (WMM) field strength
    rep = fit_mag(run.mag.field_gauss, B)
    # THEN it passes, and h and S_si = S^-1 match the truth within 2 % (we get about 0.05 %)
    assert rep.passed, rep.reasons
    cal = rep.calibration
    assert cal is not None
    hard_err = np.linalg.norm(cal.offset_gauss - run.truth.mag_hard_iron_gauss) / B
    soft_err = np.max(np.abs(cal.soft_iron - run.truth.mag_soft_iron))  # element-wise, S_si ~ I
    print(
        f"seed {seed}: hard-iron error {100 * hard_err:.3f} % of |B|, soft-iron max element error "
        f"{100 * soft_err:.3f} %, fitness {1e3 * rep.fitness_gauss:.2f} mG, coverage {rep.sectors_hit}/30"
    )
    assert hard_err < 0.02
    assert soft_err < 0.02
    assert np.allclose(cal.matrix, cal.matrix.T)
    # the residual is the sensor noise (2.5 mG RMS per axis, ~ that along the radius)
    assert rep.fitness_gauss < 0.004
    assert rep.coverage >= 0.8


def test_mag_fit_on_exact_synthetic_ellipsoid_is_exact() -> None:
    # GIVEN noise-free points u = S_si m + h on an ellipsoid, m uniformly on a sphere of 0.5 G
    rng = np.random.default_rng(0)
    m = rng.normal(size=(2000, 3))
    m = 0.5 * m / np.linalg.norm(m, axis=1, keepdims=True)
    S_si = np.array([[1.1, 0.05, -0.03], [0.05, 0.92, 0.02], [-0.03, 0.02, 1.04]])
    h = np.array([0.3, -0.1, 0.2])
    rep = fit_mag(m @ S_si.T + h, 0.5)
    assert rep.calibration is not None and rep.passed
    assert np.allclose(rep.calibration.offset_gauss, h, atol=1e-9)
    assert np.allclose(rep.calibration.soft_iron, S_si, atol=1e-9)
    assert np.allclose(rep.calibration.apply(m @ S_si.T + h), m, atol=1e-9)
    assert rep.sectors_hit == N_SECTORS


def test_mag_fit_without_field_strength_keeps_unit_determinant(magcal_run: Any) -> None:
    rep = fit_mag(magcal_run.mag.field_gauss)
    assert rep.calibration is not None
    assert math.isclose(float(np.linalg.det(rep.calibration.matrix)), 1.0, rel_tol=1e-9)


def test_mag_yaw_only_sequence_fails_on_coverage(tmp_path: Path) -> None:
    # GIVEN a compass turned about yaw only (level spin): a ring, not a sphere
    toml = (Path(sitl.__file__).parent / "scenarios" / "magcal.toml").read_text()
    yaw_only = toml.replace(
        '{ type = "tumble", roll_rate_dps = 47, pitch_rate_dps = 19, yaw_rate_dps = 11, '
        "duration_s = 65, ramp_s = 2 }",
        '{ type = "spin", rate_dps = 40, duration_s = 65, ramp_s = 2 }',
    )
    assert yaw_only != toml
    p = tmp_path / "yawonly.toml"
    p.write_text(yaw_only)
    run = sitl.simulate(str(p), seed=1)
    rep = fit_mag(run.mag.field_gauss, run.site.field_strength_gauss)
    # THEN it fails, and the reason says coverage
    assert not rep.passed
    assert any("poor coverage" in r for r in rep.reasons), rep.reasons
    assert rep.coverage < 0.5
    print(rep.text())


def test_mag_fit_fails_with_reasons_on_too_few_samples_and_high_residuals(magcal_run: Any) -> None:
    rep = fit_mag(magcal_run.mag.field_gauss[:200], magcal_run.site.field_strength_gauss)
    assert not rep.passed and any("too few samples" in r for r in rep.reasons)
    noisy = magcal_run.mag.field_gauss + np.random.default_rng(1).normal(
        0, 0.03, magcal_run.mag.field_gauss.shape
    )
    rep2 = fit_mag(noisy, magcal_run.site.field_strength_gauss)
    assert not rep2.passed and any("high residuals" in r for r in rep2.reasons), rep2.reasons


def test_coverage_counts_equal_area_sectors() -> None:
    rng = np.random.default_rng(2)
    d = rng.normal(size=(20000, 3))
    counts = np.bincount(
        __import__("mav_ahrs.calibration.mag", fromlist=["x"]).sphere_sectors(d), minlength=30
    )
    assert counts.min() > 0.85 * counts.mean() and counts.max() < 1.15 * counts.mean()  # equal area
    assert coverage(np.array([[0.0, 0.0, 1.0]] * 10)) == (1 / 30, 1)


def test_calibrated_heading_is_much_better_on_maneuver(magcal_run: Any) -> None:
    # GIVEN the magcal compass (its hard + soft iron) mounted on the `maneuver` vehicle: the maneuver
    # run's true body field through the magcal sensor's errors, with the maneuver run's own noise
    from mav_ahrs.replay.sitl_eval import params_for_site, run_scenario, score

    h_true = magcal_run.truth.mag_hard_iron_gauss
    S_true = magcal_run.truth.mag_soft_iron
    clean = sitl.simulate(
        "maneuver",
        seed=1,
        duration_s=110.0,  # take-off, the box of four 90 deg yaw turns, the sideways moves
        overrides={
            "mag": {
                "hard_iron_min_mgauss": 0.0,
                "hard_iron_max_mgauss": 0.0,
                "soft_iron_diag_sigma": 0.0,
                "soft_iron_offdiag_sigma": 0.0,
            }
        },
    )
    raw = clean.mag.field_gauss + clean.mag.field_true_gauss @ (S_true - np.eye(3)).T + h_true
    cal = fit_mag(magcal_run.mag.field_gauss, magcal_run.site.field_strength_gauss).calibration
    assert isinstance(cal, MagCalibration)

    class _Run:  # the SITL run with another magnetometer stream
        def __init__(self, base: Any, field: np.ndarray) -> None:
            self._base = base
            self.mag = type("Mag", (), {"t_s": base.mag.t_s, "field_gauss": field})()

        def __getattr__(self, name: str) -> Any:
            return getattr(self._base, name)

    params = params_for_site(clean)
    uncal = score(clean, run_scenario(_Run(clean, raw), params), "uncalibrated")
    calib = score(clean, run_scenario(_Run(clean, cal.apply(raw)), params), "calibrated")
    print(
        f"maneuver heading RMSE: uncalibrated {uncal.heading_rmse_deg:.2f} deg "
        f"(max {uncal.heading_max_deg:.1f}), calibrated {calib.heading_rmse_deg:.2f} deg "
        f"(max {calib.heading_max_deg:.1f})"
    )
    assert calib.heading_rmse_deg < 0.5 * uncal.heading_rmse_deg
    assert calib.heading_rmse_deg < 2.0


# --------------------------------------------------------------------------------------- accelerometer
def _gravity(run: Any) -> float:
    return normal_gravity(math.radians(run.site.latitude_deg), run.site.altitude_m)


@pytest.mark.parametrize("seed", [1, 2])
def test_six_position_recovers_scale_misalignment_and_bias(seed: int) -> None:
    # GIVEN the sixpos bench run (50 mg bias, 2 % scale, 10 mrad misalignment, per seed)
    run = sitl.simulate("sixpos", seed=seed)
    err = run.sensor_config.imu_errors
    windows = find_static_windows(run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2, run.imu.temperature_c)
    # WHEN fitted from the static stretches found in the data
    rep = fit_six_position(windows, _gravity(run))
    assert rep.passed, rep.reasons
    cal = rep.calibration
    assert cal is not None
    # THEN M (scale + misalignment) matches the injected matrix to 0.1 % / 1 mrad
    M = cal.sensor_matrix
    m_err = np.max(np.abs(M - err.accel_matrix))
    # and the bias matches the bias applied during the holds (turn-on + in-run GM + thermal) to 5 mg
    in_poses = np.zeros(len(run.imu.t_s), dtype=bool)
    for w in rep.poses.values():
        in_poses |= (run.imu.t_s >= w.start_s) & (run.imu.t_s <= w.end_s)
    b_applied = run.truth.accel_bias_m_s2[in_poses].mean(axis=0)
    b_err = np.max(np.abs(cal.bias_m_s2 - b_applied))
    scale_err = np.max(np.abs(np.diag(M) - np.diag(err.accel_matrix)))
    print(
        f"seed {seed}: scale error {100 * scale_err:.3f} % (injected up to "
        f"{100 * np.max(np.abs(np.diag(err.accel_matrix) - 1)):.2f} %), M max error {1e3 * m_err:.2f} e-3, "
        f"bias error {b_err / 9.80665e-3:.2f} mg (injected turn-on up to "
        f"{np.max(np.abs(err.accel_turn_on_bias_m_s2)) / 9.80665e-3:.1f} mg)"
    )
    assert m_err < 1e-3
    assert b_err < 5 * 9.80665e-3
    # the corrected reading at rest is g in every pose
    for w in rep.poses.values():
        assert abs(np.linalg.norm(cal.apply(w.mean_accel_m_s2)) - _gravity(run)) < 0.02


def test_six_position_recovers_turn_on_bias_exactly_without_in_run_drift() -> None:
    run = sitl.simulate(
        "sixpos",
        seed=3,
        overrides={"imu": {"accel_gm_sigma_mg": 0.0, "accel_bias_tempco_sigma_mg_per_c": 0.0}},
    )
    err = run.sensor_config.imu_errors
    w = find_static_windows(run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2)
    rep = fit_six_position(w, _gravity(run))
    assert rep.calibration is not None
    assert np.max(np.abs(rep.calibration.bias_m_s2 - err.accel_turn_on_bias_m_s2)) < 1.5e-3  # 0.15 mg
    assert np.max(np.abs(rep.calibration.sensor_matrix - err.accel_matrix)) < 2e-4


def test_six_position_missing_pose_fails_with_reason() -> None:
    run = sitl.simulate("sixpos", seed=1, duration_s=50.0)  # stops before the nose-up / nose-down holds
    w = find_static_windows(run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2)
    rep = fit_six_position(w, _gravity(run))
    assert not rep.passed and rep.calibration is None
    assert "missing pose(s) +X, -X" in rep.reasons[0]


# ------------------------------------------------------------------------------------ thermal and gyro
def _rms_norm(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


@pytest.fixture(scope="module")
def thermal_run() -> Any:
    return sitl.simulate("thermal", seed=1)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_thermal_compensation_reduces_gyro_bias_error_5x(thermal_run: Any, order: int) -> None:
    # GIVEN the stationary 20 -> 60 degC run; the residual bias is (gyro - true rate) in 10 s means
    run = thermal_run
    t, T, raw, ref = run.imu.t_s, run.imu.temperature_c, run.imu.gyro_rad_s, run.truth.gyro_rad_s
    rep = fit_thermal_bias(t, raw, T, ref, order=order)
    assert rep.passed, rep.reasons
    _, before = block_means(t, raw - ref, 10.0)
    rest = gyro_bias_at_rest((raw - ref)[t < 60.0])  # the bias at rest at 20 degC, no temperature model
    _, at_rest = block_means(t, raw - ref - rest, 10.0)
    _, after = block_means(t, rep.model.apply(raw, T) - ref, 10.0)
    b, r, a = _rms_norm(before), _rms_norm(at_rest), _rms_norm(after)
    print(
        f"order {order}: gyro residual bias RMS uncompensated {math.degrees(b):.4f} deg/s, bias-at-rest only "
        f"{math.degrees(r):.4f}, bias(T) {math.degrees(a):.5f} deg/s: {b / a:.0f}x, {r / a:.0f}x vs at-rest"
    )
    assert b / a >= 5.0
    assert r / a >= 5.0


def test_thermal_compensation_holds_on_another_temperature_profile(thermal_run: Any) -> None:
    # GIVEN the model fitted on the warming run, WHEN applied to the same IMU cooling 55 -> 25 degC
    run = thermal_run
    rep = fit_thermal_bias(
        run.imu.t_s, run.imu.gyro_rad_s, run.imu.temperature_c, run.truth.gyro_rad_s, order=2
    )
    cool = sitl.simulate(
        "thermal",
        seed=1,
        overrides={"temperature": {"knots": [[0.0, 55.0], [100.0, 55.0], [500.0, 25.0], [600.0, 25.0]]}},
    )
    t, T, raw, ref = cool.imu.t_s, cool.imu.temperature_c, cool.imu.gyro_rad_s, cool.truth.gyro_rad_s
    _, before = block_means(t, raw - ref, 10.0)
    _, after = block_means(t, rep.model.apply(raw, T) - ref, 10.0)
    print(
        f"held-out cooling run: gyro residual bias {math.degrees(_rms_norm(before)):.4f} -> "
        f"{math.degrees(_rms_norm(after)):.5f} deg/s ({_rms_norm(before) / _rms_norm(after):.0f}x)"
    )
    assert _rms_norm(before) / _rms_norm(after) >= 5.0


def test_thermal_compensation_of_accel_bias(thermal_run: Any) -> None:
    run = thermal_run
    t, T, raw, ref = run.imu.t_s, run.imu.temperature_c, run.imu.accel_m_s2, run.truth.accel_m_s2
    rep = fit_thermal_bias(t, raw, T, ref, order=2)
    _, before = block_means(t, raw - ref, 10.0)
    _, after = block_means(t, rep.model.apply(raw, T) - ref, 10.0)
    b, a = _rms_norm(before), _rms_norm(after)
    print(
        f"accel residual bias RMS {b / 9.80665e-3:.2f} mg -> {a / 9.80665e-3:.2f} mg ({b / a:.1f}x; the rest "
        "is the 3 mg in-run Gauss-Markov bias, which no temperature model can remove)"
    )
    assert b / a >= 5.0


def test_thermal_model_clips_to_the_calibrated_range_and_rejects_a_small_span(thermal_run: Any) -> None:
    run = thermal_run
    rep = fit_thermal_bias(run.imu.t_s, run.imu.gyro_rad_s, run.imu.temperature_c, order=3)
    m = rep.model
    assert np.allclose(m.bias(100.0), m.bias(m.t_max_c)) and np.allclose(m.bias(-40.0), m.bias(m.t_min_c))
    assert m.bias(np.array([20.0, 30.0])).shape == (2, 3)
    sel = run.imu.t_s < 60.0
    bad = fit_thermal_bias(run.imu.t_s[sel], run.imu.gyro_rad_s[sel], run.imu.temperature_c[sel], order=1)
    assert not bad.passed and "temperature span" in bad.reasons[0]


def test_gyro_bias_at_rest_matches_truth(thermal_run: Any) -> None:
    run = thermal_run
    sel = run.imu.t_s < 60.0
    b = gyro_bias_at_rest(run.imu.gyro_rad_s[sel], run.truth.gyro_rad_s[sel])
    truth = run.truth.gyro_bias_rad_s[sel].mean(axis=0)
    assert np.max(np.abs(b - truth)) < math.radians(0.002)  # noise 0.1 deg/s / sqrt(12000)


# ------------------------------------------------------------------ the SITL calibration motions
def test_sixpos_poses_are_exact_axis_up_down_orientations() -> None:
    # GIVEN the sixpos scenario (orient segments, no bench tilt), THEN in each labelled hold the true
    # specific force is +/- g along one body axis, and the six holds cover all six
    run = sitl.simulate("sixpos", seed=1, ideal=True)
    g = _gravity(run)
    seen = set()
    for label, t0, t1 in run.windows:
        if not label.startswith("pose_"):
            continue
        sel = (run.truth.t_s > t0 + 0.5) & (run.truth.t_s < t1 - 0.5)
        f = run.truth.accel_m_s2[sel]
        i = int(np.argmax(np.abs(f.mean(axis=0))))
        e = np.zeros(3)
        e[i] = np.sign(f.mean(axis=0)[i])
        assert np.max(np.abs(f - g * e)) < 2e-3, label
        seen.add((i, e[i]))
    assert len(seen) == 6


def test_magcal_tumble_is_smooth_and_returns_level() -> None:
    run = sitl.simulate("magcal", seed=1, ideal=True)
    rate = np.linalg.norm(run.truth.gyro_rad_s, axis=1)
    assert rate.max() < math.radians(90.0)  # the three Euler rates combined (62 deg/s), no unwinding spike
    assert np.max(np.abs(np.diff(rate))) < 0.01  # continuous (s7 ramps)
    roll, pitch = run.truth.euler_rad[-1, :2]
    assert abs(roll) < math.radians(2.0) and abs(pitch) < math.radians(2.0)  # ground tilt only
