"""Redundant IMUs blended into one stream (mav_ahrs.io.imu_blend)."""

from __future__ import annotations

import math

import pytest

from mav_ahrs.io.imu_blend import (
    MAX_TILT_DISAGREEMENT_M_S2,
    ImuBlend,
    agreeing_members,
    members,
    tilt_disagreement_m_s2,
)
from mav_ahrs.io.samples import ImuSample

LEVEL = (0.0, 0.0, -9.81)


def imu(t_s: float, source: str, gyro_x: float = 0.0, accel_y: float = 0.0) -> ImuSample:
    return ImuSample(t_s, (gyro_x, 0.0, 0.0), (0.0, accel_y, -9.81), 25.0, source)


def test_only_the_part_across_gravity_reads_as_tilt() -> None:
    # a z offset is a bias along the specific force: no tilt
    assert tilt_disagreement_m_s2((0.0, 0.0, -9.81), (0.0, 0.0, -9.31)) < 1e-12
    # 0.1 m/s^2 sideways at level is 0.1 across
    assert tilt_disagreement_m_s2((0.0, 0.1, -9.81), LEVEL) == pytest.approx(0.1, rel=1e-3)
    # the same difference with the vehicle rolled 90 deg (gravity along y) is along: no tilt
    assert tilt_disagreement_m_s2((0.0, -9.71, 0.0), (0.0, -9.81, 0.0)) < 1e-12


def test_the_imu_whose_tilt_disagrees_is_left_out() -> None:
    # log171's means at rest (m/s^2): IMU[1] 0.04 across from IMU[0], IMU[2] 0.25
    means = {"IMU[0]": (-0.07, -0.63, -9.57), "IMU[1]": (-0.10, -0.66, -9.39), "IMU[2]": (0.0, -0.39, -9.17)}
    chosen, left_out = agreeing_members("IMU[0]", ["IMU[1]", "IMU[2]"], means)
    assert chosen == ["IMU[0]", "IMU[1]"]
    assert len(left_out) == 1 and left_out[0].startswith("IMU[2] reads 1.")
    # against the primary alone, a member just inside the bound joins and one just outside does not
    inside = (0.0, 0.9 * MAX_TILT_DISAGREEMENT_M_S2, -9.81)
    outside = (0.0, 1.1 * MAX_TILT_DISAGREEMENT_M_S2, -9.81)
    assert agreeing_members("A", ["B"], {"A": LEVEL, "B": inside})[0] == ["A", "B"]
    assert agreeing_members("A", ["B"], {"A": LEVEL, "B": outside})[0] == ["A"]


def test_each_instant_is_the_members_mean_once() -> None:
    blend = ImuBlend(members("IMU[0]+IMU[1]"))
    assert blend.label == "IMU[0]+IMU[1]"
    assert blend.push(imu(1.0, "IMU[0]", gyro_x=0.1, accel_y=0.2)) == []
    (out,) = blend.push(imu(1.0, "IMU[1]", gyro_x=0.3, accel_y=-0.4))
    assert out.t_s == 1.0 and out.source == "IMU[0]+IMU[1]"
    assert out.gyro_rad_s[0] == pytest.approx(0.2) and out.accel_m_s2[1] == pytest.approx(-0.1)
    assert out.accel_m_s2[2] == pytest.approx(-9.81) and out.temperature_c == 25.0


def test_a_missing_member_gives_a_partial_mean_and_a_late_one_is_dropped() -> None:
    blend = ImuBlend(("A", "B"))
    assert blend.push(imu(1.0, "A", gyro_x=0.5)) == []
    # B never reports 1.0: the instant goes out with A alone when 1.02 starts
    (partial,) = blend.push(imu(1.02, "A", gyro_x=0.1))
    assert partial.t_s == 1.0 and partial.gyro_rad_s[0] == pytest.approx(0.5)
    assert blend.partial == 1
    # B's 1.0 arrives after 1.02 began: dropped, counted
    assert blend.push(imu(1.0, "B")) == [] and blend.late == 1
    (full,) = blend.push(imu(1.02, "B", gyro_x=0.3))
    assert full.t_s == 1.02 and full.gyro_rad_s[0] == pytest.approx(0.2)
    assert all(math.isfinite(x) for x in full.accel_m_s2)


def test_a_member_with_a_non_finite_value_is_left_out_of_that_instant() -> None:
    blend = ImuBlend(("A", "B"))
    bad = ImuSample(2.0, (math.nan, 0.0, 0.0), (0.0, 0.0, -9.81), None, "A")
    blend.push(bad)
    (out,) = blend.push(imu(2.0, "B", gyro_x=0.3, accel_y=0.1))
    # THEN the instant is B's alone, finite, and counted
    assert out.gyro_rad_s[0] == pytest.approx(0.3) and out.accel_m_s2[1] == pytest.approx(0.1)
    assert blend.non_finite == 1 and blend.counts() == {"partial": 0, "late": 0, "non_finite": 1}
    # AND with every member bad the instant goes on non-finite, for the estimator to reject and count
    blend.push(ImuSample(2.02, (math.inf, 0.0, 0.0), (0.0, 0.0, -9.81), None, "A"))
    (both_bad,) = blend.push(ImuSample(2.02, (0.0, 0.0, 0.0), (math.nan, 0.0, -9.81), None, "B"))
    assert not all(map(math.isfinite, (*both_bad.gyro_rad_s, *both_bad.accel_m_s2)))
    assert blend.non_finite == 3


def test_the_last_instant_is_flushed_at_the_end_of_the_log() -> None:
    blend = ImuBlend(("A", "B"))
    (whole,) = blend.push(imu(3.0, "A")) + blend.push(imu(3.0, "B"))
    assert whole.t_s == 3.0 and blend.flush() == []  # nothing in progress: nothing made up
    blend.push(imu(3.02, "A", gyro_x=0.4))  # the log ends before B's 3.02
    (last,) = blend.flush()
    assert last.t_s == 3.02 and last.gyro_rad_s[0] == pytest.approx(0.4) and blend.partial == 1
    assert blend.flush() == []


def test_a_non_finite_mean_never_agrees() -> None:
    # max(0, nan) is 0: without the guard a NaN mean would read as "no tilt" and join the blend
    assert tilt_disagreement_m_s2((math.nan, 0.0, -9.81), LEVEL) == math.inf
    chosen, left_out = agreeing_members("A", ["B", "C"], {"A": LEVEL, "B": (0.0, math.nan, -9.81)})
    assert chosen == ["A"]
    assert left_out == [f"{n} has no finite specific force to compare" for n in ("B", "C")]
