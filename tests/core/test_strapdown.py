"""Mechanisation: still on the rotating earth it stays put; a constant rate gives the analytic attitude;
the coning correction makes a coning motion second-order accurate."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from mav_ahrs.core import earth as E
from mav_ahrs.core.rotation import (
    euler_to_quat,
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    quat_to_rotvec,
)
from mav_ahrs.core.state import NominalState
from mav_ahrs.core.strapdown import propagate_nominal


def angle_between(q1: tuple[float, ...], q2: tuple[float, ...]) -> float:
    return float(np.linalg.norm(quat_to_rotvec(quat_multiply(q1, quat_conjugate(q2)))))


def test_stationary_on_rotating_earth_stays_put() -> None:
    # GIVEN a body at rest at 47 deg N, tilted and yawed, sensing exactly earth rate and gravity
    lat, h = math.radians(47.0), 430.0
    q0 = euler_to_quat(0.05, -0.1, 2.0)
    x = NominalState(latitude_rad=lat, longitude_rad=0.15, height_m=h, quat_wxyz=q0)
    earth = E.local_earth(lat, h)
    conj = quat_conjugate(q0)
    gyro = quat_rotate(conj, earth.earth_rate_ned)
    accel = quat_rotate(conj, (0.0, 0.0, -earth.gravity_m_s2))
    # WHEN it is integrated for 10 minutes at 200 Hz
    prev_t, prev_v = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for _ in range(120000):
        prev_t, prev_v, _ = propagate_nominal(x, earth, gyro, accel, 0.005, prev_t, prev_v)
    # THEN attitude, velocity and position do not drift (only rounding remains)
    assert angle_between(x.quat_wxyz, q0) < 1e-7
    assert np.linalg.norm(x.velocity_ned_m_s) < 1e-6
    assert abs(x.height_m - h) < 1e-3
    assert abs(x.latitude_rad - lat) < 1e-10


def test_stationary_without_earth_rate_compensation_drifts() -> None:
    # The same, but the INS ignores earth rate: attitude must drift ~15 deg/h, so the term matters.
    lat, h = math.radians(47.0), 430.0
    x = NominalState(latitude_rad=lat, height_m=h)
    earth_true = E.local_earth(lat, h)
    earth_no_rate = E.local_earth(lat, h, earth_rate_enabled=False)
    gyro = earth_true.earth_rate_ned  # level, north-facing: body = NED
    accel = (0.0, 0.0, -earth_true.gravity_m_s2)
    prev_t, prev_v = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for _ in range(20000):
        prev_t, prev_v, _ = propagate_nominal(x, earth_no_rate, gyro, accel, 0.005, prev_t, prev_v)
    assert angle_between(x.quat_wxyz, (1.0, 0.0, 0.0, 0.0)) > 0.9 * E.EARTH_RATE_RAD_S * 100.0


def test_constant_rate_gives_analytic_attitude_for_any_interval() -> None:
    earth = E.local_earth(0.0, 0.0, earth_rate_enabled=False)
    rate = (0.5, -0.3, 0.8)
    q0 = euler_to_quat(0.2, 0.1, -1.0)
    x = NominalState(quat_wxyz=q0)
    rng = np.random.default_rng(3)
    t = 0.0
    prev_t, prev_v = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    accel = (0.0, 0.0, 0.0)
    while t < 10.0:
        dt = float(rng.uniform(0.001, 0.03))  # jittery, varying interval
        prev_t, prev_v, _ = propagate_nominal(x, earth, rate, accel, dt, prev_t, prev_v)
        t += dt
    expected = quat_multiply(q0, quat_from_rotvec(*(r * t for r in rate)))
    assert angle_between(x.quat_wxyz, expected) < 1e-9


def coning_truth(t: float, half_angle: float, omega: float) -> tuple[float, float, float, float]:
    s = math.sin(half_angle)
    return (math.cos(half_angle), s * math.cos(omega * t), s * math.sin(omega * t), 0.0)


def coning_body_rate(t: float, half_angle: float, omega: float) -> np.ndarray:
    q = coning_truth(t, half_angle, omega)
    s = math.sin(half_angle)
    q_dot = (0.0, -s * omega * math.sin(omega * t), s * omega * math.cos(omega * t), 0.0)
    w = quat_multiply(quat_conjugate(q), q_dot)
    return 2.0 * np.array(w[1:])


def mean_rates(times: np.ndarray, half_angle: float, omega: float) -> list[tuple[float, float, float]]:
    # 5-point Gauss-Legendre on each interval: the mean rate an integrating IMU reports.
    nodes, weights = np.polynomial.legendre.leggauss(5)
    out = []
    for a, b in itertools.pairwise(times):
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        acc = sum(
            w * coning_body_rate(mid + half * n, half_angle, omega)
            for n, w in zip(nodes, weights, strict=True)
        )
        out.append(tuple(0.5 * acc))
    return out


def run_coning(dt: float, coning: bool) -> float:
    half_angle, omega, duration = math.radians(5.0), 2 * math.pi * 2.0, 5.0
    times = np.arange(0.0, duration + 1e-12, dt)
    earth = E.local_earth(0.0, 0.0, earth_rate_enabled=False)
    x = NominalState(quat_wxyz=coning_truth(0.0, half_angle, omega))
    prev_t, prev_v = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for r in mean_rates(times, half_angle, omega):
        prev_t, prev_v, _ = propagate_nominal(x, earth, r, (0.0, 0.0, 0.0), dt, prev_t, prev_v)
        if not coning:
            prev_t = (0.0, 0.0, 0.0)
    return angle_between(x.quat_wxyz, coning_truth(times[-1], half_angle, omega))


def test_coning_correction_reduces_error_and_converges_at_second_order() -> None:
    plain = run_coning(0.01, coning=False)
    corrected = run_coning(0.01, coning=True)
    assert corrected < plain / 10.0
    # Halving dt shrinks the corrected error at least 4x (second order or better).
    assert run_coning(0.005, coning=True) < corrected / 4.0


def test_an_air_relative_velocity_descending_through_the_shear_changes_by_its_profile() -> None:
    # GIVEN a level body descending at 2 m/s, sensing only what cancels gravity, with a shear of
    # (0.1, -0.05) /s at the reference height and a profile factor of 2.5 at its height
    lat, h = math.radians(47.0), 430.0
    earth = E.local_earth(lat, h, False)
    x = NominalState(latitude_rad=lat, height_m=h, velocity_ned_m_s=(0.0, 0.0, 2.0))
    x.wind_shear_per_s, x.wind_shear_factor = (0.1, -0.05), 2.5
    accel = (0.0, 0.0, -earth.gravity_m_s2)
    # WHEN integrated over 1 s
    prev_t, prev_v = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for _ in range(200):
        prev_t, prev_v, _ = propagate_nominal(x, earth, (0.0, 0.0, 0.0), accel, 0.005, prev_t, prev_v)
    # THEN the horizontal velocity changed by S k v_D t (the transport rate's share is ~1e-6)
    vn, ve, _ = x.velocity_ned_m_s
    assert vn == pytest.approx(0.1 * 2.5 * 2.0, rel=1e-4)
    assert ve == pytest.approx(-0.05 * 2.5 * 2.0, rel=1e-4)
