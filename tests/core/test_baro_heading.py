"""Eq. 3 (pressure in Pa) and its inverse; eq. 4 tilt-compensated heading at known attitudes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mav_ahrs.core import baro
from mav_ahrs.core.aid_sources.mag_heading import tilt_compensated_heading
from mav_ahrs.core.rotation import euler_to_quat, quat_to_dcm


def test_eq3_against_standard_atmosphere_table() -> None:
    assert baro.altitude_from_pressure(101325.0) == pytest.approx(0.0, abs=1e-9)
    # U.S. Standard Atmosphere 1976: 89874.6 Pa at 1000 m' geopotential, 54019.9 Pa at 5000 m'.
    assert baro.geopotential_from_pressure(89874.6) == pytest.approx(1000.0, abs=0.5)
    assert baro.geopotential_from_pressure(54019.9) == pytest.approx(5000.0, abs=1.5)
    # Geometric height exceeds geopotential by h^2 / R: ~157 m' at 10 km... 10000 m' -> 10015.8 m.
    assert baro.geometric_from_geopotential(10000.0) == pytest.approx(10000.0 * 6356766 / 6346766, rel=1e-12)
    assert baro.geometric_from_geopotential(10000.0) - 10000.0 == pytest.approx(15.76, abs=0.01)


def test_eq3_pressure_in_pascal_not_bar() -> None:
    # The paper's "unit is bar" would put 1.01325 bar at ~ +44 km: physically wrong.
    assert baro.altitude_from_pressure(101325.0) < 1.0
    assert baro.altitude_from_pressure(95000.0) == pytest.approx(540.0, abs=5.0)


@given(st.floats(-400.0, 11000.0))
def test_eq3_inverse_round_trip(h: float) -> None:
    assert baro.altitude_from_pressure(baro.pressure_from_altitude(h)) == pytest.approx(h, abs=1e-6)


def test_eq3_sensitivity_near_ground() -> None:
    # About 8.3 m per hPa at sea level.
    dh = baro.altitude_from_pressure(101225.0) - baro.altitude_from_pressure(101325.0)
    assert dh == pytest.approx(8.3, abs=0.1)


attitudes = st.tuples(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-math.pi + 1e-6, math.pi - 1e-6))


@given(attitudes)
def test_tilt_compensated_heading_recovers_yaw(rpy: tuple[float, float, float]) -> None:
    # GIVEN a field pointing to magnetic north and down (dip 65 deg), seen by a body at a known attitude
    roll, pitch, yaw = rpy
    b_ned = np.array([0.2, 0.0, 0.43])
    m_body = quat_to_dcm(euler_to_quat(roll, pitch, yaw)).T @ b_ned
    # WHEN eq. 4 levels it with the true roll and pitch
    heading = tilt_compensated_heading(tuple(m_body), roll, pitch)
    # THEN it gives the yaw (the plain atan2(-m_y, m_x) would not, once tilted)
    assert math.remainder(heading - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_uncompensated_heading_is_wrong_when_tilted() -> None:
    roll, pitch, yaw = 0.0, math.radians(30.0), math.radians(90.0)
    m_body = quat_to_dcm(euler_to_quat(roll, pitch, yaw)).T @ np.array([0.2, 0.0, 0.43])
    naive = math.atan2(-m_body[1], m_body[0])
    assert abs(math.remainder(naive - yaw, 2 * math.pi)) > math.radians(10.0)
    assert tilt_compensated_heading(tuple(m_body), roll, pitch) == pytest.approx(yaw, abs=1e-9)
