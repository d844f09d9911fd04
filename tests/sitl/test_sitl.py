"""Tests of the built-in SITL (sitl/): physics of the truth, sensor models, determinism, MAVLink I/O.

Reference formulas here are written separately from sitl/ on purpose (different but equivalent
forms) so a shared mistake is unlikely.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import sitl  # noqa: F401
except ImportError:  # running from a checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import itertools

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from sitl import SimulationRun, scenario_names, simulate
from sitl import rotation as rot
from sitl.atmosphere import altitude_from_pressure, pressure_from_altitude
from sitl.cli import build_parser, main
from sitl.mavlink_out import Impairments, encode_bytes, encode_run
from sitl.runner import TLOG_EPOCH_US, TRUTH_COLUMNS
from sitl.scenario import ScenarioError, load_scenario
from sitl.sensors.common import gauss_markov

OMEGA_E = 7.292115e-5  # WGS-84 earth rate, rad/s
G0 = 9.80665

EXPECTED_SCENARIOS = {
    "static", "hover", "maneuver", "fixedwing", "magdisturb", "vibration", "thermal", "long", "hardiron",
}  # fmt: skip


# ---------------------------------------------------------------- independent reference formulas
def ref_normal_gravity(lat: float, h: float) -> float:
    """Somigliana in the (a ge cos^2 + b gp sin^2) / sqrt(a^2 cos^2 + b^2 sin^2) form, plus the
    first-order free-air gradient -3.0877e-6 (1 - 0.00142 sin^2) per metre (Heiskanen & Moritz)."""
    a, b = 6378137.0, 6356752.3142
    ge, gp = 9.7803253359, 9.8321849378
    c2, s2 = math.cos(lat) ** 2, math.sin(lat) ** 2
    g0 = (a * ge * c2 + b * gp * s2) / math.sqrt(a * a * c2 + b * b * s2)
    return float(g0 - 3.0877e-6 * (1 - 0.00142 * s2) * h + 7.2e-14 * h * h)


def ref_eq3_altitude(p_pa: float) -> float:
    """The paper's eq. 3 (geopotential altitude from pressure), then geopotential -> geometric."""
    hgp = 44330.769 * (1.0 - float((p_pa / 101325.0) ** 0.19026))
    r = 6356766.0
    return r * hgp / (r - hgp)


