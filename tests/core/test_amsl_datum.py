"""The AMSL datum (mav_ahrs.core.amsl_datum): altitude_amsl on the GNSS's MSL altitude while the
baro-inertial height stays the ISA pressure altitude; in our SITL on a high-pressure day and on a
real Pixhawk log whose pressure altitude reads 64 m below its GNSS altitude."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mav_ahrs import HealthFlags
from mav_ahrs.core.amsl_datum import RECOVERY_S, AmslDatum
from mav_ahrs.core.baro import altitude_from_pressure
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.replay.sitl_eval import SCENARIO_PARAMS, params_for_site, run_scenario, true_pressure_altitude
from sitl import simulate

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
LOG171 = REAL / "pixhawk_copter33_log171.bin"


def _datum(**kw: object) -> AmslDatum:
    return AmslDatum(dataclasses.replace(EstimatorParams(), **kw))  # type: ignore[arg-type]


def test_the_first_fix_sets_the_datum_and_later_fixes_average_their_noise() -> None:
    rng = np.random.default_rng(4)
    d = _datum()
    assert d.offset_m is None and d.amsl_m(500.0) == 500.0  # no fix: AMSL is the pressure altitude
    true_offset = -64.0  # pressure altitude 64 m below MSL, as log171's
    assert d.update(0.0, 526.0 + rng.normal(0.0, 0.1), 590.0 + rng.normal(0.0, 2.0), None) == "start"
    first_error = abs(d.offset_m - true_offset)  # type: ignore[operator]
    for k in range(1, 600):  # 2 min at 5 Hz, 2 m of white altitude noise
        assert d.update(0.2 * k, 526.0, 590.0 + rng.normal(0.0, 2.0), None) == "fused"
    assert abs(d.amsl_m(526.0) - 590.0) < 0.6, d.offset_m
    assert d.sigma_m < 0.5 and d.fused == 599 and d.starts == 1
    # the average beats the one fix it started from (measured: 0.007 m against 0.28 m)
    assert abs(d.amsl_m(526.0) - 590.0) < first_error


def test_the_receivers_vertical_accuracy_weighs_a_fix_when_it_is_worse_than_the_floor() -> None:
    sharp, blurred = _datum(), _datum()
    for d, vacc in ((sharp, 0.3), (blurred, 8.0)):
        d.update(0.0, 100.0, 100.0, vacc)
        d.update(60.0, 100.0, 90.0, vacc)  # a fix 10 m off, a minute later
    assert blurred.offset_m is not None and sharp.offset_m is not None
    # The 2 m floor caps the sharp receiver's weight; 8 m vAcc weighs less than that.
    assert 0.0 < blurred.offset_m < sharp.offset_m


def test_an_outlier_is_gated_and_a_lasting_change_restarts_the_datum() -> None:
    d = _datum()
    for k in range(300):
        d.update(0.2 * k, 10.0, 0.0, None)
    assert d.offset_m == pytest.approx(10.0)
    assert d.update(60.0, 10.0, -40.0, None) == "rejected"  # a 50 m glitch
    assert d.offset_m == pytest.approx(10.0) and d.rejected == 1
    # The baro restarted elsewhere: the new offset lasts, so after RECOVERY_S it is taken
    t = 60.2
    while t < 60.0 + RECOVERY_S + 1.0:
        d.update(t, 60.0, 0.0, None)
        t += 0.2
    assert d.starts == 2 and d.offset_m == pytest.approx(60.0)


def test_switched_off_or_fed_non_finite_values_it_keeps_no_datum() -> None:
    off = _datum(enable_gnss_amsl=False)
    assert off.update(0.0, 526.0, 590.0, None) == "rejected" and off.offset_m is None
    on = _datum()
    assert on.update(0.0, math.nan, 590.0, None) == "rejected" and on.offset_m is None
    assert on.update(0.0, 526.0, math.inf, None) == "rejected" and on.offset_m is None


@pytest.fixture(scope="module")
def qnh_run():  # type: ignore[no-untyped-def]
    run = simulate("copter_qnh", seed=1, duration_s=45.0)
    datumed = run_scenario(run, params_for_site(run, **SCENARIO_PARAMS["copter_qnh"]))
    plain = run_scenario(run, params_for_site(run, enable_gnss_amsl=False, **SCENARIO_PARAMS["copter_qnh"]))
    return run, datumed, plain


def test_on_a_high_pressure_day_amsl_is_the_gnss_s_and_the_baro_channel_the_pressure(qnh_run) -> None:  # type: ignore[no-untyped-def]
    run, res, _ = qnh_run
    truth = np.asarray(run.truth.alt_m)
    pressure_truth = true_pressure_altitude(run)
    flagged = (res.flags & int(HealthFlags.AMSL_FROM_GNSS)) != 0
    valid = (res.flags & int(HealthFlags.ALTITUDE_VALID)) != 0
    # GIVEN QNH 1021 hPa: the true pressure altitude is ~64 m below the AMSL height
    assert np.all(np.abs(truth - pressure_truth - 64.0) < 1.0)
    # THEN the flag comes with the first fix after alignment and stays
    first = int(np.argmax(flagged))
    assert flagged[first:].all() and not flagged[:first].any() and res.t_s[first] < 3.0
    late = valid & flagged & (res.t_s > 10.0)
    # AND altitude_amsl is within the GNSS's vertical error of the truth (1 m slow + white noise)
    assert np.sqrt(np.mean((res.altitude_amsl_m[late] - truth[late]) ** 2)) < 2.5
    # AND the baro-inertial height follows the pressure altitude, not the GNSS
    assert np.sqrt(np.mean((res.pressure_altitude_m[late] - pressure_truth[late]) ** 2)) < 0.6
    # AND the height relative to power-on is the baro-inertial one's: the datum does not move it
    power_on = res.pressure_altitude_m[late] - res.altitude_relative_m[late]
    assert np.ptp(power_on) < 1e-6


def test_switched_off_amsl_is_the_pressure_altitude_and_nothing_else_changes(qnh_run) -> None:  # type: ignore[no-untyped-def]
    _, datumed, plain = qnh_run
    assert not (plain.flags & int(HealthFlags.AMSL_FROM_GNSS)).any()
    assert np.array_equal(plain.altitude_amsl_m, plain.pressure_altitude_m)
    # The datum moves no state: attitude, baro-inertial height and sigma are the same to the bit
    for name in ("quat_wxyz", "pressure_altitude_m", "climb_rate_m_s", "sigma_rpy_rad", "gyro_bias_rad_s"):
        assert np.array_equal(getattr(datumed, name), getattr(plain, name)), name
    assert np.array_equal(datumed.flags & ~int(HealthFlags.AMSL_FROM_GNSS), plain.flags)


@pytest.mark.skipif(not LOG171.exists(), reason="shared/data/real not beside the checkout")
def test_a_real_pixhawk_whose_pressure_altitude_reads_64_m_low_gets_its_gnss_msl_altitude() -> None:
    from pymavlink import mavutil

    from mav_ahrs.replay.engine import ReplayOptions, replay_log

    # GIVEN log171 on the ground, disarmed, from its first 3-D fix (45.1 s) to 60 s: independently,
    # what its sensors said
    log = mavutil.mavlink_connection(str(LOG171))
    gps_alt, press = [], []
    while (m := log.recv_match(type=["GPS", "BARO"])) is not None:
        boot_ms = m.T if m.get_type() == "GPS" else m.TimeMS  # this firmware's GPS.TimeMS is GPS time
        if boot_ms > 60_000:
            break
        if m.get_type() == "GPS" and m.Status >= 3 and boot_ms > 46_000:
            gps_alt.append(m.Alt)
        elif m.get_type() == "BARO" and boot_ms > 46_000:
            press.append(m.Press)
    gps_msl = float(np.median(gps_alt))
    isa = float(np.median([altitude_from_pressure(p) for p in press]))
    assert gps_msl - isa > 50.0  # the day's weather: 64 m
    # WHEN replayed
    sol = replay_log(LOG171, ReplayOptions(window_s=(0.0, 60.0))).solution
    ground = (sol.t_s > 46.0) & (sol.t_s < 60.0)
    assert ((sol.flags[ground] & int(HealthFlags.AMSL_FROM_GNSS)) != 0).all()
    # THEN altitude_amsl is the GNSS's MSL altitude and the baro-inertial height the ISA one
    assert abs(float(np.median(sol.altitude_amsl_m[ground])) - gps_msl) < 2.0
    assert abs(float(np.median(sol.pressure_altitude_m[ground])) - isa) < 1.0
