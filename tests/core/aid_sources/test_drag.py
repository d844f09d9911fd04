"""GIVEN/WHEN/THEN spec of the rotor-drag aid (mav_ahrs/core/aid_sources/drag.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from aid_harness import Harness, learns_mag_bias, mask_keeps

from mav_ahrs.core.aid_sources import drag
from mav_ahrs.core.rotation import euler_to_quat, quat_from_rotvec, quat_multiply
from mav_ahrs.core.state import ATT, GYRO_BIAS, VEL

K1, K2 = 0.25, 0.035


def _multirotor(**changes: object) -> Harness:
    h = Harness(dataclasses.replace(Harness().params, vehicle_model="multirotor", **changes))
    assert h.s.drag is not None
    h.s.drag.vehicle.armed = True
    return h


def test_given_a_level_multirotor_flying_north_when_observed_then_drag_opposes_the_air_velocity() -> None:
    """GIVEN a level multirotor facing north at 5 m/s north WHEN the accelerometer reads no horizontal
    force THEN the residual is the drag the model expects reversed: +(k1 + k2 |v|) v on body x, 0 on y."""
    obs = drag.observe(
        euler_to_quat(0.0, 0.0, 0.0), (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -9.8), K1, K2, 0.01
    )
    np.testing.assert_allclose(obs.residual, [(K1 + K2 * 5.0) * 5.0, 0.0], atol=1e-12)


def test_given_a_multirotor_facing_east_when_it_flies_north_then_the_drag_is_on_its_left() -> None:
    """GIVEN a level multirotor facing east (yaw 90 deg) flying north at 5 m/s (air from its left,
    body y is right) WHEN the accelerometer reads exactly the expected drag THEN the residual is zero,
    and that drag is +(k1 + k2 |v|) v along body y."""
    q = euler_to_quat(0.0, 0.0, math.radians(90.0))
    expected_fy = (K1 + K2 * 5.0) * 5.0  # v_b,y = -5 m/s: the drag pushes to the right, +y
    obs = drag.observe(q, (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, expected_fy, -9.8), K1, K2, 0.01)
    np.testing.assert_allclose(obs.residual, [0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("configured", "armed", "gnss", "reason"),
    [
        ("other", True, False, "not a multirotor"),
        ("multirotor", True, True, "GNSS in use"),
        ("multirotor", False, False, "disarmed"),
        ("auto", None, False, "not a multirotor"),
    ],
)
def test_given_a_vehicle_that_is_not_flying_on_drag_when_the_step_runs_then_the_aid_stays_off(
    configured: str, armed: bool | None, gnss: bool, reason: str
) -> None:
    """GIVEN not a multirotor, GNSS in use, or disarmed WHEN the step runs THEN the drag aid is off
    (inactive, not fused, ctx.drag_on False) for the reason precheck gives, and nothing is fused."""
    h = Harness(dataclasses.replace(Harness().params, vehicle_model=configured))
    control = h.s.drag
    assert control is not None
    control.vehicle.armed = armed
    if gnss:
        h.use_gnss()
    assert control.precheck(h.ctx.gnss_in_use(), (0.0, 0.0, 0.0)) == reason
    h.s.status["drag"].fused = True  # a stale record from before must not stay
    control.step(h.ctx)
    status = h.s.status["drag"]
    assert not h.ctx.drag_on and not status.active and not status.fused and h.fused == []


def test_given_an_armed_multirotor_without_gnss_when_the_step_runs_then_it_fuses_without_the_hard_iron() -> (
    None
):
    """GIVEN an armed multirotor hovering without GNSS WHEN the step runs THEN the drag aid is on
    (ctx.drag_on, which the horizontal constraint reads) and fused with the hard iron masked out."""
    h = _multirotor()
    assert h.s.drag is not None
    h.s.drag.step(h.ctx)
    assert h.ctx.drag_on and h.s.status["drag"].fused
    ((_, mask),) = h.fused
    assert not learns_mag_bias(mask)


def test_given_the_thrust_when_measured_then_its_ratio_to_hover_is_the_body_z_force_over_g() -> None:
    g = 9.8
    assert drag.thrust_ratio((0.0, 0.0, -g), (0.0, 0.0, 0.0), g) == pytest.approx(1.0)
    assert drag.thrust_ratio((0.3, 0.0, -2.0 * g), (0.0, 0.0, 0.0), g) == pytest.approx(2.0)
    # the z accelerometer bias is taken out; a near-free fall is clamped, not a drag of zero
    assert drag.thrust_ratio((0.0, 0.0, -g - 0.3), (0.0, 0.0, -0.3), g) == pytest.approx(1.0)
    assert drag.thrust_ratio((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), g) == drag.MIN_THRUST_RATIO


@pytest.mark.parametrize(
    ("exponent", "thrust", "k1_factor"), [(1.0, 2.0, 2.0), (0.5, 4.0, 2.0), (0.0, 3.0, 1.0)]
)
def test_given_more_thrust_when_the_step_runs_then_the_rotor_drag_grows_as_its_power(
    exponent: float, thrust: float, k1_factor: float
) -> None:
    """GIVEN a level multirotor at 5 m/s north WHEN the interval's thrust is ``thrust`` x hover
    THEN the drag's slope on the north velocity is -(k1 (T / T_hover) ** exponent + 2 k2 |v|)."""
    h = _multirotor(drag_thrust_exponent=exponent)
    assert h.s.drag is not None
    h.s.nominal.velocity_ned_m_s = (5.0, 0.0, 0.0)
    ctx = h.step(100.08, mean_accel_m_s2=(0.0, 0.0, -thrust * h.gravity))
    h.s.drag.step(ctx)
    (obs,) = h.gated[-1:]  # what the aid observed, fused or gated out
    assert obs.jacobian[0, VEL.start] == pytest.approx(-(K1 * k1_factor + 2.0 * K2 * 5.0))
    assert obs.residual[0] == pytest.approx((K1 * k1_factor + K2 * 5.0) * 5.0)  # none measured