def quat_from_axis_angle(axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.column_stack([np.cos(ang / 2), np.outer(np.sin(ang / 2), axis)])


def write_scenario(tmp_path: Path, name: str, body: str) -> Path:
    site = """
[site]
latitude_deg = 47.397742
longitude_deg = 8.545594
altitude_m = 488.0
mag_field_ned_gauss = [0.215248, 0.013576, 0.433138]
"""
    p = tmp_path / f"{name}.toml"
    p.write_text(body + site, encoding="utf-8")
    return p


# ---------------------------------------------------------------- scenarios
def test_scenario_list_and_every_scenario_starts_stationary_and_lands() -> None:
    assert set(scenario_names()) >= EXPECTED_SCENARIOS
    headings = []
    for name in sorted(EXPECTED_SCENARIOS):
        sc = load_scenario(name)
        # Whole scenario on a coarse grid: just the kinematics (fast); also proves it stays above ground.
        run = simulate(
            name, seed=4, imu_rate_hz=50.0, mag_rate_hz=10.0, baro_rate_hz=10.0, truth_rate_hz=50.0
        )
        assert abs(run.duration_s - sc.duration_s) < 0.05
        lab, t0, t1 = run.windows[0]
        assert (lab, t0) == ("stationary", 0.0) and t1 >= 10.0
        still = run.truth.t_s <= 10.0
        assert np.abs(run.truth.vel_ned_m_s[still]).max() < 1e-9
        assert np.abs(run.truth.alt_m[still] - run.site.altitude_m).max() < 1e-9
        assert np.degrees(np.abs(run.truth.euler_rad[still, :2])).max() < 3.0  # level-ish
        assert abs(run.truth.alt_m[-1] - run.site.altitude_m) < 0.01  # ends on the ground
        assert np.linalg.norm(run.truth.vel_ned_m_s[-1]) < 1e-6
        assert run.truth.alt_m.min() > run.site.altitude_m - 0.1
        headings.append(run.initial_heading_rad)
    assert len({round(h, 6) for h in headings}) == len(headings)  # random per (seed, scenario)
    durations = {n: load_scenario(n).duration_s for n in EXPECTED_SCENARIOS}
    assert durations["static"] == 300 and durations["long"] == 1800 and durations["fixedwing"] == 600


def test_heading_random_per_seed() -> None:
    h = [simulate("static", seed=s, duration_s=1.0, imu_rate_hz=50.0).initial_heading_rad for s in range(5)]
    assert len({round(x, 6) for x in h}) == 5


def test_scenario_parser_rejects_bad_files(tmp_path: Path) -> None:
    bad_key = write_scenario(tmp_path, "bad1", 'segments = [{ type = "hold", duration_s = 12, speed = 3 }]\n')
    with pytest.raises(ScenarioError, match="unknown key"):
        load_scenario(bad_key)
    short = write_scenario(tmp_path, "bad2", 'segments = [{ type = "hold", duration_s = 5 }]\n')
    with pytest.raises(ScenarioError, match="at least 10 s"):
        load_scenario(short)
    under = write_scenario(
        tmp_path,
        "bad3",
        'segments = [{ type = "hold", duration_s = 10 },\n'
        '  { type = "climb", height_m = -3, duration_s = 3 }]\n',
    )
    with pytest.raises(ScenarioError, match="below the ground"):
        simulate(under, imu_rate_hz=50.0)
    with pytest.raises(KeyError):
        simulate("no_such_scenario")


# ---------------------------------------------------------------- truth physics
@pytest.mark.parametrize("name", ["static", "thermal"])  # Canberra (south) and Zurich (north)
def test_stationary_truth_on_rotating_earth(name: str) -> None:
    run = simulate(name, seed=2, imu_rate_hz=100.0, duration_s=20.0, ideal=True)
    lat, h = run.truth.lat_rad[0], run.truth.alt_m[0]
    assert math.isclose(math.degrees(lat), run.site.latitude_deg, abs_tol=1e-12)
    q = run.truth.quat_wxyz[0]
    assert np.abs(run.truth.quat_wxyz - q).max() < 1e-12  # does not move relative to the earth
    w_b = run.imu.gyro_rad_s.mean(axis=0)
    assert math.isclose(np.linalg.norm(w_b), OMEGA_E, rel_tol=1e-9)
    w_n = rot.rotate(q, w_b)
    expect = OMEGA_E * np.array([math.cos(lat), 0.0, -math.sin(lat)])
    assert np.abs(w_n - expect).max() < 1e-12
    if lat < 0:
        assert w_n[2] > 0  # southern hemisphere: vertical earth-rate component points down (+D)
    f_b = run.imu.accel_m_s2.mean(axis=0)
    assert math.isclose(np.linalg.norm(f_b), ref_normal_gravity(lat, h), abs_tol=2e-5)
    f_n = rot.rotate(q, f_b)
    assert np.abs(f_n[:2]).max() < 1e-9 and f_n[2] < 0  # reaction to gravity is "up" (-D)

    # With sensor errors: bias-corrected mean magnitude still gravity within noise + scale error.
    noisy = simulate(name, seed=2, imu_rate_hz=100.0, duration_s=20.0)
    corrected = (noisy.imu.accel_m_s2 - noisy.truth.accel_bias_m_s2).mean(axis=0)
    assert abs(np.linalg.norm(corrected) - ref_normal_gravity(lat, h)) < 0.1
    assert abs(np.linalg.norm(noisy.imu.accel_m_s2.mean(axis=0)) - 9.8) < 0.6  # within turn-on bias


def test_constant_rate_spin_matches_analytic_rotation(tmp_path: Path) -> None:
    path = write_scenario(
        tmp_path,
        "spin",
        'initial_heading_deg = 30.0\nsegments = [{ type = "hold", duration_s = 10 },'
        ' { type = "spin", rate_dps = 36, duration_s = 12, ramp_s = 1 },'
        ' { type = "hold", duration_s = 3 }]\n',
    )
    run = simulate(path, seed=3, imu_rate_hz=200.0, ideal=True)
    t, q = run.truth.t_s, run.truth.quat_wxyz
    ia = int(np.searchsorted(t, 12.0))
    plateau = (t >= t[ia]) & (t <= 20.5)
    rate = math.radians(36.0)
    # On the ground the body turns about the local vertical (NED down) at exactly 36 deg/s.
    q_expect = rot.quat_mul(
        quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), rate * (t[plateau] - t[ia])), q[ia]
    )
    err = rot.quat_to_rotvec(rot.quat_mul(rot.quat_conj(q_expect), q[plateau]))
    assert np.abs(err).max() < 1e-9
    # Total heading change = rate * (T - ramp) for s7 ramps; the body tilt is kept.
    e = run.truth.euler_rad
    dpsi = math.remainder(e[-1, 2] - e[0, 2], 2 * math.pi)
    assert math.isclose(dpsi, math.remainder(rate * 11.0, 2 * math.pi), abs_tol=1e-6)
    assert np.abs(e[-1, :2] - e[0, :2]).max() < 1e-9
    # Gyro truth on the plateau: C_n^b (rate * down + earth rate).
    lat = run.truth.lat_rad[0]
    w_n = np.array([OMEGA_E * math.cos(lat), 0.0, rate - OMEGA_E * math.sin(lat)])
    w_b = rot.rotate_inverse(q[plateau], w_n)
    assert np.abs(run.imu.gyro_rad_s[plateau][1:] - w_b[1:]).max() < 1e-6


