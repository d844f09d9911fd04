"""GIVEN/WHEN/THEN spec of the horizontal-channel constraint (aid_sources/horizontal_constraint.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from aid_harness import Harness, mask_keeps

from mav_ahrs.core.aid_sources import horizontal_constraint
from mav_ahrs.core.state import ATT, POS, VEL


def test_given_a_moving_offset_estimate_when_observed_then_the_residual_is_zero_minus_the_state() -> None:
    """GIVEN 1 m/s north, -2 m/s east, 30 m north and 40 m east of the origin WHEN observed THEN the
    residual pulls every one of them to zero, with the velocity and position sigmas as noise."""
    obs = horizontal_constraint.observe(1.0, -2.0, 30.0, 40.0, 0.25, 100.0)
    np.testing.assert_array_equal(obs.residual, [-1.0, 2.0, -30.0, -40.0])
    np.testing.assert_array_equal(obs.noise_variance, [0.25, 0.25, 100.0, 100.0])
    cols = [int(np.flatnonzero(row)[0]) for row in obs.jacobian]
    assert cols == [VEL.start, VEL.start + 1, POS.start, POS.start + 1]


def test_given_no_gnss_when_steps_come_then_it_runs_at_its_own_rate() -> None:
    """GIVEN no GNSS and horizontal_constraint_rate_hz WHEN filter steps come at 0, half and one period
    THEN the constraint runs at the first and the last only."""
    h = Harness()
    control = h.s.horizontal
    assert control is not None
    period = 1.0 / h.params.horizontal_constraint_rate_hz
    for t in (100.0, 100.0 + 0.5 * period, 100.0 + period):
        control.step(h.step(t))
    assert len(h.fused) == 2 and control.last_s == 100.0 + period


def test_given_gnss_in_use_when_the_step_runs_then_the_constraint_stays_off() -> None:
    """GIVEN GNSS in use WHEN the step runs THEN the constraint neither gates nor fuses."""
    h = Harness()
    assert h.s.horizontal is not None
    h.use_gnss()
    h.s.horizontal.step(h.ctx)
    assert h.gated == [] and h.fused == []


def test_given_the_constraint_disabled_when_the_step_runs_then_nothing_is_fused() -> None:
    """GIVEN enable_horizontal_constraint=False WHEN the step runs THEN nothing is fused."""
    h = Harness(dataclasses.replace(Harness().params, enable_horizontal_constraint=False))
    assert h.s.horizontal is not None
    h.s.horizontal.step(h.ctx)
    assert h.fused == []


def test_given_a_velocity_correlated_with_tilt_when_constrained_then_only_velocity_and_position_move() -> (
    None
):
    """GIVEN 2 m/s north whose error is correlated with the roll error WHEN the constraint is fused THEN
    its gain mask keeps position and velocity only, the velocity moves toward zero and the attitude
    does not move at all (a real motion must not tilt the solution)."""
    h = Harness()
    assert h.s.horizontal is not None
    h.s.nominal.velocity_ned_m_s = (2.0, 0.0, 0.0)
    cov = h.s.filt.covariance
    cov[VEL.start, ATT.start] = cov[ATT.start, VEL.start] = 0.5 * np.sqrt(
        cov[VEL.start, VEL.start] * cov[ATT.start, ATT.start]
    )
    q = h.s.nominal.quat_wxyz
    h.s.horizontal.step(h.ctx)
    ((_, mask),) = h.fused
    assert mask_keeps(mask) == set(range(POS.start, VEL.stop))
    assert 0.0 < h.s.nominal.velocity_ned_m_s[0] < 2.0
    assert h.s.nominal.quat_wxyz == q
    assert h.s.status["horizontal_constraint"].fused


@pytest.mark.parametrize("drag_on", [False, True])
def test_given_the_drag_aid_on_when_constrained_then_the_velocity_is_held_100_times_looser(
    drag_on: bool,
) -> None:
    """GIVEN the drag aid carrying the velocity (or not) WHEN the constraint is fused THEN its velocity
    sigma is 100 x (or 1 x) horizontal_velocity_sigma_m_s; the position sigma is unchanged."""
    h = Harness()
    assert h.s.horizontal is not None
    h.ctx.drag_on = drag_on
    h.s.horizontal.step(h.ctx)
    ((obs, _),) = h.fused
    sigma_v = h.params.horizontal_velocity_sigma_m_s * (100.0 if drag_on else 1.0)
    np.testing.assert_allclose(obs.noise_variance[:2], sigma_v**2)
    np.testing.assert_allclose(obs.noise_variance[2:], h.params.horizontal_position_sigma_m**2)
