"""GIVEN/WHEN/THEN spec of the GNSS aid (mav_ahrs/core/aid_sources/gnss.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from aid_harness import Harness, learns_mag_bias

from mav_ahrs.core.aid_sources import gnss
from mav_ahrs.core.aid_sources.gnss import GnssFix
from mav_ahrs.core.kalman import AidStatus
from mav_ahrs.core.state import POS, VEL


def _fix(
    lat: float = 47.0, lon: float = 8.0, v: tuple[float, float, float | None] = (0.0, 0.0, None)
) -> GnssFix:
    return GnssFix(3, lat, lon, 400.0, v, satellites=12, horizontal_accuracy_m=1.5, speed_accuracy_m_s=0.3)


@pytest.mark.parametrize(
    ("fix", "reason"),
    [
        (dataclasses.replace(_fix(), fix_type=2), "no 3-D fix"),
        (dataclasses.replace(_fix(), satellites=4), "too few satellites"),
        (dataclasses.replace(_fix(), horizontal_accuracy_m=50.0), "horizontal accuracy too poor"),
        (dataclasses.replace(_fix(), speed_accuracy_m_s=5.0), "speed accuracy too poor"),
        (dataclasses.replace(_fix(), latitude_deg=math.nan), "non-finite fix"),
    ],
)
def test_given_a_poor_fix_when_the_step_runs_then_it_is_rejected_for_its_reason(
    fix: GnssFix, reason: str
) -> None:
    """GIVEN a fix that fails a quality check WHEN the step runs THEN it is rejected with that reason,
    and the position is untouched."""
    h = Harness()
    assert h.s.gnss is not None
    lat = h.s.nominal.latitude_rad
    h.s.gnss.step(h.ctx, (99.9, fix))
    status = h.s.status["gnss"]
    assert status.rejected and status.reject_reason == reason
    assert h.s.nominal.latitude_rad == lat and h.gated == []


def test_given_no_gnss_in_use_when_a_fix_a_kilometre_away_comes_then_its_position_is_taken() -> None:
    """GIVEN GNSS not in use and the estimate at the configured site WHEN a good fix 0.01 deg (1.1 km)
    north comes THEN the horizontal position is taken from the fix (not fused through a gate that a
    kilometre would fail), the fix is fused, and GNSS is in use from then."""
    h = Harness()
    assert h.s.gnss is not None
    h.s.gnss.step(h.ctx, (99.95, _fix(lat=47.01)))
    assert h.s.status["gnss"].fused
    assert math.degrees(h.s.nominal.latitude_rad) == pytest.approx(47.01, abs=1e-7)  # within 1 cm
    assert h.ctx.gnss_in_use()


@pytest.mark.parametrize("air_relative", [False, True])
def test_given_an_air_relative_velocity_when_gnss_restarts_then_the_ground_velocity_is_taken(
    air_relative: bool,
) -> None:
    """GIVEN GNSS not in use and a velocity of 22 m/s north that the drag or airspeed aid carried
    (air-relative: the wind is in it) WHEN a fix says 18 m/s north, 3 m/s east THEN the horizontal
    velocity is the fix's, not fused ungated against a wind-sized residual; with a velocity that no
    air-relative aid carried it is fused as before (and stays between the two)."""
    h = Harness()
    assert h.s.gnss is not None
    h.s.nominal.velocity_ned_m_s = (22.0, 0.0, -1.0)
    h.s.air_relative_velocity = air_relative
    h.s.gnss.step(h.ctx, (99.95, _fix(v=(18.0, 3.0, None))))
    v = h.s.nominal.velocity_ned_m_s
    if air_relative:
        assert v[:2] == pytest.approx((18.0, 3.0), abs=0.05) and v[2] == -1.0
    else:
        assert abs(v[0] - 18.0) > 0.05  # fused, not taken: between the two


def test_given_gnss_in_use_when_a_fix_50_m_s_off_comes_then_the_gate_refuses_it() -> None:
    """GIVEN GNSS in use and the vehicle still WHEN a fix says 50 m/s north THEN it is rejected by the
    innovation gate, and the velocity does not move."""
    h = Harness()
    assert h.s.gnss is not None
    h.use_gnss()
    h.s.gnss.step(h.ctx, (99.95, _fix(v=(50.0, 0.0, None))))
    status = h.s.status["gnss"]
    assert status.rejected and status.reject_reason == "innovation gate"
    assert h.s.nominal.velocity_ned_m_s == (0.0, 0.0, 0.0) and h.fused == []


def test_given_gnss_in_use_when_a_consistent_fix_comes_then_it_is_fused_without_the_hard_iron() -> None:
    """GIVEN GNSS in use WHEN a fix 0.2 m/s north of the still estimate comes THEN it is fused with the
    hard iron masked out, and the velocity moves toward the fix."""
    h = Harness()
    assert h.s.gnss is not None
    h.use_gnss()
    h.s.gnss.step(h.ctx, (99.95, _fix(v=(0.2, 0.0, None))))
    ((_, mask),) = h.fused
    assert not learns_mag_bias(mask)
    assert 0.0 < h.s.nominal.velocity_ned_m_s[0] < 0.2


def test_given_a_delayed_fix_when_observed_then_it_is_compared_with_the_velocity_of_its_time() -> None:
    """GIVEN 10 m/s north, accelerating at 2 m/s^2 WHEN a fix 0.5 s old says 9 m/s THEN the velocity
    residual is zero (the velocity then was 10 - 2 x 0.5), and the position is taken back along v."""
    fix = _fix(v=(9.0, 0.0, None))
    obs = gnss.observe(fix, 5.0, 0.0, (10.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.5, 0.1, 2.0, fuse_position=True)
    assert obs.residual[0] == pytest.approx(0.0, abs=1e-12)
    # the nominal position is 5 m north of the fix now; 0.5 s ago at 10 m/s it was 0 m: residual 0
    assert obs.residual[2] == pytest.approx(0.0, abs=1e-12)
    undelayed = gnss.observe(
        fix, 5.0, 0.0, (10.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.0, 0.1, 2.0, fuse_position=True
    )
    assert undelayed.residual[0] == pytest.approx(-1.0) and undelayed.residual[2] == pytest.approx(-5.0)
    cols = [int(np.flatnonzero(row)[0]) for row in obs.jacobian]
    assert cols == [VEL.start, VEL.start + 1, POS.start, POS.start + 1]  # no VZ sent: not fused


def test_given_two_points_when_offset_then_it_is_metres_along_the_local_radii() -> None:
    """GIVEN the estimate 1e-5 rad north and east of a point WHEN the offset is taken THEN it is 1e-5
    times (R_M + h) north and (R_N + h) cos(lat) east."""
    h = Harness()
    x, earth = h.s.nominal, h.s.earth
    assert earth is not None
    north, east = gnss.horizontal_offset_m(x, earth, x.latitude_rad - 1e-5, x.longitude_rad - 1e-5)
    assert north == pytest.approx(1e-5 * (earth.meridian_radius_m + 400.0))
    assert east == pytest.approx(1e-5 * (earth.transverse_radius_m + 400.0) * math.cos(x.latitude_rad))


def test_given_a_last_fusion_when_the_timeout_passes_then_gnss_is_no_longer_in_use() -> None:
    """GIVEN a fix fused at 10 s and gnss_timeout_s 2 WHEN it is 12 s / 12.1 s THEN GNSS is / is not in
    use."""
    status = AidStatus("gnss", time_last_fused_s=10.0)
    assert gnss.in_use(status, 12.0, 2.0) and not gnss.in_use(status, 12.1, 2.0)
    assert not gnss.in_use(AidStatus("gnss"), 12.0, 2.0)