def _strapdown(run: SimulationRun, k_end: int) -> tuple[np.ndarray, np.ndarray]:
    """Minimal independent strapdown (NED, rotating earth) driven by the ideal IMU samples."""
    dt = 1.0 / run.imu_rate_hz
    tr = run.truth
    a, e2, we = 6378137.0, 6.69437999014e-3, OMEGA_E
    q, v = tr.quat_wxyz[0].copy(), tr.vel_ned_m_s[0].copy()
    lat, h = tr.lat_rad[0], tr.alt_m[0]
    qs, vs = [q], [v]
    for k in range(1, k_end):
        s = math.sin(lat)
        rn = a / math.sqrt(1 - e2 * s * s)
        rm = rn * (1 - e2) / (1 - e2 * s * s)
        w_ie = we * np.array([math.cos(lat), 0.0, -s])
        w_en = np.array([v[1] / (rn + h), -v[0] / (rm + h), -v[1] * math.tan(lat) / (rn + h)])
        q_old = q
        q = rot.quat_mul(q, rot.rotvec_to_quat(run.imu.gyro_rad_s[k] * dt))
        q = rot.quat_normalize(rot.quat_mul(rot.rotvec_to_quat(-(w_ie + w_en) * dt), q))
        f_n = rot.rotate(rot.quat_normalize(q + q_old), run.imu.accel_m_s2[k])
        g = ref_normal_gravity(lat, h)
        v = v + dt * (f_n - np.cross(2 * w_ie + w_en, v) + np.array([0.0, 0.0, g]))
        lat, h = tr.lat_rad[k], tr.alt_m[k]  # position from truth keeps the test short
        qs.append(q)
        vs.append(v)
    return np.array(qs), np.array(vs)


def test_ideal_imu_reintegrates_to_truth() -> None:
    """IMU truth (interval means) is consistent with the truth attitude and velocity."""
    run = simulate("maneuver", seed=5, imu_rate_hz=100.0, duration_s=75.0, ideal=True)
    k_end = len(run.truth.t_s)
    qs, vs = _strapdown(run, k_end)
    att_err = np.degrees(
        np.linalg.norm(rot.quat_to_rotvec(rot.quat_mul(rot.quat_conj(run.truth.quat_wxyz), qs)), axis=1)
    )
    assert att_err.max() < 0.01
    assert np.abs(vs - run.truth.vel_ned_m_s).max() < 0.01
    assert np.abs(run.truth.vel_ned_m_s).max() > 6.0  # it did move
    assert np.degrees(np.abs(run.truth.euler_rad[:, :2])).max() > 15.0  # and tilt


def test_imu_sample_is_interval_mean() -> None:
    fast = simulate("maneuver", seed=1, imu_rate_hz=1000.0, duration_s=40.0, ideal=True)
    slow = simulate("maneuver", seed=1, imu_rate_hz=100.0, duration_s=40.0, ideal=True)
    assert slow.imu.t_s[0] == pytest.approx(0.01) and fast.imu.t_s[0] == pytest.approx(0.001)
    assert np.allclose(np.diff(slow.imu.t_s), 0.01)
    for a, b in ((fast.imu.gyro_rad_s, slow.imu.gyro_rad_s), (fast.imu.accel_m_s2, slow.imu.accel_m_s2)):
        assert np.abs(a.reshape(-1, 10, 3).mean(axis=1) - b).max() < 1e-12
    assert np.abs(fast.truth.quat_wxyz[9::10] - slow.truth.quat_wxyz).max() < 1e-14


def test_multirotor_thrust_along_minus_z() -> None:
    run = simulate("maneuver", seed=1, imu_rate_hz=100.0, duration_s=150.0, ideal=True)
    f = run.truth.accel_m_s2
    lateral = np.linalg.norm(f[:, :2], axis=1) / np.linalg.norm(f, axis=1)
    # Only the ground tilt (<= 1.5 deg per axis) gives body-horizontal specific force.
    assert lateral.max() < math.sin(math.radians(1.5 * math.sqrt(2)))
    air = run.truth.alt_m - run.site.altitude_m > 1.0
    assert np.abs(f[air, :2]).max() < 1e-4
    tilt = np.degrees(np.arccos(np.cos(run.truth.euler_rad[:, 0]) * np.cos(run.truth.euler_rad[:, 1])))
    assert 25.0 < tilt.max() < 36.0
    acc_h = np.linalg.norm(np.gradient(run.truth.vel_ned_m_s[:, :2], 0.01, axis=0), axis=1)
    assert acc_h.max() > 0.45 * G0