@pytest.mark.parametrize("turn_deg", [30.0, -75.0, 160.0])
def test_given_a_flight_turned_about_the_down_axis_when_observed_then_drag_reads_the_same(
    turn_deg: float,
) -> None:
    """GIVEN a tilted multirotor, its velocity and its accelerometer reading WHEN the whole flight is
    turned about the local down axis (attitude and velocity alike) THEN the drag residual is the same:
    drag cannot tell yaw, so the aid gives it no gain (and leaves tilt, velocity and the gyro biases
    theirs)."""
    q = euler_to_quat(math.radians(8.0), math.radians(-5.0), math.radians(40.0))
    v = np.array([4.0, -2.0, 0.5])
    accel = (-0.7, 0.4, -9.7)
    turn = math.radians(turn_deg)
    rz = np.array(
        [[math.cos(turn), -math.sin(turn), 0.0], [math.sin(turn), math.cos(turn), 0.0], [0.0, 0.0, 1.0]]
    )
    q_turned = quat_multiply(quat_from_rotvec(0.0, 0.0, turn), q)
    base = drag.observe(q, tuple(v), (0.0, 0.0, 0.0), accel, K1, K2, 0.01)
    turned = drag.observe(q_turned, tuple(rz @ v), (0.0, 0.0, 0.0), accel, K1, K2, 0.01)
    np.testing.assert_allclose(turned.residual, base.residual, atol=1e-12)
    assert abs(base.residual[0]) > 0.1  # not a trivial zero
    h = _multirotor()
    assert h.s.drag is not None
    h.s.drag.step(h.ctx)
    ((_, mask),) = h.fused
    keeps = mask_keeps(mask)
    assert ATT.start + 2 not in keeps
    assert {
        ATT.start,
        ATT.start + 1,
        *range(VEL.start, VEL.stop),
        *range(GYRO_BIAS.start, GYRO_BIAS.stop),
    } <= keeps


def test_given_the_aid_disabled_when_the_step_runs_then_it_stays_off_for_a_multirotor() -> None:
    """GIVEN enable_drag_aid=False on an armed multirotor WHEN the step runs THEN the aid is off."""
    h = _multirotor(enable_drag_aid=False)
    assert h.s.drag is not None
    h.s.drag.step(h.ctx)
    assert not h.ctx.drag_on and h.fused == []


def test_given_a_thrust_axis_off_the_imu_z_when_fused_then_the_offset_is_learned_slowly() -> None:
    """GIVEN a hovering multirotor whose accelerometer reads a steady 0.3 m/s^2 on body x WHEN two
    steps 3 s apart are fused THEN the first only starts the clock and the second moves the offset by
    3 s / offset_tau_s of the residual it saw."""
    h = _multirotor()
    control = h.s.drag
    assert control is not None
    g = h.gravity
    control.step(h.step(100.0, mean_accel_m_s2=(0.3, 0.0, -g)))
    assert control.offset_m_s2 == (0.0, 0.0)
    control.step(h.step(103.0, mean_accel_m_s2=(0.3, 0.0, -g)))
    obs, _ = h.fused[-1]
    assert control.offset_m_s2[0] == pytest.approx(3.0 / control.offset_tau_s * obs.residual[0])
    assert control.offset_m_s2[0] > 0.0


