"""GIVEN/WHEN/THEN spec of the barometric height aid's control (mav_ahrs/core/aid_sources/baro_height.py)."""

from __future__ import annotations

import dataclasses

import numpy as np

from mav_ahrs import Estimator, EstimatorParams, HealthFlags
from mav_ahrs.core.aid_sources.baro_height import BaroHeightControl, observe
from mav_ahrs.core.state import POS_D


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