def test_fixedwing_coordinated_turn() -> None:
    run = simulate("fixedwing", seed=2, imu_rate_hz=50.0, duration_s=112.0, ideal=True)
    turns = run.windows_labelled("turn")
    t0, t1 = turns[0]
    assert (t0, t1) == (45.0, 112.0)
    tr = run.truth
    i = (tr.t_s > t0 + 4) & (tr.t_s < t1 - 4)
    bank = math.radians(35.0)
    f = run.imu.accel_m_s2[i]
    g = np.array([ref_normal_gravity(la, h) for la, h in zip(tr.lat_rad[i], tr.alt_m[i], strict=True)])
    assert np.abs(f[:, 1]).max() < 1e-4  # no lateral specific force
    assert (f[:, 2] < -0.9 * g / math.cos(bank)).all()  # along -Z (trim pitch 2 deg)
    # |f| = g / cos(bank), up to Coriolis/transport-rate terms (2 * 7.3e-5 * 20 m/s ~ 3e-4 g).
    assert np.abs(np.linalg.norm(f, axis=1) * math.cos(bank) / g - 1.0).max() < 4e-4
    assert np.abs(np.degrees(tr.euler_rad[i, 0]) - 35.0).max() < 0.1
    speed = np.linalg.norm(tr.vel_ned_m_s[i], axis=1)
    assert np.abs(speed - 20.0).max() < 1e-6
    yaw = np.unwrap(tr.euler_rad[i, 2])
    rate = np.polyfit(tr.t_s[i], yaw, 1)[0]
    assert math.isclose(rate, g.mean() * math.tan(bank) / 20.0, rel_tol=2e-4)


# ---------------------------------------------------------------- sensors
def test_baro_isa_round_trip() -> None:
    assert pressure_from_altitude(0.0) == pytest.approx(101325.0, abs=1e-9)
    for h in (-200.0, 0.0, 488.0, 584.0, 1500.0, 5000.0, 10000.0):
        p = float(pressure_from_altitude(h))
        assert ref_eq3_altitude(p) == pytest.approx(h, abs=1e-6)
        assert float(altitude_from_pressure(p)) == pytest.approx(h, abs=1e-6)
    assert 94000 < pressure_from_altitude(584.0) < 95000  # ~12 Pa/m near the ground
    run = simulate("hover", seed=1, duration_s=30.0, imu_rate_hz=50.0)
    rest = run.baro.t_s < 11.0
    h_meas = altitude_from_pressure(run.baro.pressure_pa[rest])
    assert abs(h_meas.mean() - run.site.altitude_m) < 1.0  # GM drift is a few tens of cm
    assert 0.08 < np.std(h_meas) < 0.4  # noise ~0.1-0.3 m
    top = (run.baro.t_s > 19.0) & (run.baro.t_s < 21.0)
    assert abs(altitude_from_pressure(run.baro.pressure_pa[top]).mean() - run.site.altitude_m - 5.0) < 1.5
    assert np.all(np.abs(run.baro.pressure_pa - np.round(run.baro.pressure_pa)) < 1e-9)  # 1 Pa LSB


def test_gauss_markov_statistics() -> None:
    rng = np.random.default_rng(123)
    sigma, tau = 2.0, 50.0
    x = gauss_markov(rng, 400_000, 1.0, sigma, tau, dims=1)[:, 0]
    assert np.var(x) == pytest.approx(sigma**2, rel=0.1)
    xc = x - x.mean()
    lag = int(tau)
    rho = np.dot(xc[:-lag], xc[lag:]) / np.dot(xc, xc)
    assert rho == pytest.approx(math.exp(-1.0), abs=0.05)
    rho1 = np.dot(xc[:-1], xc[1:]) / np.dot(xc, xc)
    assert rho1 == pytest.approx(math.exp(-1.0 / tau), abs=0.01)


def test_imu_noise_bias_and_quantisation() -> None:
    run = simulate("static", seed=7, imu_rate_hz=200.0, duration_s=60.0)
    cfg = run.sensor_config.imu
    gyro_err = run.imu.gyro_rad_s - run.truth.gyro_bias_rad_s - run.truth.gyro_rad_s
    sig = math.radians(cfg.gyro_noise_density_dps_rthz) * math.sqrt(200.0)
    assert np.std(gyro_err, axis=0) == pytest.approx([sig] * 3, rel=0.15)
    lsb_g = math.radians(2000.0) / 32768
    assert np.abs(run.imu.gyro_rad_s / lsb_g - np.round(run.imu.gyro_rad_s / lsb_g)).max() < 1e-6
    lsb_a = 16 * G0 / 32768
    assert np.abs(run.imu.accel_m_s2 / lsb_a - np.round(run.imu.accel_m_s2 / lsb_a)).max() < 1e-6
    # Turn-on biases are the dominant gyro error and what a stationary average recovers.
    mean_bias = run.imu.gyro_rad_s.mean(axis=0) - run.truth.gyro_rad_s.mean(axis=0)
    assert np.abs(mean_bias - run.truth.gyro_bias_rad_s.mean(axis=0)).max() < 2e-4
    assert np.abs(run.truth.gyro_bias_rad_s[0]).max() > math.radians(0.02)
    temp = run.imu.temperature_c
    assert temp.min() > 23.0 and temp.max() < 36.0  # near-constant board temperature


