"""GIVEN/WHEN/THEN specs of the estimator, driven by the SITL's sensors (an independent simulator)."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest

from mav_ahrs import Estimator, EstimatorParams, HealthFlags
from mav_ahrs.core.state import DECLINATION
from mav_ahrs.pipeline.batch import BatchResult, run_batch
from mav_ahrs.replay.sitl_eval import (
    isa_altitude_error,
    params_for_site,
    pure_sins_params,
    run_scenario,
    score,
)
from sitl import simulate


@cache
def sim(name: str, seed: int = 1, duration_s: float | None = None):
    return simulate(name, seed=seed, duration_s=duration_s)


@cache
def solve(name: str, seed: int = 1, duration_s: float | None = None, **overrides: object) -> BatchResult:
    run = sim(name, seed, duration_s)
    return run_scenario(run, params_for_site(run, **overrides))


def window(run, label: str) -> tuple[float, float]:
    for name, start, end in run.windows:
        if name == label:
            return start, end
    raise AssertionError(f"no window {label!r} in {run.windows}")


def heading_error_deg(run, result: BatchResult) -> np.ndarray:
    d = result.euler_rad[:, 2] - run.truth.euler_rad[:, 2]
    return np.degrees(np.abs((d + math.pi) % (2 * math.pi) - math.pi))


def has(flags: np.ndarray, flag: HealthFlags) -> np.ndarray:
    return (flags & int(flag)) != 0


def test_nothing_is_valid_while_aligning_and_alignment_is_quick() -> None:
    # GIVEN a vehicle standing still at power-on
    run = sim("static", duration_s=30.0)
    result = solve("static", duration_s=30.0)
    aligning = has(result.flags, HealthFlags.ALIGNING)
    valid = has(result.flags, HealthFlags.ATTITUDE_VALID)
    # THEN it reports ALIGNING first, never valid at the same time, and is valid within 5 s
    assert aligning[0]
    assert not np.any(aligning & valid)
    first_valid = result.t_s[np.argmax(valid)]
    assert valid.any() and first_valid <= 5.0
    # AND the initial gyro bias comes from the still start (turn-on bias is ~0.4 deg/s)
    i = np.argmax(valid)
    bias_error = np.degrees(np.abs(result.gyro_bias_rad_s[i] - run.truth.gyro_bias_rad_s[i]))
    assert bias_error.max() < 0.02


def test_maneuver_accuracy_is_bounded_and_beats_pure_sins() -> None:
    # GIVEN the multirotor manoeuvre (banks to 35 deg, +/-0.5 g, yaw turns)
    run = sim("maneuver")
    aided = score(run, solve("maneuver"))
    pure = score(run, run_scenario(run, pure_sins_params(run)), "pure SINS")
    # THEN the aided solution stays bounded (generous breakage bounds; targets live in scripts/evaluate.py)
    assert aided.roll_pitch_rmse_deg < 2.5
    assert aided.heading_rmse_deg < 8.0
    assert aided.altitude_rmse_m < 1.5
    # AND the paper's baseline, pure SINS, drifts far worse (the vertical channel diverges)
    assert pure.altitude_rmse_m > 20 * aided.altitude_rmse_m
    assert pure.roll_pitch_rmse_deg > aided.roll_pitch_rmse_deg
    # AND the table's baro floor (the plain ISA conversion) is scored too, and fusion is no worse than it
    assert 0.05 < aided.isa_altitude_rmse_m < 1.5
    assert aided.altitude_rmse_m < aided.isa_altitude_rmse_m + 0.2


def test_isa_altitude_floor_is_zero_for_a_perfect_baro_and_sees_an_offset() -> None:
    from types import SimpleNamespace

    from mav_ahrs.core.baro import pressure_from_altitude

    t = np.linspace(0.0, 10.0, 101)
    alt = 600.0 + 5.0 * np.sin(t)
    truth = SimpleNamespace(t_s=t, alt_m=alt)
    exact = np.array([pressure_from_altitude(float(h)) for h in alt])
    perfect = SimpleNamespace(baro=SimpleNamespace(t_s=t, pressure_pa=exact), truth=truth)
    assert np.abs(isa_altitude_error(perfect, 0.0)).max() < 1e-6
    # 12 Pa high reads low by dp / (rho g): rho ~ 1.156 kg/m^3 at 600 m (ISA), so about 1.06 m
    high = SimpleNamespace(baro=SimpleNamespace(t_s=t, pressure_pa=exact + 12.0), truth=truth)
    err = isa_altitude_error(high, 5.0)
    assert len(err) == 51 and np.allclose(err, -12.0 / (1.156 * 9.80665), atol=0.02)


def test_gravity_is_rejected_while_accelerating() -> None:
    # GIVEN the manoeuvre, WHEN the vehicle accelerates hard (|f| far from g)
    run = sim("maneuver")
    result = solve("maneuver")
    f_norm = np.linalg.norm(run.imu.accel_m_s2, axis=1)
    # smooth over the filter interval, as the aid sees it
    f_mean = np.convolve(f_norm, np.ones(4) / 4, mode="same")
    hard = np.abs(f_mean - 9.80) > 2.0
    dynamic = has(result.flags, HealthFlags.ACCEL_DYNAMIC)
    # THEN the gravity aid is flagged as rejected for most of those samples, and not all the time
    assert hard.sum() > 100
    assert dynamic[hard].mean() > 0.9
    assert dynamic.mean() < 0.6


def test_magnetic_disturbance_is_rejected_and_heading_holds() -> None:
    # GIVEN a vehicle with a 20 s, ~30 % / ~20 deg magnetic disturbance
    run = sim("magdisturb")
    result = solve("magdisturb")
    start, end = window(run, "mag_disturbance")
    t = result.t_s
    disturbed = has(result.flags, HealthFlags.MAG_DISTURBED)
    in_window = (t > start + 1.5) & (t < end - 1.5)
    # THEN the magnetometer is rejected within 1.5 s of onset (the ramp is 1 s) and through the window
    assert disturbed[in_window].mean() > 0.95
    # AND heading error stays small through it (gyro holds), and the mag is fused again afterwards
    err = heading_error_deg(run, result)
    around = (t > start - 5) & (t < end + 10)
    assert err[around].max() < 8.0
    after = (t > end + 5) & (t < end + 15)
    assert (~disturbed[after]).mean() > 0.8


def test_heading_is_gyro_only_without_magnetometer_and_altitude_invalid_without_baro() -> None:
    run = sim("maneuver", duration_s=60.0)
    result = run_batch(params_for_site(run), run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2)
    late = result.t_s > 10.0
    assert has(result.flags, HealthFlags.HEADING_GYRO_ONLY)[late].all()
    assert not has(result.flags, HealthFlags.HEADING_VALID).any()
    assert has(result.flags, HealthFlags.NO_MAG)[late].all()
    assert not has(result.flags, HealthFlags.ALTITUDE_VALID).any()
    assert has(result.flags, HealthFlags.NO_BARO)[late].all()
    assert has(result.flags, HealthFlags.ATTITUDE_VALID)[late].all()
    assert np.isfinite(result.quat_wxyz).all()


def test_uncalibrated_hard_iron_is_learned_while_turning() -> None:
    # GIVEN a 150 mG uncalibrated hard-iron offset, and params saying the mag is uncalibrated
    run = sim("hardiron")
    result = solve("hardiron", mag_bias_initial_sigma_gauss=0.2)
    truth = np.asarray(run.truth.mag_hard_iron_gauss)
    assert np.linalg.norm(truth) >= 0.1
    # THEN after the turns the horizontal-plane offset is learned to within 40 mG (from 150)
    final_error = result.mag_bias_gauss[-1] - truth
    assert np.linalg.norm(final_error[:2]) < 0.04
    # AND it only learned while rotating: during the still start it did not move
    still = result.t_s < 9.0
    assert np.abs(result.mag_bias_gauss[still]).max() < 1e-3


def test_an_untold_hard_iron_as_large_as_the_horizontal_field_hides_the_heading_until_learned() -> None:
    # GIVEN ArduPilot SITL's compass-log errors at Helsinki (a 170 mG hard iron against a 148 mG
    # horizontal field, soft iron, motor current), and default params (a calibrated compass assumed)
    run = sim("hardiron_untold")
    result = solve("hardiron_untold")
    t = result.t_s
    err = heading_error_deg(run, result)
    sigma = np.degrees(result.sigma_rpy_rad[:, 2])
    # THEN the compass is suspected once, and before the turns (hover and climb, 5-30 s; measured
    # up to 83 deg off) the heading is never claimed valid and its error mostly within 2 sigma
    # (measured 0.91; before the horizontal-field check 0.79 over the whole run)
    assert result.counters["mag_hard_iron_suspect"] == 1
    early = (t > 5.0) & (t < 30.0)
    assert err[early].max() > 30.0  # the compass really is that far off
    assert not has(result.flags, HealthFlags.HEADING_VALID)[early].any()
    assert np.mean(err[early] < 2.0 * sigma[early]) > 0.8
    # AND after the turns the heading is right (measured RMSE 1.0-1.35, max 3.0-3.8 deg over 3 seeds)
    late = t > 60.0
    assert np.sqrt(np.mean(err[late] ** 2)) < 3.0 and err[late].max() < 8.0


def test_a_gnss_outage_in_flight_hands_the_velocity_to_drag_with_the_wind_unknown() -> None:
    # GIVEN the copter_drag flight (wind 3.6 m/s, gusts) with its GNSS lost for 90 s in flight
    run = sim("copter_gnss_outage")
    result = solve("copter_gnss_outage")
    t = result.t_s
    err = heading_error_deg(run, result)
    outage = (t > 50.0) & (t < 140.0)
    # THEN the drag aid takes over once, adding the wind's variance to what was the ground velocity
    assert result.counters["drag_wind_added"] == 1
    # AND the heading holds through the outage (measured 2.6 deg RMSE, max 5.1; 8.7 and 14.4 when drag
    # fused the ground velocity as the air's)
    assert np.sqrt(np.mean(err[outage] ** 2)) < 5.0 and err[outage].max() < 10.0


def test_in_long_orbits_without_gnss_a_drag_that_follows_the_thrust_holds_the_tilt_better() -> None:
    # GIVEN our SITL's orbits (20 deg of bank at 10 m/s, a minute each way) in a rotor drag that
    # grows with the thrust, the airframe's coefficient configured
    run = sim("copter_orbit_nognss")
    kw = {"drag_linear_per_s": 0.35, "drag_quadratic_per_m": 0.0}

    def tilt_rmse(result: BatchResult) -> float:
        err = (result.euler_rad[:, :2] - run.truth.euler_rad[:, :2] + math.pi) % (2 * math.pi) - math.pi
        flying = (result.t_s > 30.0) & (result.t_s < 170.0)
        return float(np.degrees(np.sqrt(np.mean(err[flying] ** 2))))

    # WHEN the drag aid scales with the thrust (the default) and when it does not
    scaled = tilt_rmse(solve("copter_orbit_nognss", **kw))
    constant = tilt_rmse(solve("copter_orbit_nognss", drag_thrust_exponent=0.0, **kw))
    # THEN the scaled model holds the tilt closer (measured: 0.43 against 0.46 deg per axis, 30-170 s)
    assert scaled < 0.5 and scaled < constant - 0.02, (scaled, constant)


def test_without_gnss_in_gusts_the_drag_aided_tilt_sigma_covers_its_error() -> None:
    # GIVEN our SITL's copter_drag flight without GNSS (wind 3.6 m/s with 0.8 m/s gusts), the drag
    # coefficient configured as the airframe's
    run = sim("copter_drag_nognss")
    result = solve("copter_drag_nognss", drag_linear_per_s=0.35, drag_quadratic_per_m=0.0)
    t = result.t_s
    err = np.degrees(np.abs((result.euler_rad - run.truth.euler_rad + math.pi) % (2 * math.pi) - math.pi))
    sigma = np.degrees(result.sigma_rpy_rad)
    flying = (t > 30.0) & (t < 160.0)
    # THEN roll and pitch lie within 2 sigma most of the time (measured 0.95 / 0.89; 0.75 / 0.58
    # when gusts were not in the air velocity's process noise, and the drag aid read them as tilt)
    inside = np.mean(err[flying, :2] < 2.0 * sigma[flying, :2], axis=0)
    assert inside.min() > 0.8, inside


def test_a_declination_off_the_wmm_is_learned_where_gnss_shows_the_yaw() -> None:
    # GIVEN the copter_drag flight (GNSS, legs and turns), once in the WMM's field and once in a field
    # that points 1 deg east of it (a crustal anomaly)
    learned = {}
    for name in ("copter_drag", "declination_off"):
        run = sim(name)
        params = params_for_site(run)
        est = Estimator(params)
        run_scenario(run, params, estimator=est)
        learned[name] = math.degrees(est.get_state().declination_correction_rad)
    # THEN the declination correction moves toward the anomaly (measured +0.48 deg in 3 min), and
    # stays near zero where the WMM is right (measured -0.03 deg)
    assert learned["declination_off"] > 0.3
    assert abs(learned["copter_drag"]) < 0.15


def test_hard_iron_does_not_soak_up_heading_when_not_rotating() -> None:
    # GIVEN a still vehicle with a factory seed of the hard iron that is 50 mG wrong
    run = sim("static", duration_s=120.0)
    seed = tuple(np.asarray(run.truth.mag_hard_iron_gauss) + np.array([0.05, 0.0, 0.0]))
    result = solve("static", duration_s=120.0, mag_bias_initial_gauss=seed)
    # THEN the estimate stays at the seed (unobservable without rotation): no fake learning
    drift = np.abs(result.mag_bias_gauss[-1] - np.asarray(seed))
    assert drift.max() < 2e-3
    assert not has(result.flags, HealthFlags.MAG_BIAS_LEARNING).any()


def test_magnetometer_units_are_a_parameter() -> None:
    run = sim("maneuver", duration_s=40.0)
    p = params_for_site(run)
    gauss = run_batch(
        p, run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2, run.mag.t_s, run.mag.field_gauss
    )
    mgauss = run_batch(
        dataclasses.replace(p, mag_unit="milligauss"),
        run.imu.t_s,
        run.imu.gyro_rad_s,
        run.imu.accel_m_s2,
        run.mag.t_s,
        run.mag.field_gauss * 1000.0,
    )
    np.testing.assert_allclose(mgauss.quat_wxyz, gauss.quat_wxyz, atol=1e-9)


def test_a_learned_site_is_saved_and_restored_with_the_state() -> None:
    # GIVEN an estimator started without a site that learns one mid-run (as from a GPS fix)
    run = sim("maneuver", duration_s=30.0)
    site = params_for_site(run)
    p = dataclasses.replace(site, latitude_deg=None, longitude_deg=None, altitude_m=None)
    half = run.imu.t_s.size // 2
    mag_half = int(np.searchsorted(run.mag.t_s, run.imu.t_s[half - 1], side="right"))
    first = (run.imu.t_s[:half], run.imu.gyro_rad_s[:half], run.imu.accel_m_s2[:half])
    rest = (run.imu.t_s[half:], run.imu.gyro_rad_s[half:], run.imu.accel_m_s2[half:])
    est = Estimator(p)
    run_batch(None, *first, run.mag.t_s[:mag_half], run.mag.field_gauss[:mag_half], estimator=est)
    assert site.latitude_deg is not None and site.longitude_deg is not None
    est.set_site(site.latitude_deg, site.longitude_deg, site.altitude_m or 0.0, site.decimal_year)
    saved = est.get_state()
    # WHEN a fresh estimator of the same (site-less) configuration is restored from the saved state
    restored = Estimator(p)
    restored.set_state(saved)
    # THEN it has the site, and continues exactly as the original
    assert restored.params.latitude_deg == site.latitude_deg
    assert restored.output().flags & HealthFlags.SITE_UNKNOWN == 0
    tail = (run.mag.t_s[mag_half:], run.mag.field_gauss[mag_half:])
    a = run_batch(None, *rest, *tail, estimator=est)
    b = run_batch(None, *rest, *tail, estimator=restored)
    assert np.array_equal(a.quat_wxyz, b.quat_wxyz)
    # AND restoring a state saved before the site was learned takes the site away again
    restored.set_state(Estimator(p).get_state())
    assert restored.params.latitude_deg is None


def test_a_new_declination_prior_forgets_the_correction_learned_against_the_old_one() -> None:
    # GIVEN an aligned estimator at a site, with a declination correction of 0.3 deg learned
    run = sim("maneuver", duration_s=30.0)
    p = params_for_site(run)
    est = Estimator(p)
    args = (run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2, run.mag.t_s, run.mag.field_gauss)
    run_batch(None, *args, estimator=est)
    s = est.get_state()
    correction = math.radians(0.3)
    s.declination_correction_rad = correction
    est.set_state(s)
    old_decl = s.declination_rad
    yaw_before = est.output().euler_rad[2]
    assert p.latitude_deg is not None and p.longitude_deg is not None
    # WHEN the same site is set again (the same prior) THEN nothing moves
    est.set_site(p.latitude_deg, p.longitude_deg, p.altitude_m or 0.0, p.decimal_year)
    assert est.get_state().declination_correction_rad == correction
    assert est.output().euler_rad[2] == pytest.approx(yaw_before, abs=1e-12)
    # WHEN a site 5 deg of longitude east is set (a new WMM declination)
    est.set_site(p.latitude_deg, p.longitude_deg + 5.0, p.altitude_m or 0.0, p.decimal_year)
    after = est.get_state()
    # THEN the correction is gone, its variance is the prior's, and the heading turned by the whole
    # change of the declination in use (the prior's change less the forgotten correction)
    assert after.declination_correction_rad == 0.0
    i = DECLINATION.start
    assert after.filt.covariance[i, i] == pytest.approx(math.radians(p.mag_declination_sigma_deg) ** 2)
    assert not np.any(after.filt.covariance[i, :i]) and not np.any(after.filt.covariance[i, i + 1 :])
    turn = math.remainder(after.declination_rad - old_decl - correction, 2 * math.pi)
    assert abs(turn) > math.radians(0.5)  # the site move really changed the declination
    yaw_step = math.remainder(est.output().euler_rad[2] - yaw_before, 2 * math.pi)
    assert yaw_step == pytest.approx(turn, abs=1e-9)


def test_deterministic_and_save_restore_reproduces_exactly() -> None:
    run = sim("maneuver", duration_s=60.0)
    p = params_for_site(run)
    args = (run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2, run.mag.t_s, run.mag.field_gauss)
    a = run_batch(p, *args)
    b = run_batch(p, *args)
    assert np.array_equal(a.quat_wxyz, b.quat_wxyz)
    # Save mid-run, continue two ways: the original and a fresh estimator restored from the copy.
    half = run.imu.t_s.size // 2
    mag_half = int(np.searchsorted(run.mag.t_s, run.imu.t_s[half - 1], side="right"))
    est = Estimator(p)
    run_batch(
        None,
        run.imu.t_s[:half],
        run.imu.gyro_rad_s[:half],
        run.imu.accel_m_s2[:half],
        run.mag.t_s[:mag_half],
        run.mag.field_gauss[:mag_half],
        estimator=est,
    )
    saved = est.get_state()
    rest = (
        run.imu.t_s[half:],
        run.imu.gyro_rad_s[half:],
        run.imu.accel_m_s2[half:],
        run.mag.t_s[mag_half:],
        run.mag.field_gauss[mag_half:],
    )
    continued = run_batch(None, *rest, estimator=est)
    restored_est = Estimator(p)
    restored_est.set_state(saved)
    restored = run_batch(None, *rest, estimator=restored_est)
    assert np.array_equal(continued.quat_wxyz, restored.quat_wxyz)
    assert np.array_equal(continued.altitude_amsl_m, restored.altitude_amsl_m)
    np.testing.assert_array_equal(continued.quat_wxyz[-1], a.quat_wxyz[-1])


def test_time_problems_are_rejected_counted_and_flagged() -> None:
    est = Estimator(EstimatorParams(latitude_deg=45.0, longitude_deg=7.0, altitude_m=300.0))
    g = (0.0, 0.0, -9.806)
    for k in range(1, 801):
        est.push_imu(k * 0.005, (0.0, 0.0, 0.0), g)
    assert est.aligned
    assert not est.push_imu(4.0, (0.0, 0.0, 0.0), g)  # repeat
    assert not est.push_imu(3.999, (0.0, 0.0, 0.0), g)  # small step back
    assert est.counters["imu_rejected_time"] == 2
    assert est.output().flags & HealthFlags.BAD_INPUT
    assert est.push_imu(4.5, (0.0, 0.0, 0.0), g)  # 0.5 s gap: a time jump, not integrated
    assert est.counters["imu_time_jumps"] == 1
    assert est.output().flags & HealthFlags.TIME_JUMP
    est.push_imu(0.01, (0.0, 0.0, 0.0), g)  # autopilot reboot: time restarts
    assert est.counters["imu_time_resets"] == 1
    for k in range(3, 400):
        assert est.push_imu(k * 0.005, (0.0, 0.0, 0.0), g)
    out = est.output()
    assert all(math.isfinite(v) for v in out.quaternion_wxyz)
    assert out.flags & HealthFlags.ATTITUDE_VALID


def test_params_are_validated_with_the_name_of_the_bad_key() -> None:
    with pytest.raises(ValueError, match="filter_rate_hz"):
        EstimatorParams(filter_rate_hz=0.0)
    with pytest.raises(ValueError, match="gyro_bias_tau_s"):
        EstimatorParams(gyro_bias_tau_s=(1.0, 2.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="latitude_deg"):
        EstimatorParams(latitude_deg=123.0)
    with pytest.raises(ValueError, match="mag_unit"):
        EstimatorParams(mag_unit="furlong")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="baro_noise_m"):
        EstimatorParams(baro_noise_m=float("nan"))


def test_baro_inertial_channel_tracks_height_and_climb_rate() -> None:
    # GIVEN the manoeuvre's climb to ~20 m and descent, WHEN baro height is fused
    run = sim("maneuver")
    result = solve("maneuver")
    late = result.t_s > 5.0
    climb_truth = -np.asarray(run.truth.vel_ned_m_s)[:, 2]
    # THEN climb rate (never measured directly) follows truth, and height stays on it
    climb_err = result.climb_rate_m_s[late] - climb_truth[late]
    assert np.sqrt(np.mean(climb_err**2)) < 0.3
    assert np.abs(climb_truth).max() > 2.0  # it really climbed
    alt_err = result.altitude_amsl_m[late] - np.asarray(run.truth.alt_m)[late]
    assert np.abs(alt_err).max() < 2.5
    assert has(result.flags, HealthFlags.ALTITUDE_VALID)[late].mean() > 0.99


def test_horizontal_constraint_keeps_covariance_bounded() -> None:
    # GIVEN no GNSS, WHEN an hour-like stretch passes (here 5 min still), THEN with the constraint
    # the horizontal position/velocity variance stays bounded; without it, it grows without limit.
    run = sim("static")
    variances = {}
    for enabled in (True, False):
        est = Estimator(params_for_site(run, enable_horizontal_constraint=enabled))
        run_batch(None, run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2, estimator=est)
        variances[enabled] = np.diag(est.covariance)[:5]
    assert variances[True][3] < 30.0  # velocity variance (m/s)^2
    assert variances[True][0] < 1e6  # position variance m^2
    assert variances[False][0] > 100 * variances[True][0]


def test_aid_status_snapshot_copies_every_field() -> None:
    import dataclasses

    from mav_ahrs.core.kalman import AidStatus

    # GIVEN a status with every field away from its default
    values = {"name": "x", "innovation": (1.0,), "innovation_variance": (2.0,), "test_ratio": 0.5,
              "fused": True, "rejected": True, "reject_reason": "r", "time_last_fused_s": 3.0,
              "fused_count": 4, "rejected_count": 5, "active": True}  # fmt: skip
    assert set(values) == {f.name for f in dataclasses.fields(AidStatus)}  # a new field must be added here
    status = AidStatus(**values)
    # WHEN it is snapshot, THEN the copy is equal and separate
    snap = status.snapshot()
    assert dataclasses.asdict(snap) == values and snap is not status
    status.fused_count += 1
    assert snap.fused_count == 4


def test_output_sigmas_are_those_of_the_covariance_after_every_fusion_of_the_step() -> None:
    # GIVEN an aligned estimator fed a still IMU and a compass on every filter step
    est = Estimator(EstimatorParams())
    for i in range(800):
        t = i * 0.005
        est.push_imu(t, (0.0, 0.0, 0.0), (0.3, -0.2, -9.80665))
        if i % 4 == 0:
            est.push_mag(t, (0.2, 0.0, 0.45))
        # THEN after each step the reported sigmas follow the P the step ended with (the mag fusion's
        # tilt check used to cache the sigmas of P before the heading update until the next step)
        if est.aligned and i % 4 == 0:
            out = est.output()
            fresh = est._attitude_sigmas()
            assert (out.sigma_roll_rad, out.sigma_pitch_rad, out.sigma_yaw_rad) == fresh, (t, fresh)
    assert est.counters["filter_steps"] > 10
