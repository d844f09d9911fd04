"""GIVEN/WHEN/THEN spec of the barometric height aid's control (mav_ahrs/core/aid_sources/baro_height.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from aid_harness import Harness, learns_mag_bias

from mav_ahrs import Estimator, EstimatorParams, HealthFlags
from mav_ahrs.core.aid_sources.baro_height import BaroHeightControl, observe
from mav_ahrs.core.state import POS_D, VEL_D


def test_the_first_sample_starts_the_channel_and_later_ones_are_fused() -> None:
    """GIVEN a fresh control WHEN samples come THEN the first starts the channel, later ones fuse."""
    control = BaroHeightControl(EstimatorParams())
    # THEN the first sample sets the height, and once started every sample is fused
    assert control.action() == "start"
    control.started = True
    assert control.action() == "fuse"


def test_disabled_refuses_every_sample() -> None:
    """GIVEN enable_baro_aid=False WHEN samples come, started or not THEN every one is refused."""
    control = BaroHeightControl(EstimatorParams(enable_baro_aid=False))
    assert control.action() == "disabled"
    control.started = True
    assert control.action() == "disabled"


def test_the_timeout_is_the_configured_one() -> None:
    """GIVEN baro_timeout_s=0.5 WHEN a sample is 0.5 s / 0.6 s old THEN the height is / is not aided,
    and a sample stamped that far behind the IMU is / is not refused as too old."""
    control = BaroHeightControl(EstimatorParams(baro_timeout_s=0.5))
    assert control.within_timeout(10.0, 9.5) and not control.within_timeout(10.0, 9.4)
    assert not control.within_timeout(10.0, None)
    assert not control.too_old(10.0, 9.5) and control.too_old(10.0, 9.4)
    assert not control.too_old(None, 9.0)  # no IMU yet: nothing to be behind


def test_the_observation_is_height_minus_nominal_with_minus_one_on_down() -> None:
    """GIVEN a nominal height of 100 m WHEN the baro says 101.5 m THEN the residual is +1.5 m and H has
    -1 on the down position error (height = -down) and nothing else."""
    obs = observe(100.0, 101.5, 0.16)
    assert obs.residual.tolist() == [1.5]
    assert obs.jacobian[0, POS_D] == -1.0 and np.count_nonzero(obs.jacobian) == 1
    assert obs.noise_variance.tolist() == [0.16]


def test_an_old_sample_is_compared_with_the_height_of_its_time() -> None:
    """GIVEN/WHEN/THEN below: a sample's age takes the height back along the climb rate."""
    # GIVEN a vehicle at 100 m climbing at 2 m/s (v_D = -2) and a baro sample sensed 0.1 s ago
    obs = observe(100.0, 99.8, 0.16, velocity_down_m_s=-2.0, age_s=0.1)
    # THEN the sample agrees with the height of 0.1 s ago (99.8 m): no residual, and an error in
    # the climb rate moves the predicted height by the age
    assert abs(obs.residual[0]) < 1e-12
    assert obs.jacobian[0, POS_D] == -1.0 and obs.jacobian[0, VEL_D] == 0.1


def test_a_climb_is_not_followed_late_when_the_baro_waits_for_the_filter_step() -> None:
    """GIVEN a climb WHEN the baro's samples wait for the filter step THEN the height does not lag."""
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
    """GIVEN a still estimator WHEN a sample comes stamped 8 s behind the IMU THEN it is refused."""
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
    """GIVEN baro at 10 Hz WHEN it stops for longer than the timeout THEN the altitude is invalid."""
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


def test_given_an_unstarted_channel_when_the_first_sample_comes_then_its_height_is_taken() -> None:
    """GIVEN an aligned filter whose vertical channel was never baro-aided (height 400 m, correlated
    with the climb rate) WHEN a 412 m sample comes THEN the height and the power-on height become
    412 m, the down position forgets its correlations and takes the baro's variance, and the
    channel is started (no 12 m step fused through the gain)."""
    h = Harness()
    baro = h.s.baro
    assert baro is not None and not baro.started
    cov = h.s.filt.covariance
    cov[POS_D, VEL_D] = cov[VEL_D, POS_D] = 0.05
    baro.step(h.ctx, (99.95, 412.0))
    assert h.s.nominal.height_m == 412.0 and h.s.power_on_height_m == 412.0
    assert cov[POS_D, POS_D] == h.params.baro_noise_m**2
    assert cov[POS_D, VEL_D] == 0.0 and cov[VEL_D, POS_D] == 0.0
    assert baro.started and h.s.status["baro_height"].fused and h.fused == []


def test_given_a_started_channel_when_a_sample_comes_then_it_is_fused_without_the_hard_iron() -> None:
    """GIVEN a started channel at 400 m WHEN a 400.5 m sample comes THEN it is gated and fused with the
    hard iron masked out, and the height moves toward it, not onto it."""
    h = Harness()
    baro = h.s.baro
    assert baro is not None
    baro.started = True
    baro.step(h.ctx, (99.95, 400.5))
    (obs, mask), = h.fused
    assert not learns_mag_bias(mask)
    assert 400.0 < h.s.nominal.height_m < 400.5
    # the sample waited 50 ms and the sensor lags baro_delay_s: compared with the height of then
    assert obs.jacobian[0, VEL_D] == pytest.approx(0.05 + h.params.baro_delay_s)


def test_given_a_started_channel_when_a_sample_jumps_50_m_then_the_gate_refuses_it() -> None:
    """GIVEN a started channel with a 1 m height sigma WHEN a sample 50 m off comes THEN it is rejected
    by the innovation gate, and the height does not move."""
    h = Harness()
    baro = h.s.baro
    assert baro is not None
    baro.started = True
    baro.step(h.ctx, (100.0, 450.0))
    status = h.s.status["baro_height"]
    assert status.rejected and status.reject_reason == "innovation gate"
    assert h.s.nominal.height_m == 400.0 and h.fused == []


def test_given_the_aid_disabled_when_a_sample_comes_then_it_is_refused_and_inactive() -> None:
    """GIVEN enable_baro_aid=False WHEN a sample comes to the filter step THEN the status is inactive
    and rejected as "disabled", and the height is untouched."""
    h = Harness(dataclasses.replace(Harness().params, enable_baro_aid=False))
    assert h.s.baro is not None
    h.s.baro.step(h.ctx, (100.0, 420.0))
    status = h.s.status["baro_height"]
    assert not status.active and status.reject_reason == "disabled" and h.s.nominal.height_m == 400.0