def test_thermal_ramp_moves_biases_by_tempco() -> None:
    run = simulate("thermal", seed=3, imu_rate_hz=50.0, mag_rate_hz=10.0, baro_rate_hz=10.0)
    (w,) = run.windows_labelled("thermal_ramp")
    assert w == (60.0, 540.0)
    t = run.truth.t_s
    assert run.truth.temperature_c[t < 60].max() == pytest.approx(20.0)
    assert run.truth.temperature_c[-1] == pytest.approx(60.0)
    e = run.sensor_config.imu_errors
    db = run.truth.gyro_bias_rad_s[t > 560].mean(0) - run.truth.gyro_bias_rad_s[t < 40].mean(0)
    gm = math.radians(run.sensor_config.imu.gyro_gm_sigma_dps)
    assert np.abs(db - 40.0 * e.gyro_tempco_rad_s_per_c).max() < 4 * gm
    assert np.abs(run.imu.temperature_c - run.truth.temperature_c).max() < 0.1


def test_mag_at_rest_and_disturbance() -> None:
    no_soft = {"mag": {"soft_iron_diag_sigma": 0.0, "soft_iron_offdiag_sigma": 0.0}}
    run = simulate("magdisturb", seed=1, imu_rate_hz=200.0, duration_s=80.0, overrides=no_soft)
    hard = run.truth.mag_hard_iron_gauss
    assert 0.010 <= np.linalg.norm(hard) <= 0.020
    rest = run.mag.t_s < 10.0
    mag_norm = np.linalg.norm(run.mag.field_gauss[rest], axis=1)
    assert np.abs(mag_norm - run.site.field_strength_gauss).max() < np.linalg.norm(hard) + 0.012
    mean_rest = (run.mag.field_gauss[rest] - hard).mean(0)
    assert abs(np.linalg.norm(mean_rest) - run.site.field_strength_gauss) < 1e-3

    # Mag samples at 50 Hz fall on every 4th IMU truth sample; remove iron with truth, go to NED.
    idx = np.searchsorted(run.truth.t_s, run.mag.t_s - 1e-9)
    assert np.abs(run.truth.t_s[idx] - run.mag.t_s).max() < 1e-9
    m_n = rot.rotate(run.truth.quat_wxyz[idx], run.mag.field_gauss - hard)
    m0 = run.site.mag_field_ned_gauss
    (win,) = run.windows_labelled("mag_disturbance")
    assert win == (50.0, 70.0)
    inside = (run.mag.t_s > win[0] + 1.5) & (run.mag.t_s < win[1] - 1.5)
    before = (run.mag.t_s > 20.0) & (run.mag.t_s < win[0])
    ang = np.degrees(rot.angle_between(m_n, m0))
    ratio = np.linalg.norm(m_n, axis=1) / np.linalg.norm(m0)
    assert np.median(ang[inside]) == pytest.approx(20.0, abs=1.0)
    assert np.median(ratio[inside]) == pytest.approx(1.3, abs=0.01)
    assert np.median(ang[before]) < 0.6 and abs(np.median(ratio[before]) - 1) < 0.01
    dist = run.truth.mag_disturbed
    assert dist[(run.truth.t_s > 50.01) & (run.truth.t_s < 69.99)].all()
    assert not dist[(run.truth.t_s < 50.0) | (run.truth.t_s > 70.0)].any()


def test_hardiron_scenario_uncalibrated_offset() -> None:
    run = simulate("hardiron", seed=9, imu_rate_hz=50.0, duration_s=12.0)
    assert np.linalg.norm(run.truth.mag_hard_iron_gauss) == pytest.approx(0.15, abs=1e-12)
    soft = run.truth.mag_soft_iron
    assert np.allclose(soft, soft.T) and 0 < np.abs(soft - np.eye(3)).max() < 0.15
    offset = run.mag.field_gauss.mean(0) - run.mag.field_true_gauss.mean(0)
    assert np.linalg.norm(offset - run.truth.mag_hard_iron_gauss) < 0.05  # soft-iron part only


