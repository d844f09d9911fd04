"""The wind-shear states (mav_ahrs.core.wind_shear): learned in a climb through a wind that grows with
height, held at zero while the velocity is the ground's."""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np

from mav_ahrs import Estimator
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.state import WIND_SHEAR
from mav_ahrs.replay.sitl_eval import SCENARIO_PARAMS, params_for_site, run_scenario, score
from sitl import simulate

OFF = {"wind_shear_sigma_per_s": 1e-9}  # the states there, but with no room to move


@cache
def _run(scenario: str, shear_on: bool) -> tuple[Any, Any, list[tuple[float, tuple[float, float]]]]:
    """The scenario's run, its score, and the shear the velocity sees (at its height) at each output."""
    run = simulate(scenario, seed=1)
    params = params_for_site(run, **SCENARIO_PARAMS.get(scenario, {}), **({} if shear_on else OFF))
    est = Estimator(params)
    shear: list[tuple[float, tuple[float, float]]] = []

    def keep(_i: int, out: Any) -> None:
        x = est._s.nominal
        shear.append(
            (
                out.time_s,
                (x.wind_shear_per_s[0] * x.wind_shear_factor, x.wind_shear_per_s[1] * x.wind_shear_factor),
            )
        )

    result = run_scenario(run, params, keep, est)
    return run, score(run, result), shear


def test_given_a_climb_through_a_growing_wind_then_the_shear_is_learned_and_tilt_holds() -> None:
    # GIVEN a multirotor without GNSS climbing to 30 m and 50 m, then descending, in a 7 m/s wind
    # from 300 deg that grows as sqrt(h / 60 m) (ArduPilot SITL's profile)
    _, with_shear, shear = _run("copter_shear", True)
    _, without, _ = _run("copter_shear", False)
    # THEN tilt is markedly better with the shear states than without (on this seed 0.67 vs 0.87 deg)
    assert with_shear.roll_pitch_rmse_deg < 0.85 * without.roll_pitch_rmse_deg
    assert with_shear.roll_pitch_max_deg < without.roll_pitch_max_deg
    # AND after the first climb (hovering at 30 m) the learned dw/dh points along the wind, about
    # its true size there: (-3.5, 6.06) m/s / (2 sqrt(60 m * 30 m)) = (-0.041, 0.071) /s
    t = np.array([s[0] for s in shear])
    sh = np.array([s[1] for s in shear])
    at_30m = (t > 30.0) & (t < 44.0)
    north, east = sh[at_30m].mean(axis=0)
    assert north < 0.0 < east
    assert 0.02 < math.hypot(north, east) < 0.25
    # AND hovering at 5.4 m after the descent, it is larger, as the profile's is (0.194 /s there,
    # 2.4 times its 30 m value; measured 0.28 against 0.060 at 30 m with the estimator's default
    # log-law shape, 0.15 against 0.076 with the sqrt shape, 0.105 against 0.083 with a shear that
    # does not depend on the height)
    at_5m = (t > 98.0) & (t < 110.0)
    assert math.hypot(*sh[at_5m].mean(axis=0)) > 1.6 * math.hypot(north, east)
    # AND on the ground, before take-off, there is no shear at all
    assert not sh[t < 14.0].any()


def test_given_a_ground_velocity_then_the_shear_is_held_at_zero_with_its_prior() -> None:
    # GIVEN a flight with GNSS (the velocity is the ground's all along)
    run = simulate("maneuver", seed=1)
    params = params_for_site(run)
    est = Estimator(params)
    seen: list[tuple[float, float]] = []
    run_scenario(run, params, lambda i, out: seen.append(est._s.nominal.wind_shear_per_s), est)
    # THEN the shear never moved, and its covariance is its prior with no correlations
    assert not np.any(seen)
    cov = est._s.filt.covariance
    block = cov[WIND_SHEAR, WIND_SHEAR]
    assert np.allclose(block, np.eye(2) * params.wind_shear_sigma_per_s**2)
    others = np.delete(cov[WIND_SHEAR, :], np.r_[WIND_SHEAR], axis=1)
    assert not others.any()


def test_given_a_bad_shear_parameter_then_the_config_is_refused() -> None:
    for name in ("wind_shear_sigma_per_s", "wind_shear_height_scale_m"):
        for bad in (0.0, -1.0, math.nan):
            try:
                EstimatorParams(**{name: bad})
            except ValueError as e:
                assert name in str(e)
            else:
                raise AssertionError(f"{name}={bad} accepted")
    for bad in (-0.1, 1.5, math.nan):
        try:
            EstimatorParams(wind_shear_profile_exponent=bad)
        except ValueError as e:
            assert "wind_shear_profile_exponent" in str(e)
        else:
            raise AssertionError(f"wind_shear_profile_exponent={bad} accepted")
