"""Conventions: Hamilton (w, x, y, z), body FRD -> NED, ZYX Euler, checked against scipy (independent)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mav_ahrs.core import rotation as R

angles = st.tuples(
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
    st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3),
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
)


@given(angles)
def test_euler_quaternion_dcm_agree_with_scipy(rpy: tuple[float, float, float]) -> None:
    roll, pitch, yaw = rpy
    q = R.euler_to_quat(roll, pitch, yaw)
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll])  # intrinsic z-y'-x'': C = Rz Ry Rx
    np.testing.assert_allclose(R.quat_to_dcm(q), ref.as_matrix(), atol=1e-12)
    x, y, z, w = ref.as_quat()
    sign = 1.0 if w >= 0 else -1.0
    np.testing.assert_allclose(q, sign * np.array([w, x, y, z]), atol=1e-12)
    np.testing.assert_allclose(R.quat_to_euler(q), rpy, atol=1e-9)
    np.testing.assert_allclose(R.dcm_to_quat(R.quat_to_dcm(q)), q, atol=1e-12)


def test_body_to_ned_meaning() -> None:
    # Yawed 90 deg right: the nose (body x) points east.
    q = R.euler_to_quat(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(R.quat_rotate(q, (1.0, 0.0, 0.0)), (0.0, 1.0, 0.0), atol=1e-12)
    # Pitched 90 deg up: the nose points up (-D).
    q = R.euler_to_quat(0.0, math.pi / 2 - 1e-9, 0.0)
    np.testing.assert_allclose(R.quat_rotate(q, (1.0, 0.0, 0.0)), (0.0, 0.0, -1.0), atol=1e-8)
    # Rolled 90 deg right: the right wing (body y) points down.
    q = R.euler_to_quat(math.pi / 2, 0.0, 0.0)
    np.testing.assert_allclose(R.quat_rotate(q, (0.0, 1.0, 0.0)), (0.0, 0.0, 1.0), atol=1e-12)


@given(st.tuples(*[st.floats(-3.0, 3.0)] * 3), st.tuples(*[st.floats(-3.0, 3.0)] * 3))
def test_hamilton_product_composes_rotations(a: tuple[float, ...], b: tuple[float, ...]) -> None:
    qa, qb = R.quat_from_rotvec(*a), R.quat_from_rotvec(*b)
    composed = R.quat_to_dcm(R.quat_multiply(qa, qb))
    np.testing.assert_allclose(composed, R.quat_to_dcm(qa) @ R.quat_to_dcm(qb), atol=1e-12)
    ref = Rotation.from_rotvec(a) * Rotation.from_rotvec(b)
    np.testing.assert_allclose(composed, ref.as_matrix(), atol=1e-12)


@given(st.tuples(*[st.floats(-3.0, 3.0)] * 3))
def test_exp_log_round_trip(v: tuple[float, float, float]) -> None:
    q = R.quat_from_rotvec(*v)
    assert math.fsum(c * c for c in q) == pytest.approx(1.0)
    if np.linalg.norm(v) < math.pi - 1e-6:
        np.testing.assert_allclose(R.quat_to_rotvec(q), v, atol=1e-9)


def test_skew_and_wrap() -> None:
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, -4.0])
    np.testing.assert_allclose(R.skew(a) @ b, np.cross(a, b))
    assert R.wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert R.wrap_pi(-3 * math.pi / 2) == pytest.approx(math.pi / 2)


def test_attitude_error_is_ned_rotation_vector() -> None:
    q_est = np.array([R.euler_to_quat(0.1, -0.2, 1.0)])
    q_true = np.array([R.quat_multiply(R.quat_from_rotvec(0.0, 0.0, 0.05), tuple(q_est[0]))])
    np.testing.assert_allclose(R.attitude_error_rad(q_est, q_true), [[0.0, 0.0, 0.05]], atol=1e-12)