def test_vibration_aliases_into_accel() -> None:
    run = simulate("vibration", seed=1, imu_rate_hz=200.0, duration_s=40.0)
    t = run.imu.t_s
    before, during = t < 11.5, (t > 25.0) & (t < 40.0)
    err = run.imu.accel_m_s2 - run.truth.accel_m_s2
    assert np.std(err[during, 2]) > 10 * np.std(err[before, 2])
    assert np.std(err[during, 2]) > 1.0  # several m/s^2 lines survive the 5 ms average (aliased)
    gerr = run.imu.gyro_rad_s - run.truth.gyro_rad_s
    assert np.std(gerr[during, 0]) > 2 * np.std(gerr[before, 0])
    ideal = simulate("vibration", seed=1, imu_rate_hz=200.0, duration_s=40.0, ideal=True)
    assert np.abs(ideal.imu.accel_m_s2 - ideal.truth.accel_m_s2).max() < 1e-12


# ---------------------------------------------------------------- determinism and API
def test_determinism_and_independent_streams() -> None:
    a = simulate("hover", seed=5, duration_s=25.0)
    b = simulate("hover", seed=5, duration_s=25.0)
    for x, y in (
        (a.imu.gyro_rad_s, b.imu.gyro_rad_s), (a.imu.accel_m_s2, b.imu.accel_m_s2),
        (a.mag.field_gauss, b.mag.field_gauss), (a.baro.pressure_pa, b.baro.pressure_pa),
        (a.truth.quat_wxyz, b.truth.quat_wxyz),
    ):  # fmt: skip
        assert np.array_equal(x, y)
    c = simulate("hover", seed=6, duration_s=25.0)
    assert not np.array_equal(a.imu.gyro_rad_s, c.imu.gyro_rad_s)
    assert not np.array_equal(a.truth.quat_wxyz, c.truth.quat_wxyz)
    d = simulate("hover", seed=5, duration_s=25.0, mag_rate_hz=20.0, baro_rate_hz=10.0)
    assert np.array_equal(a.imu.gyro_rad_s, d.imu.gyro_rad_s)  # mag/baro rates do not touch IMU noise
    assert np.array_equal(a.imu.accel_m_s2, d.imu.accel_m_s2)
    e = simulate("hover", seed=5, duration_s=10.0)
    assert np.array_equal(a.imu.gyro_rad_s[: len(e.imu.t_s)], e.imu.gyro_rad_s)  # shorter run = prefix


def test_run_api_shapes_and_read_only() -> None:
    run = simulate(
        "maneuver", seed=1, imu_rate_hz=200.0, mag_rate_hz=50.0, baro_rate_hz=25.0, duration_s=10.0
    )
    n, m, k = len(run.imu.t_s), len(run.mag.t_s), len(run.baro.t_s)
    assert (n, m, k) == (2000, 500, 250)
    assert run.scenario == "maneuver" and run.seed == 1
    assert run.imu.gyro_rad_s.shape == run.imu.accel_m_s2.shape == (n, 3)
    assert run.imu.temperature_c.shape == (n,)
    assert run.mag.field_gauss.shape == (m, 3)
    assert run.baro.pressure_pa.shape == run.baro.temperature_c.shape == (k,)
    tr = run.truth
    assert tr.quat_wxyz.shape == (n, 4) and tr.euler_rad.shape == (n, 3) and tr.vel_ned_m_s.shape == (n, 3)
    for arr in (tr.lat_rad, tr.lon_rad, tr.alt_m, tr.temperature_c, tr.mag_disturbed):
        assert arr.shape == (n,)
    assert tr.gyro_bias_rad_s.shape == tr.accel_bias_m_s2.shape == (n, 3)
    assert tr.mag_hard_iron_gauss.shape == (3,)
    assert np.allclose(np.linalg.norm(tr.quat_wxyz, axis=1), 1.0)
    assert np.allclose(rot.euler_to_quat(*tr.euler_rad.T) * np.sign(tr.quat_wxyz[:, :1]), tr.quat_wxyz)
    s = run.site
    assert s.field_strength_gauss == pytest.approx(np.linalg.norm(s.mag_field_ned_gauss))
    assert s.declination_deg == pytest.approx(12.68, abs=0.05)
    assert s.inclination_deg == pytest.approx(-66.05, abs=0.05)
    assert np.abs(run.imu.accel_m_s2[:100].mean(0) - [0, 0, -9.8]).max() < 0.8
    with pytest.raises(ValueError):
        run.imu.gyro_rad_s[0, 0] = 1.0
    assert run.sensor_config.imu.gyro_range_dps == 2000.0


# ---------------------------------------------------------------- MAVLink
def _parse(data: bytes) -> list[mavlink2.MAVLink_message]:
    parser = mavlink2.MAVLink(None)
    msgs = parser.parse_buffer(data) or []
    assert parser.total_receive_errors == 0
    return msgs


