"""GIVEN/WHEN/THEN spec of the barometric height aid's control (mav_ahrs/core/aid_sources/baro_height.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mav_ahrs import Estimator, EstimatorParams, HealthFlags
from mav_ahrs.core.aid_sources.baro_height import BaroHeightControl, observe
from mav_ahrs.core.state import POS_D, VEL_D


def test_the_first_sample_starts_the_channel_and_later_ones_are_fused() -> None:
    # GIVEN a fresh control
    control = BaroHeightControl(EstimatorParams())
    # THEN the first sample sets the height, and once started every sample is fused
    assert control.action() == "start"
    control.started = True
    assert control.action() == "fuse"


def test_disabled_refuses_every_sample() -> None:
    control = BaroHeightControl(EstimatorParams(enable_baro_aid=False))
    assert control.action() == "disabled"
    control.started = True
    assert control.action() == "disabled"


def test_the_timeout_is_the_configured_one() -> None:
    control = BaroHeightControl(EstimatorParams(baro_timeout_s=0.5))
    assert control.within_timeout(10.0, 9.5) and not control.within_timeout(10.0, 9.4)
    assert not control.within_timeout(10.0, None)


def test_the_observation_is_height_minus_nominal_with_minus_one_on_down() -> None:
    obs = observe(100.0, 101.5, 0.16)
    assert obs.residual.tolist() == [1.5]
    assert obs.jacobian[0, POS_D] == -1.0 and np.count_nonzero(obs.jacobian) == 1
    assert obs.noise_variance.tolist() == [0.16]


def test_an_old_sample_is_compared_with_the_height_of_its_time() -> None:
    # GIVEN a vehicle at 100 m climbing at 2 m/s (v_D = -2) and a baro sample sensed 0.1 s ago
    obs = observe(100.0, 99.8, 0.16, velocity_down_m_s=-2.0, age_s=0.1)
    # THEN the sample agrees with the height of 0.1 s ago (99.8 m): no residual, and an error in
    # the climb rate moves the predicted height by the age
    assert abs(obs.residual[0]) < 1e-12
    assert obs.jacobian[0, POS_D] == -1.0 and obs.jacobian[0, VEL_D] == 0.1


def test_a_climb_is_not_followed_late_when_the_baro_waits_for_the_filter_step() -> None:
    # GIVEN an estimator at its default filter rate (12.5 Hz, slower than the IMU: a 10 Hz baro
    # sample waits up to 80 ms for its step, and reads its default latency late), at rest for 10 s,
    # then 3 s at 1 m/s^2 up, then a steady 3 m/s climb; the accelerometer reads the normal gravity of
    # the height plus the acceleration
    from mav_ahrs.core.baro import pressure_from_altitude
    from mav_ahrs.core.earth import normal_gravity

    def height_and_accel(t: float) -> tuple[float, float]:
        if t < 10.0:
            return 0.0, 0.0
        if t < 13.0:
            return 0.5 * (t - 10.0) ** 2, 1.0
        return 4.5 + 3.0 * (t - 13.0), 0.0

    p = EstimatorParams(latitude_deg=47.0, longitude_deg=8.0, altitude_m=0.0)
    est = Estimator(p)
    worst = 0.0
    for k in range(200 * 40):
        t = k * 0.005
        h, a = height_and_accel(t)
        est.push_imu(t, (0.0, 0.0, 0.0), (0.0, 0.0, -a - normal_gravity(math.radians(47.0), h)))
        if k % 20 == 0:  # the baro senses the height of baro_delay_s before its stamp
            est.push_baro(t, pressure_from_altitude(height_and_accel(t - p.baro_delay_s)[0]))
        if t > 20.0:
            worst = max(worst, abs(est.output().altitude_amsl_m - h))
    # THEN the height in the climb is within 5 cm of the truth (taking each sample as of its filter
    # step, without the latency, trailed by 24 cm on average and 30 cm at worst)
    assert worst < 0.05, worst


def test_a_sample_older_than_the_timeout_is_refused_and_counted() -> None:
    # GIVEN a still estimator at 200 Hz with a 10 Hz baro for 10 s, then 10 s without baro
    from mav_ahrs.core.baro import pressure_from_altitude

    est = Estimator(EstimatorParams(latitude_deg=47.0, longitude_deg=8.0, altitude_m=0.0))
    for k in range(4000):
        t = k * 0.005
        est.push_imu(t, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665))
        if k % 20 == 0 and t <= 10.0:
            est.push_baro(t, 101325.0)
    before = est.output().altitude_amsl_m
    # WHEN a sample arrives stamped 8 s behind the IMU (after the last one, so in order) with a
    # 100 m different height
    accepted = est.push_baro(12.0, pressure_from_altitude(100.0))
    for k in range(4000, 4100):
        est.push_imu(k * 0.005, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665))
    # THEN it is refused and counted, and the height did not move
    assert not accepted
    assert est.counters["baro_rejected_time"] == 1
    assert abs(est.output().altitude_amsl_m - before) < 0.05


def test_altitude_validity_follows_the_timeout_in_the_estimator() -> None:
    # GIVEN a level, still estimator with baro at 10 Hz and a 0.5 s baro timeout
    p = dataclasses.replace(EstimatorParams(latitude_deg=47.0, longitude_deg=8.0), baro_timeout_s=0.5)
    est = Estimator(p)
    t = 0.0
    for k in range(2000):  # 10 s at 200 Hz
        t = k * 0.005
        est.push_imu(t, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665))
        if k % 20 == 0:
            est.push_baro(t, 101325.0)
    # THEN altitude is valid while samples arrive
    assert est.output().flags & HealthFlags.ALTITUDE_VALID
    # WHEN the baro stops for longer than the timeout
    for k in range(2000, 2000 + 200):  # 1 s
        est.push_imu(k * 0.005, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665))
    # THEN it is no longer flagged valid, and NO_BARO is set
    flags = est.output().flags
    assert not flags & HealthFlags.ALTITUDE_VALID and flags & HealthFlags.NO_BARO