def test_given_a_multirotor_at_cruise_speed_when_fused_then_no_offset_is_learned() -> None:
    """GIVEN a multirotor flying north at 8 m/s whose accelerometer reads 0.5 m/s^2 less drag than
    the model expects WHEN two steps 3 s apart are fused THEN the offset stays zero: at speed the
    residual is the drag model's own error, not a body-fixed offset."""
    h = _multirotor()
    control = h.s.drag
    assert control is not None
    v = 8.0
    h.s.nominal.velocity_ned_m_s = (v, 0.0, 0.0)
    fx = -(K1 + K2 * v) * v + 0.5
    for t in (100.0, 103.0):
        control.step(h.step(t, mean_accel_m_s2=(fx, 0.0, -h.gravity)))
        h.s.nominal.velocity_ned_m_s = (v, 0.0, 0.0)
    obs, _ = h.fused[-1]
    assert abs(obs.residual[0]) > 0.1  # a residual it could have learned
    assert control.offset_m_s2 == (0.0, 0.0)


def test_given_the_aid_started_on_the_ground_when_it_lifts_off_then_the_wind_variance_is_added_once() -> None:
    """GIVEN an armed multirotor whose drag aid started on the ground WHEN it climbs 0.5 m, then 1.5 m,
    then 3 m THEN only the step past 1 m adds drag_wind_sigma_m_s^2 to the north and east velocity
    variances (the velocity becomes the air's), the vertical one is untouched, and it is counted once."""
    h = _multirotor()
    control = h.s.drag
    assert control is not None
    p = h.s.filt.covariance
    north, east, down = VEL.start, VEL.start + 1, VEL.start + 2
    added = []
    for t, climb in ((100.0, 0.0), (100.1, 0.5), (100.2, 1.5), (100.3, 3.0)):
        h.s.nominal.height_m = 400.0 + climb
        before = p[north, north], p[east, east], p[down, down]
        control.watch_liftoff(h.step(t))
        added.append((p[north, north] - before[0], p[east, east] - before[1], p[down, down] - before[2]))
    wind_var = h.params.drag_wind_sigma_m_s**2
    assert added[0] == added[1] == (0.0, 0.0, 0.0)
    assert added[2] == pytest.approx((wind_var, wind_var, 0.0))
    assert added[3] == (0.0, 0.0, 0.0)
    assert h.s.counters["drag_wind_added"] == 1


def test_given_gnss_in_use_in_flight_when_the_fix_is_lost_then_the_wind_variance_is_added_at_once() -> None:
    """GIVEN an armed multirotor at height with GNSS in use (the drag aid off) WHEN GNSS stops being
    in use THEN the drag aid's first step adds the wind's variance at once, with no climb (the
    velocity was the ground's, from now on it is the air's): after that step's drag fusion the
    velocity variance is wider than with a near-zero drag_wind_sigma_m_s, and it is counted once."""

    def lose_fix(wind_sigma_m_s: float) -> tuple[float, int, bool]:
        h = _multirotor(drag_wind_sigma_m_s=wind_sigma_m_s)
        control = h.s.drag
        assert control is not None
        h.s.nominal.height_m = 430.0
        h.use_gnss()
        control.step(h.step(100.0))
        assert not h.ctx.drag_on and control.off_reason == "GNSS in use"
        control.step(h.step(100.0 + h.params.gnss_timeout_s + 0.5))
        north_var = float(h.s.filt.covariance[VEL.start, VEL.start])
        return north_var, h.s.counters["drag_wind_added"], h.ctx.drag_on

    windy, added, on = lose_fix(4.0)
    calm, calm_added, _ = lose_fix(1e-3)
    assert on and added == calm_added == 1
    assert windy > 10.0 * calm


def test_given_an_air_relative_velocity_when_p_is_propagated_then_gusts_widen_it() -> None:
    """GIVEN the same state twice, its velocity once the ground's and once the air's (the drag or
    airspeed aid carries it) WHEN P is propagated 0.1 s THEN the air's north and east velocity
    variances grow by air_velocity_noise_m_s2_sqrt_hz^2 * 0.1 more, and nothing else differs."""
    from mav_ahrs.core import covariance
    from mav_ahrs.core.params import Coefficients

    grown = []
    for air in (False, True):
        h = _multirotor()
        h.s.air_relative_velocity = air
        covariance.propagate(h.s, h.params, Coefficients.from_params(h.params), 0.1)
        grown.append(h.s.filt.covariance.copy())
    diff = grown[1] - grown[0]
    q = h.params.air_velocity_noise_m_s2_sqrt_hz**2 * 0.1
    assert diff[VEL.start, VEL.start] == pytest.approx(q)
    assert diff[VEL.start + 1, VEL.start + 1] == pytest.approx(q)
    diff[VEL.start, VEL.start] = diff[VEL.start + 1, VEL.start + 1] = 0.0
    assert np.abs(diff).max() == 0.0

