"""The in-flight hard-iron learner (mav_ahrs.core.mag_learner) and its hand-off to the filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mav_ahrs.core import mag_learner as ml
from mav_ahrs.replay.ardupilot import ARDUPILOT_DIR

# Helsinki-like field: 150 mG horizontal, 500 mG down (NED, gauss).
FIELD_NED = np.array([0.145, 0.026, 0.504])
HARD_IRON = np.array([0.120, -0.080, 0.090])


def _flight(yaw_span_deg: float, n: int = 600, tilt_deg: float = 12.0, seed: int = 1):
    """Raw samples of a vehicle yawing through ``yaw_span_deg`` with +-tilt_deg of roll/pitch."""
    rng = np.random.default_rng(seed)
    yaw = np.radians(np.linspace(0.0, yaw_span_deg, n))
    roll = np.radians(tilt_deg) * np.sin(np.linspace(0, 17.0, n))
    pitch = np.radians(tilt_deg) * np.cos(np.linspace(0, 11.0, n))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.empty((n, 3, 3))  # body -> NED (ZYX)
    r[:, 0] = np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], 1)
    r[:, 1] = np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], 1)
    r[:, 2] = np.stack([-sp, sr * cp, cr * cp], 1)
    body = np.einsum("nji,j->ni", r, FIELD_NED)
    raw = body + HARD_IRON + rng.uniform(-0.005, 0.005, (n, 3))
    down = r[:, 2, :]
    return raw, down


def _priors():
    f = float(np.linalg.norm(FIELD_NED))
    return f, math.asin(FIELD_NED[2] / f)


def test_known_hard_iron_recovered_from_turns_and_tilts() -> None:
    # GIVEN a 150 mG-horizontal site, a (+120, -80, +90) mG hard iron, two full yaw turns with the
    # +-12 deg tilts of ordinary flight and 5 mG of noise
    raw, down = _flight(720.0)
    # WHEN the learner fits the hard iron alone with the WMM priors
    f = ml.fit(raw, down, *_priors(), ml.MagFitConfig(soft_iron=False))
    # THEN the fit is accepted and every axis is within 15 mG (horizontal within 5), with a sigma
    # that covers the error
    assert f.accepted, f.reasons
    err = f.hard_iron_gauss - HARD_IRON
    assert np.all(np.abs(err) < 0.015), err
    assert np.all(np.abs(err[:2]) < 0.005), err
    assert np.all(np.abs(err) < 3.0 * f.hard_iron_sigma_gauss + 0.002)
    assert f.heading_sectors == 8


def test_with_soft_iron_free_the_horizontal_hard_iron_still_holds() -> None:
    # GIVEN the same flight; WHEN the horizontal soft iron is fitted too (the estimator's default)
    raw, down = _flight(720.0)
    f = ml.fit(raw, down, *_priors())
    # THEN the horizontal hard iron is within 15 mG (z trades with the scale in level flight)
    assert f.accepted, f.reasons
    assert np.all(np.abs(f.hard_iron_gauss[:2] - HARD_IRON[:2]) < 0.015)


def test_fit_refused_without_turning() -> None:
    # GIVEN the same vehicle holding its heading within 60 deg
    raw, down = _flight(60.0)
    # WHEN fitted
    f = ml.fit(raw, down, *_priors())
    # THEN it is refused for poor heading coverage
    assert not f.accepted
    assert any("heading coverage" in r for r in f.reasons), f.reasons


def test_fit_refused_with_too_few_samples() -> None:
    raw, down = _flight(720.0, n=50)
    f = ml.fit(raw, down, *_priors())
    assert not f.accepted
    assert any("too few samples" in r for r in f.reasons)


def test_learner_decimates_and_clears() -> None:
    # GIVEN a learner sampling every 0.2 s; WHEN fed a 10 Hz compass for 30 s
    learner = ml.MagLearner(ml.MagFitConfig(min_samples=100), 0.2, 240.0, 5.0)
    for k in range(300):
        learner.add(0.1 * k, (0.2, 0.0, 0.5), (0.0, 0.0, 1.0))
    # THEN it holds every other sample, is due for a fit, and holds none after clear()
    assert learner.n_samples == 150
    assert learner.due(30.0)
    learner.clear()
    assert learner.n_samples == 0 and not learner.due(60.0)


_NO_COMPASS_LOG = not (ARDUPILOT_DIR / "compass.tlog.xz").exists()


@pytest.mark.skipif(_NO_COMPASS_LOG, reason="shared ArduPilot SITL logs absent")
def test_compass_log_heading_without_gnss() -> None:
    # GIVEN ArduPilot's SITL log with an uncompensated (+120, -80, +90) mG hard iron, soft iron and
    # motor interference, replayed with the GNSS aid off (before the learner: 92 deg after 60 s)
    from mav_ahrs.replay.ardupilot import evaluate_ardupilot

    ours = evaluate_ardupilot("compass", ("estimator.enable_gnss_aid=false",))[0]
    # THEN heading after the first 60 s armed is within a generous 10 deg, tilt is unharmed
    assert ours.yaw_rmse_after60_deg < 10.0, ours.yaw_rmse_after60_deg
    assert ours.tilt_rmse_deg < 0.6
    # and the yaw sigma is not the old 0 % coverage
    assert ours.within_2sigma[2] > 0.5