def test_mavlink_encoding_units_and_flags() -> None:
    run = simulate("maneuver", seed=1, imu_rate_hz=200.0, duration_s=4.0)
    data = encode_bytes(
        run,
        messages=("raw_imu", "scaled_imu", "scaled_imu2", "highres_imu", "scaled_pressure"),
        sysid=7,
        compid=9,
    )
    msgs = _parse(data)
    by: dict[str, list[mavlink2.MAVLink_message]] = {}
    for msg in msgs:
        by.setdefault(msg.get_type(), []).append(msg)
        assert msg.get_srcSystem() == 7 and msg.get_srcComponent() == 9
    assert {k: len(v) for k, v in by.items()} == {
        "HEARTBEAT": 5, "RAW_IMU": 800, "SCALED_IMU": 800, "SCALED_IMU2": 800, "HIGHRES_IMU": 800,
        "SCALED_PRESSURE": 100,
    }  # fmt: skip
    assert msgs[0].get_type() == "HEARTBEAT"
    hb = by["HEARTBEAT"][0]
    # A kinematic path (no rotor-drag physics) is not announced as a quadrotor: the estimator's
    # drag aid would read its specific force as rotor drag.
    assert hb.type == mavlink2.MAV_TYPE_GENERIC and hb.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    raw = by["RAW_IMU"]
    assert raw[0].get_msgId() == mavlink2.MAVLINK_MSG_ID_RAW_IMU == 27
    zacc = np.array([r.zacc for r in raw])
    assert abs(zacc.mean() + 1000) < 80  # mg, at rest level: about -1 g on Z
    t_us = np.array([r.time_usec for r in raw])
    assert np.all(np.diff(t_us) > 0) and t_us[0] == 5000
    assert np.array_equal(t_us, np.round(run.imu.t_s * 1e6))
    gx = np.array([r.xgyro for r in raw])
    assert np.array_equal(gx, np.round(run.imu.gyro_rad_s[:, 0] * 1000))  # mrad/s
    assert all(r.id == 0 and abs(r.temperature - 100 * run.imu.temperature_c[0]) < 50 for r in raw)
    # Stale mag: 50 Hz mag in a 200 Hz stream -> each mag value appears 4 times in a row.
    xmag = np.array([r.xmag for r in raw])
    assert np.array_equal(xmag[3::4], np.round(run.mag.field_gauss[:, 0] * 1000))
    assert np.array_equal(xmag[4::4], xmag[3:-1:4]) and (xmag[:3] == 0).all()
    sc = by["SCALED_IMU"]
    assert np.all(np.diff([s.time_boot_ms for s in sc]) >= 0)
    assert [s.zacc for s in sc] == list(zacc) and [s.zacc for s in by["SCALED_IMU2"]] == list(zacc)
    hr = by["HIGHRES_IMU"]
    flags = np.array([h.fields_updated for h in hr])
    mag_bits = (flags & 0x1C0) == 0x1C0
    baro_bits = (flags & (512 | 2048)) == (512 | 2048)
    assert ((flags & 0x3F) == 0x3F).all()  # accel + gyro always fresh
    assert ((flags & 1024) == 0).all()  # never a differential pressure
    assert mag_bits.sum() == 200 and np.array_equal(np.nonzero(mag_bits)[0], np.arange(3, 800, 4))
    assert baro_bits.sum() == 100 and np.array_equal(np.nonzero(baro_bits)[0], np.arange(7, 800, 8))
    assert hr[3].xmag == pytest.approx(run.mag.field_gauss[0, 0], abs=1e-6)  # gauss
    assert hr[9].abs_pressure == pytest.approx(run.baro.pressure_pa[0] / 100.0, abs=1e-3)  # hPa, stale
    assert hr[9].pressure_alt == pytest.approx(run.site.altitude_m, abs=3.0)
    assert hr[100].zacc == pytest.approx(run.imu.accel_m_s2[100, 2], abs=1e-5)
    sp = by["SCALED_PRESSURE"]
    assert [s.time_boot_ms for s in sp[:3]] == [40, 80, 120]
    assert sp[0].press_abs == pytest.approx(run.baro.pressure_pa[0] / 100.0, abs=1e-3)
    assert abs(sp[0].temperature - 100 * run.baro.temperature_c[0]) <= 1


def test_mavlink_impairments_deterministic() -> None:
    run = simulate("hover", seed=2, imu_rate_hz=100.0, duration_s=5.0)
    clean = list(encode_run(run))
    imp = Impairments(jitter_ms=3.0, drop_prob=0.1, dup_prob=0.05)
    p1 = list(encode_run(run, impairments=imp))
    p2 = list(encode_run(run, impairments=imp))
    assert [p.data for p in p1] == [p.data for p in p2]
    assert 0.8 * len(clean) < len(p1) < 0.97 * len(clean)
    dups = sum(1 for a, b in itertools.pairwise(p1) if a.data == b.data)
    assert dups > 0
    assert all(b.t_s >= a.t_s for a, b in itertools.pairwise(p1))
    raw = [m for m in _parse(b"".join(p.data for p in p1)) if m.get_type() == "RAW_IMU"]
    t_us = np.array([m.time_usec for m in raw])
    assert np.all(np.diff(t_us) >= 0)
    nominal = np.round(np.array([m.time_usec for m in raw]) / 1e4) * 1e4
    assert 0 < np.abs(t_us - nominal).max() <= 1500 + 1
    seqs = [m.get_seq() for m in _parse(b"".join(p.data for p in p1))]
    assert len(set(seqs)) < len(seqs)  # duplicates carry the same sequence number


# ---------------------------------------------------------------- runner / CLI
def test_cli_tlog_and_truth_csv(tmp_path: Path) -> None:
    tlog, truth = tmp_path / "run.tlog", tmp_path / "truth.csv"
    args = ["--scenario", "hover", "--seed", "3", "--duration", "3"]
    args += ["--tlog", str(tlog), "--truth", str(truth)]
    assert main([*args, "--speed", "0", "--quiet", "--messages", "raw_imu,highres_imu,scaled_pressure"]) == 0
    raw_bytes = tlog.read_bytes()
    (first_us,) = struct.unpack(">Q", raw_bytes[:8])
    assert first_us == TLOG_EPOCH_US
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil  # type: ignore[import-untyped, unused-ignore]

    conn = mavutil.mavlink_connection(str(tlog))
    counts: dict[str, int] = {}
    stamps = []
    while (msg := conn.recv_match()) is not None:
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
        stamps.append(msg._timestamp)
    conn.close()
    assert counts == {"HEARTBEAT": 4, "RAW_IMU": 600, "HIGHRES_IMU": 600, "SCALED_PRESSURE": 75}
    assert np.all(np.diff(stamps) >= 0) and stamps[-1] - stamps[0] == pytest.approx(3.0, abs=0.01)
    lines = truth.read_text().splitlines()
    assert lines[0].split(",") == list(TRUTH_COLUMNS) and len(TRUTH_COLUMNS) == 22
    assert len(lines) - 1 == 600
    table = np.loadtxt(truth, delimiter=",", skiprows=1)
    run = simulate("hover", seed=3, duration_s=3.0)
    assert np.allclose(table[:, 0], run.truth.t_s)
    assert np.allclose(table[:, 1:5], run.truth.quat_wxyz, atol=1e-9)
    assert np.allclose(table[:, 8], run.truth.lat_rad, atol=1e-11)
    # Same arguments -> byte-identical log.
    tlog2 = tmp_path / "run2.tlog"
    argv = ["--scenario", "hover", "--seed", "3", "--duration", "3", "--tlog", str(tlog2), "--quiet"]
    assert main([*argv, "--messages", "raw_imu,highres_imu,scaled_pressure"]) == 0
    assert tlog2.read_bytes() == raw_bytes
    assert (tmp_path / "run2.truth.csv").exists()  # truth defaults to beside the tlog


def test_cli_udp_delivery() -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    try:
        argv = ["--scenario", "static", "--duration", "2", "--imu-rate", "50"]
        rc = main([*argv, "--udp", f"127.0.0.1:{port}", "--speed", "0", "--quiet"])
        assert rc == 0
        sock.settimeout(0.5)
        datagrams = []
        try:
            while True:
                datagrams.append(sock.recv(4096))
        except TimeoutError:
            pass
    finally:
        sock.close()
    assert len(datagrams) == 3 + 100 + 50  # heartbeats, RAW_IMU, SCALED_PRESSURE
    msgs = _parse(b"".join(datagrams))
    assert len(msgs) == len(datagrams)
    assert {m.get_type() for m in msgs} == {"HEARTBEAT", "RAW_IMU", "SCALED_PRESSURE"}


def test_cli_parser_and_list(capsys: pytest.CaptureFixture[str]) -> None:
    p = build_parser()
    a = p.parse_args(
        ["--scenario", "fixedwing", "--imu-rate", "400", "--udp", "127.0.0.1:14551", "--jitter-ms", "2"]
    )
    assert (a.scenario, a.imu_rate, a.udp, a.jitter_ms, a.speed, a.sysid, a.compid) == (
        "fixedwing", 400.0, "127.0.0.1:14551", 2.0, 1.0, 1, 1,
    )  # fmt: skip
    assert main(["--list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in EXPECTED_SCENARIOS)
    with pytest.raises(SystemExit):
        main(["--imu-rate", "5000"])
    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, "-m", "sitl", "--list"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=root, check=False)
    assert proc.returncode == 0 and "maneuver" in proc.stdout
