"""Tests of the SITL's opt-in models and the issue-11 scenarios (rotor drag and wind, fixed-wing long
turns with airspeed, hand-held shaking, compass off the WMM with motor interference, gyro drift
ramp, held baro and mag values, motor vibration behind the 20 Hz filter, GNSS and battery streams).

Reference values are recomputed here in other forms than sitl/ uses.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

try:
    import sitl
except ImportError:  # running from a checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from sitl import rotation as rot
from sitl import simulate
from sitl.mavlink_out import DEFAULT_MESSAGES, default_messages, encode_bytes, heartbeat_type
from sitl.runner import TRUTH_COLUMNS, TRUTH_EXTRA_COLUMNS, write_truth_csv
from sitl.scenario import ScenarioError, load_scenario

NEW_SCENARIOS = (
    "copter_drag", "copter_drag_nognss", "fw_turns", "handheld", "compass_off", "gyro_drift", "held_baro",
    "vibe_motor", "motor_bias", "copter_wobble", "copter_shear", "copter_shear_log",
)  # fmt: skip
OLD_SCENARIOS = (
    "static", "hover", "maneuver", "fixedwing", "magdisturb", "vibration", "thermal", "long", "magcal",
    "sixpos", "hardiron",
)  # fmt: skip


def _parse(data: bytes) -> dict[str, list[mavlink2.MAVLink_message]]:
    parser = mavlink2.MAVLink(None)
    msgs = parser.parse_buffer(data) or []
    assert parser.total_receive_errors == 0
    by: dict[str, list[mavlink2.MAVLink_message]] = {}
    for m in msgs:
        by.setdefault(m.get_type(), []).append(m)
    return by


def _windows(run: sitl.SimulationRun, label: str, margin: float = 0.0) -> np.ndarray:
    t = run.truth.t_s
    sel = np.zeros(len(t), dtype=bool)
    for a, b in run.windows_labelled(label):
        sel |= (t > a + margin) & (t < b - margin)
    return sel


# ---------------------------------------------------------------- all new scenarios
def test_new_scenarios_start_still_land_and_are_deterministic() -> None:
    for name in NEW_SCENARIOS:
        sc = load_scenario(name)
        run = simulate(
            name, seed=3, imu_rate_hz=50.0, mag_rate_hz=10.0, baro_rate_hz=10.0, truth_rate_hz=50.0
        )
        assert abs(run.duration_s - sc.duration_s) < 0.05, name
        assert run.windows[0][0] == "stationary" and run.windows[0][2] >= 10.0
        assert abs(run.truth.alt_m[-1] - run.site.altitude_m) < 0.01, name
        assert np.linalg.norm(run.truth.vel_ned_m_s[-1]) < 1e-6, name
        assert run.new_models, name  # every new scenario opts into something
    a = simulate("copter_drag", seed=2, duration_s=40.0, imu_rate_hz=100.0)
    b = simulate("copter_drag", seed=2, duration_s=40.0, imu_rate_hz=100.0)
    c = simulate("copter_drag", seed=3, duration_s=40.0, imu_rate_hz=100.0)
    assert encode_bytes(a) == encode_bytes(b)
    assert np.array_equal(a.truth.wind_ned_m_s, b.truth.wind_ned_m_s)
    assert a.gnss is not None and b.gnss is not None and c.gnss is not None
    assert np.array_equal(a.gnss.lat_rad, b.gnss.lat_rad)
    assert not np.array_equal(a.truth.wind_ned_m_s, c.truth.wind_ned_m_s)


def test_old_scenarios_keep_their_streams() -> None:
    """Older scenarios use none of the opt-in models: same messages, same truth columns, same bytes."""
    for name in OLD_SCENARIOS:
        run = simulate(name, seed=1, duration_s=12.0, imu_rate_hz=50.0, mag_rate_hz=10.0, baro_rate_hz=10.0)
        assert run.new_models == () and default_messages(run) == DEFAULT_MESSAGES, name
        assert run.gnss is None and run.airspeed is None and run.power_t_s is None
    # Pinned with the simulator as it was before the opt-in models (commit 31bb7f6): the maneuver tlog,
    # but for its HEARTBEAT's MAV_TYPE (GENERIC since the drag aid: a kinematic path is no quadrotor),
    # and with the compass delay (on by default since ArduPilot's compass showed one) set back to 0.
    run = simulate("maneuver", seed=1, overrides={"mag": {"delay_s": 0.0}})
    assert hashlib.sha256(encode_bytes(run)).hexdigest()[:16] == "73f1a2add603d29f"
    assert hashlib.sha256(encode_bytes(simulate("maneuver", seed=1))).hexdigest()[:16] != "73f1a2add603d29f"
    assert heartbeat_type(run) == 0
    assert heartbeat_type(simulate("copter_drag", seed=1, duration_s=12.0)) == 2  # rotor-drag physics


def test_180_s_scenario_generates_quickly() -> None:
    t0 = time.process_time()
    run = simulate("copter_drag", seed=1)
    encode_bytes(run)
    cpu = time.process_time() - t0
    assert run.duration_s == pytest.approx(180.0)
    assert cpu < 20.0  # about 3 s unloaded; CPU time, so a loaded machine does not fail it


# ---------------------------------------------------------------- 1. rotor drag and wind
def test_rotor_drag_steady_cruise_has_only_drag_specific_force() -> None:
    run = simulate("copter_drag", seed=1, imu_rate_hz=100.0, ideal=True)
    k = load_scenario("copter_drag").drag_k_per_s
    tr = run.truth
    cruise = _windows(run, "steady_cruise", margin=3.0)
    assert cruise.sum() > 100 * 40
    v_air_b = rot.rotate_inverse(tr.quat_wxyz, tr.vel_ned_m_s - tr.wind_ned_m_s)
    f = tr.accel_m_s2
    # Body x/y specific force is the rotor drag and nothing else; thrust carries the rest along -Z.
    assert np.abs(f[cruise, :2] + k * v_air_b[cruise, :2]).max() < 0.01
    assert np.abs(f[cruise, :2]).max() > 1.0  # drag is large at cruise...
    tilt = np.degrees(np.arccos(np.clip(np.cos(tr.euler_rad[:, 0]) * np.cos(tr.euler_rad[:, 1]), -1, 1)))
    assert tilt[cruise].min() > 4.0  # ...and the vehicle leans into the air-relative velocity
    # Wind makes air-relative and ground velocity differ, gusts make the air speed vary.
    ground = np.linalg.norm(tr.vel_ned_m_s, axis=1)
    assert np.abs(tr.airspeed_m_s[cruise] - ground[cruise]).max() > 1.0
    assert np.std(tr.wind_ned_m_s[:, 0]) > 0.2
    assert np.allclose(tr.wind_ned_m_s.mean(axis=0)[:2], (3.0, -2.0), atol=0.8)
    # Standing on the ground (before take-off): level-ish, no drag, motors idle after arming.
    still = tr.t_s < 14.0
    assert np.abs(f[still, :2]).max() < 0.35  # only the ground tilt
    assert np.all(tr.throttle[tr.t_s < 14.9] == 0.0) and 0.05 < tr.throttle[tr.t_s > 15.0][0] < 0.1


def test_a_drag_growing_with_thrust_is_k_times_the_thrust_ratio_in_banked_orbits() -> None:
    # GIVEN the orbit scenario, whose rotor drag grows as T / T_hover (drag_thrust_exponent 1)
    sc = load_scenario("copter_orbit_nognss")
    assert sc.drag_thrust_exponent == 1.0
    run = simulate("copter_orbit_nognss", seed=1, imu_rate_hz=100.0, duration_s=180.0, ideal=True)
    tr = run.truth
    fly = (tr.t_s > 25.0) & (tr.t_s < 170.0)  # airborne: cruise, both 20-deg orbits, the stop
    f = tr.accel_m_s2
    v_air_b = rot.rotate_inverse(tr.quat_wxyz, tr.vel_ned_m_s - tr.wind_ned_m_s)
    thrust_ratio = -f[:, 2] / 9.7966  # the site's gravity, near enough for this check
    # (the drag's lift makes the thrust less than hover in cruise, the turns more: 0.92-1.06)
    assert np.ptp(thrust_ratio[fly]) > 0.1
    # THEN body x/y read -k (T / T_hover) v_air (measured: within 0.007 m/s^2) ...
    expected = -sc.drag_k_per_s * thrust_ratio[fly, None] * v_air_b[fly, :2]
    assert np.abs(f[fly, :2] - expected).max() < 0.02
    # AND not the constant-coefficient drag (0.32 m/s^2 off)
    assert np.abs(f[fly, :2] + sc.drag_k_per_s * v_air_b[fly, :2]).max() > 0.15


@pytest.mark.parametrize("name", ["copter_drag", "handheld"])
def test_new_dynamics_imu_reintegrates_to_truth(name: str) -> None:
    """The IMU truth of the drag and hand-held models is consistent rigid-body motion (independent
    strapdown over the ideal IMU)."""
    from test_sitl import _strapdown

    run = simulate(name, seed=4, imu_rate_hz=100.0, duration_s=70.0, ideal=True)
    qs, vs = _strapdown(run, len(run.truth.t_s))
    err = np.degrees(
        np.linalg.norm(rot.quat_to_rotvec(rot.quat_mul(rot.quat_conj(run.truth.quat_wxyz), qs)), axis=1)
    )
    assert err.max() < 0.02
    assert np.abs(vs - run.truth.vel_ned_m_s).max() < 0.02


def test_throttle_and_current_follow_thrust() -> None:
    run = simulate("copter_drag", seed=1, imu_rate_hz=100.0, ideal=True)
    tr = run.truth
    hover = _windows(run, "hover", margin=1.0)
    assert tr.throttle[hover].mean() == pytest.approx(0.4, abs=0.02)  # hover throttle at hover thrust
    assert tr.current_a[hover].mean() == pytest.approx(18.6, abs=1.0)
    climb = _windows(run, "climb", margin=0.5)
    assert tr.current_a[climb].max() > tr.current_a[hover].mean() + 1.0
    # SYS_STATUS carries it in cA; GPS sensor bit set.
    by = _parse(encode_bytes(run))
    ss = by["SYS_STATUS"]
    assert len(ss) == pytest.approx(run.duration_s * 2, abs=1)
    cur = np.array([m.current_battery for m in ss]) / 100.0
    assert run.power_current_a is not None
    assert np.abs(cur - run.power_current_a).max() <= 0.006
    assert all(m.onboard_control_sensors_present & mavlink2.MAV_SYS_STATUS_SENSOR_GPS for m in ss)
    assert 14.0 < ss[len(ss) // 2].voltage_battery / 1000.0 < 16.2


# ---------------------------------------------------------------- 8. GNSS streams
def test_gnss_messages_as_an_autopilot_sends_them() -> None:
    run = simulate("copter_drag", seed=1, duration_s=60.0)
    g = run.gnss
    assert g is not None and run.global_position is not None
    by = _parse(encode_bytes(run))
    hb = by["HEARTBEAT"][0]
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
    gps = by["GPS_RAW_INT"]
    assert len(gps) == 300  # 5 Hz
    assert {m.fix_type for m in gps} == {3} and {m.satellites_visible for m in gps} == {14}
    assert gps[0].h_acc == 800 and gps[0].v_acc == 1400 and gps[0].vel_acc == 150 and gps[0].eph == 80
    t = np.array([m.time_usec for m in gps]) * 1e-6
    assert np.allclose(np.diff(t), 0.2, atol=1e-6)
    # Position: truth 0.1 s earlier plus a metre-class error; speed and course from the velocity.
    lat = np.radians(np.array([m.lat for m in gps]) * 1e-7)
    k = np.searchsorted(run.truth.t_s, t - 0.1 - 1e-9)
    dn = (lat - run.truth.lat_rad[k]) * 6.36e6
    assert 0.05 < np.std(dn) < 2.0 and np.abs(dn).max() < 5.0
    vel = np.array([m.vel for m in gps]) / 100.0
    gs = np.hypot(run.truth.vel_ned_m_s[k, 0], run.truth.vel_ned_m_s[k, 1])
    assert np.abs(vel - gs).max() < 0.4 and gs.max() > 6.0
    moving = gs > 3.0
    cog = np.radians(np.array([m.cog for m in gps]) / 100.0)
    course = np.arctan2(run.truth.vel_ned_m_s[k, 1], run.truth.vel_ned_m_s[k, 0])
    d = np.angle(np.exp(1j * (cog - course)))
    assert np.degrees(np.abs(d[moving])).max() < 3.0
    gp = by["GLOBAL_POSITION_INT"]
    assert len(gp) == 600  # 10 Hz
    vz = np.array([m.vz for m in gp]) / 100.0
    i = np.searchsorted(run.truth.t_s, np.array([m.time_boot_ms for m in gp]) * 1e-3 - 1e-9)
    assert np.abs(vz - run.truth.vel_ned_m_s[i, 2]).max() < 0.02
    rel = np.array([m.relative_alt for m in gp]) / 1000.0
    assert np.abs(rel - (run.truth.alt_m[i] - run.site.altitude_m)).max() < 3.0 and rel.max() > 15.0
    assert "GPS_RAW_INT" not in _parse(encode_bytes(simulate("copter_drag_nognss", seed=1, duration_s=20.0)))


def test_gnss_outage_reports_no_fix(tmp_path: Path) -> None:
    base = (Path(__file__).resolve().parents[2] / "sitl" / "scenarios" / "copter_drag.toml").read_text()
    body = base.replace("[gnss]\nrate_hz = 5.0", "[gnss]\nrate_hz = 5.0\noutages = [[30.0, 40.0]]")
    assert body != base
    p = tmp_path / "outage.toml"
    p.write_text(body, encoding="utf-8")
    run = simulate(p, seed=1, duration_s=50.0)
    g = run.gnss
    assert g is not None
    out = (g.t_s >= 30.0) & (g.t_s < 40.0)
    assert np.all(g.fix_type[out] == 1) and np.all(g.fix_type[~out] == 3)
    assert np.all(g.lat_rad[out] == g.lat_rad[np.flatnonzero(out)[0] - 1])  # held last value
    assert np.all(g.h_acc_m[out] > 50.0)


# ---------------------------------------------------------------- 2. fixed-wing minute turns
def test_fixedwing_minute_long_coordinated_turns_with_airspeed() -> None:
    run = simulate("fw_turns", seed=1, imu_rate_hz=100.0)
    tr = run.truth
    turns = run.windows_labelled("long_turn")
    assert len(turns) == 2
    for (a, b), bank in zip(turns, (38.0, -35.0), strict=True):
        sel = (tr.t_s > a + 2.5) & (tr.t_s < b - 2.5)
        assert (b - a) - 5.0 >= 59.0  # a full minute at constant bank
        assert np.degrees(tr.euler_rad[sel, 0]) == pytest.approx(bank, abs=0.3)
        assert np.abs(tr.accel_m_s2[sel, 1]).max() < 1e-3  # no lateral specific force: sideslip 0
        # |f| = g / cos(bank) in a level coordinated turn
        fz = np.linalg.norm(tr.accel_m_s2[sel], axis=1)
        assert fz.mean() == pytest.approx(9.796 / math.cos(math.radians(bank)), rel=0.01)
        assert tr.airspeed_m_s[sel] == pytest.approx(22.0, abs=1e-6)
    air = run.airspeed
    assert air is not None
    # Equivalent airspeed: EAS = TAS sqrt(rho / rho0); ISA density 1.1528 kg/m^3 at 644 m.
    fly = (air.t_s > turns[0][0]) & (air.t_s < turns[0][1])
    assert air.eas_m_s[fly].mean() == pytest.approx(22.0 * math.sqrt(1.1528 / 1.225), abs=0.1)
    assert 0.3 < np.std(air.diff_pressure_pa[fly]) < 3.0  # the sensor noise
    by = _parse(encode_bytes(run))
    assert by["HEARTBEAT"][0].type == mavlink2.MAV_TYPE_FIXED_WING
    hud = by["VFR_HUD"]
    assert len(hud) == pytest.approx(run.duration_s * 10, abs=1)
    aspd = np.array([m.airspeed for m in hud])
    assert np.abs(aspd - air.eas_m_s).max() < 1e-4
    gs = np.array([m.groundspeed for m in hud])
    assert gs.max() == pytest.approx(22.0, abs=0.01)
    sp2 = by["SCALED_PRESSURE2"]
    assert np.abs(np.array([m.press_diff for m in sp2]) * 100.0 - air.diff_pressure_pa).max() < 1e-3
    diff1 = np.array([m.press_diff for m in by["SCALED_PRESSURE"]])
    assert diff1.max() > 2.5  # hPa: ArduPilot's SCALED_PRESSURE carries airspeed 0's pressure too


# ---------------------------------------------------------------- 3. hand-held shaking
def test_handheld_shaking_translation_without_rotation() -> None:
    run = simulate("handheld", seed=1, imu_rate_hz=100.0, ideal=True)
    tr = run.truth
    shake = _windows(run, "shaking", margin=2.0)
    assert shake.sum() * 0.01 >= 95.0  # about 100 s of it
    tilt = np.degrees(tr.euler_rad[:, :2])
    assert np.abs(tilt[shake]).max() < 5.0  # wobble + ground tilt only
    # The accelerometer sees several m/s^2 of translation on every axis (in NED: 4/4/3 m/s^2 norms).
    f_ned = rot.rotate(tr.quat_wxyz, tr.accel_m_s2)
    acc = f_ned.copy()
    acc[:, 2] += 9.796
    amp = np.abs(acc[shake]).max(axis=0)
    assert np.all(amp > 2.0) and np.all(amp < 9.0)
    dev = np.linalg.norm(tr.accel_m_s2[shake], axis=1) - 9.796
    assert np.sqrt(np.mean(dev**2)) > 1.0  # a gravity-norm test rejects most of it
    # 1-3 Hz content: the spectrum peak of the north acceleration lies in the band.
    x = acc[shake, 0] - acc[shake, 0].mean()
    fr = np.fft.rfftfreq(len(x), 0.01)
    pk = fr[np.argmax(np.abs(np.fft.rfft(x)))]
    assert 0.9 < pk < 3.1
    assert run.gnss is None
    by = _parse(encode_bytes(simulate("handheld", seed=1, duration_s=12.0)))
    assert by["HEARTBEAT"][0].type == mavlink2.MAV_TYPE_GENERIC and "GPS_RAW_INT" not in by


# ---------------------------------------------------------------- 4. compass
def test_compass_off_wmm_soft_iron_and_motor_current() -> None:
    run = simulate("compass_off", seed=1, imu_rate_hz=100.0)
    site = run.site
    true = site.mag_field_true_ned_gauss
    assert true is not None
    assert np.linalg.norm(true) / site.field_strength_gauss == pytest.approx(0.87, abs=1e-9)
    inc = math.degrees(math.atan2(abs(true[2]), math.hypot(true[0], true[1])))
    assert inc == pytest.approx(abs(site.inclination_deg) - 6.0, abs=1e-9)
    assert math.degrees(math.atan2(true[1], true[0])) == pytest.approx(site.declination_deg, abs=1e-9)
    soft = run.sensor_config.mag_errors.soft_iron
    assert soft[0, 0] == 1.06 and soft[1, 1] == 0.95 and soft[0, 1] == 0.03
    # Residual after removing soft and hard iron: the motor field, current x (2, -1.5, 3) mG/A.
    m = run.mag
    resid = m.field_gauss - (m.field_true_gauss @ soft.T + run.sensor_config.mag_errors.hard_iron_gauss)
    cur = np.interp(m.t_s, run.truth.t_s, run.truth.current_a)
    pred = cur[:, None] * np.array([2.0, -1.5, 3.0]) * 1e-3
    assert np.abs(resid - pred).max() < 0.012  # noise 2.5 mG RMS + LSB
    assert np.linalg.norm(pred, axis=1).max() > 0.06  # tens of mG at hover and climb currents
    assert np.all(cur[m.t_s < 19.0] < 1.0)  # disarmed: avionics only
    # The field norm the compass reports sits far below the WMM while flying.
    fly = m.t_s > 40.0
    ratio = np.linalg.norm(m.field_gauss[fly], axis=1) / site.field_strength_gauss
    assert np.abs(np.median(ratio) - 1.0) > 0.08
    by = _parse(encode_bytes(simulate("compass_off", seed=1, duration_s=40.0)))
    assert max(s.current_battery for s in by["SYS_STATUS"]) > 1500  # cA


# ---------------------------------------------------------------- 5. gyro drift
def test_motor_bias_shifts_the_imu_with_the_throttle(tmp_path: Path) -> None:
    """The IMU's motor-on bias shift (sitl.sensors.imu, motor_*_bias_*) is throttle / hover throttle
    times its hover value: none on the ground before arming, the full shift in hover."""
    run = simulate("motor_bias", seed=1, imu_rate_hz=50.0)
    base = (Path(__file__).resolve().parents[2] / "sitl" / "scenarios" / "motor_bias.toml").read_text()
    cut = base[: base.index("[sensors.imu]")] + base[base.index("[site]") :]
    p = tmp_path / "no_shift.toml"
    p.write_text(cut, encoding="utf-8")
    ref = simulate(p, seed=1, imu_rate_hz=50.0)  # same name inside: the same noise streams
    tr = run.truth
    rel = tr.throttle / 0.4
    accel_shift, gyro_shift = [0.0, -0.015 * 9.80665, 0.0], [math.radians(0.6), 0.0, 0.0]
    shift_a = tr.accel_bias_m_s2 - ref.truth.accel_bias_m_s2
    shift_g = tr.gyro_bias_rad_s - ref.truth.gyro_bias_rad_s
    np.testing.assert_allclose(shift_a, rel[:, None] * accel_shift, atol=1e-12)
    np.testing.assert_allclose(shift_g, rel[:, None] * gyro_shift, atol=1e-12)
    assert np.all(rel[tr.t_s < 14.9] == 0.0) and rel[_windows(run, "steady_cruise", margin=1.0)].min() > 0.9
    assert "imu_motor_bias" in run.new_models and "imu_motor_bias" not in ref.new_models
    ideal = simulate("motor_bias", seed=1, imu_rate_hz=50.0, duration_s=30.0, ideal=True)
    assert np.array_equal(ideal.imu.accel_m_s2, ideal.truth.accel_m_s2)  # a sensor error: off when ideal


def test_imu_lever_arm_adds_tangential_and_centripetal_force(tmp_path: Path) -> None:
    """An IMU at r from the centre of rotation senses dw/dt x r + w x (w x r) (sitl.sensors.imu):
    for a pitch rate q(t) and r = (rx, 0, rz) that is (q' rz - q^2 rx, 0, -q' rx - q^2 rz)."""
    from sitl.sensors.imu import lever_arm_specific_force

    rate_hz, rx, rz = 1000.0, 0.05, -0.05
    t = np.arange(0.0, 2.0, 1.0 / rate_hz)
    q, q_dot = 2.7 * np.sin(2.0 * math.pi * t), 2.7 * 2.0 * math.pi * np.cos(2.0 * math.pi * t)
    w = np.column_stack([np.zeros_like(t), q, np.zeros_like(t)])
    f = lever_arm_specific_force(w, rate_hz, (rx, 0.0, rz))
    expected = np.column_stack([q_dot * rz - q**2 * rx, np.zeros_like(t), -q_dot * rx - q**2 * rz])
    np.testing.assert_allclose(f[1:-1], expected[1:-1], atol=1e-3)
    # the centripetal part does not average out: log171's swings leave a mean of -q^2 rx on x
    assert f[:, 0].mean() == pytest.approx(-0.5 * 2.7**2 * rx, rel=0.01)
    # in the wobble scenario the IMU reads it during the bursts and nothing in the stationary start
    run = simulate("copter_wobble", seed=1, duration_s=60.0)
    base = (Path(__file__).resolve().parents[2] / "sitl" / "scenarios" / "copter_wobble.toml").read_text()
    p = tmp_path / "centred.toml"
    p.write_text(base.replace("lever_arm_m = [0.05, 0.0, -0.05]", "lever_arm_m = [0, 0, 0]"), "utf-8")
    ref = simulate(p, seed=1, duration_s=60.0)  # same name inside: the same noise streams
    diff = run.imu.accel_m_s2 - ref.imu.accel_m_s2
    t_imu = np.arange(len(diff)) / run.imu_rate_hz
    burst = np.zeros(len(t_imu), dtype=bool)
    for a, b in run.windows_labelled("wobble"):
        burst |= (t_imu > a + 1.0) & (t_imu < b - 1.0)
    assert burst.sum() > 100 and np.sqrt(np.mean(diff[burst] ** 2)) > 0.1
    assert np.abs(diff[t_imu < 10.0]).max() < 1e-9
    assert "imu_lever_arm" in run.new_models and "imu_lever_arm" not in ref.new_models


def test_gyro_drift_ramp_matches_ardupilot_semantics(tmp_path: Path) -> None:
    run = simulate("gyro_drift", seed=1, imu_rate_hz=50.0)
    tr = run.truth
    d = np.degrees(tr.gyro_drift_rad_s)
    assert np.array_equal(d[:, 0], d[:, 1]) and np.array_equal(d[:, 0], d[:, 2])  # common mode
    for t_s, want in ((60.0, 0.05), (150.0, 0.125), (300.0, 0.25), (420.0, 0.15), (480.0, 0.10)):
        k = int(np.argmin(np.abs(tr.t_s - t_s)))
        assert d[k, 0] == pytest.approx(want, abs=1e-3), t_s
    # The same scenario without the drift table (same name, so the same noise streams): the gyro
    # outputs differ by the drift alone, up to one LSB of quantisation.
    base = (Path(__file__).resolve().parents[2] / "sitl" / "scenarios" / "gyro_drift.toml").read_text()
    cut = base[: base.index("[gyro_drift]")] + base[base.index("[site]") :]
    p = tmp_path / "nodrift.toml"
    p.write_text(cut, encoding="utf-8")
    ref = simulate(p, seed=1, imu_rate_hz=50.0)
    lsb = math.radians(2000.0) / 32768.0
    assert np.abs(run.imu.gyro_rad_s - ref.imu.gyro_rad_s - tr.gyro_drift_rad_s).max() <= lsb * 1.01
    landed = _windows(run, "landed", margin=1.0)
    err = run.imu.gyro_rad_s[landed] - tr.gyro_rad_s[landed]
    bias = tr.gyro_bias_rad_s[landed]
    assert np.degrees(np.abs(err.mean(axis=0) - bias.mean(axis=0))).max() < 0.02
    assert np.degrees(tr.gyro_bias_rad_s[landed] - tr.gyro_drift_rad_s[landed]).std() < 0.1
    ideal = simulate("gyro_drift", seed=1, imu_rate_hz=50.0, duration_s=30.0, ideal=True)
    assert np.array_equal(ideal.imu.gyro_rad_s, ideal.truth.gyro_rad_s)  # a sensor error: off when ideal


# ---------------------------------------------------------------- 6. held values
def test_held_baro_and_mag_values(tmp_path: Path) -> None:
    run = simulate("held_baro", seed=1)
    assert (run.baro_rate_hz, run.mag_rate_hz) == (50.0, 10.0)
    b = run.baro
    assert b.fresh is not None and b.sample_t_s is not None
    assert b.fresh.mean() == pytest.approx(0.2, abs=0.01)
    # Each reading repeats for 5 output samples; the sample time says when it was made.
    runs = np.diff(np.flatnonzero(np.concatenate([b.fresh, [True]])))
    assert set(runs[:-1].tolist()) == {5} and 1 <= runs[-1] <= 5  # the last one cut by the end
    assert np.all(b.t_s - b.sample_t_s < 0.1 - 1e-9) and np.all(b.t_s >= b.sample_t_s - 1e-9)
    fresh_p = b.pressure_pa[b.fresh]
    assert np.all(b.pressure_pa == np.repeat(fresh_p, 5)[: len(b.pressure_pa)])
    # Some genuine readings repeat the previous one (1 Pa LSB, 2.5 Pa noise): not only held copies.
    assert np.mean(np.diff(fresh_p) == 0) > 0.05
    by = _parse(encode_bytes(run))
    sp = by["SCALED_PRESSURE"]
    assert len(sp) == len(b.t_s) and abs(len(sp) - 50 * run.duration_s) <= 5
    raw = by["RAW_IMU"]
    mx = np.array([(m.xmag, m.ymag, m.zmag) for m in raw])
    change = np.any(np.diff(mx, axis=0) != 0, axis=1)
    assert change.mean() < 0.05 + 1e-9  # at most one change per 20 RAW_IMU (10 Hz in 200 Hz)
    t_raw = np.array([m.time_usec for m in raw[1:]])
    still = (t_raw > 0.2e6) & (t_raw < 59e6)  # after the first mag sample (zeros before it)
    assert not np.any(change[still])  # a still, noiseless compass repeats one reading for a minute
    write_truth_csv(run, tmp_path / "t.csv")
    header = (tmp_path / "t.csv").read_text().splitlines()[0].split(",")
    assert header == list(TRUTH_COLUMNS + TRUTH_EXTRA_COLUMNS)


def test_baro_reads_the_height_of_delay_s_before_its_timestamp() -> None:
    from sitl.atmosphere import altitude_from_pressure

    for baro in ({"delay_s": 0.1, "true_rate_hz": 0.0}, {"delay_s": 0.1, "true_rate_hz": 10.0}):
        run = simulate("held_baro", seed=1, ideal=True, overrides={"baro": baro})
        b, tr = run.baro, run.truth
        assert (b.fresh is not None and not b.fresh.all()) == (baro["true_rate_hz"] > 0)  # both branches
        made = b.sample_t_s if b.sample_t_s is not None else b.t_s
        sensed = altitude_from_pressure(b.pressure_pa)
        climbing = np.abs(np.interp(made, tr.t_s, -tr.vel_ned_m_s[:, 2])) > 0.5
        assert climbing.sum() > 100
        late = sensed - np.interp(made - 0.1, tr.t_s, tr.alt_m)
        now = sensed - np.interp(made, tr.t_s, tr.alt_m)
        assert np.abs(late[climbing]).max() < 0.01  # the height 0.1 s before the reading was made
        assert np.abs(now[climbing]).min() > 0.04  # not the height at its timestamp (>= 0.5 m/s * 0.1 s)
        truth_h = altitude_from_pressure(b.pressure_true_pa)  # the truth column: height at the timestamp
        assert np.abs(truth_h - np.interp(b.t_s, tr.t_s, tr.alt_m)).max() < 0.005


def test_compass_reads_the_field_of_the_attitude_delay_s_before_its_timestamp() -> None:
    # ArduPilot SITL's RAW_IMU compass lags SIM_STATE by 50 ms; ours does too, by default.
    assert simulate("static", seed=1, duration_s=1.0).sensor_config.mag.delay_s == pytest.approx(0.05)
    run = simulate("maneuver", seed=1, overrides={"mag": {"delay_s": 0.1}})
    m, tr = run.mag, run.truth
    field_ned = run.site.mag_field_ned_gauss
    if run.site.mag_field_true_ned_gauss is not None:
        field_ned = run.site.mag_field_true_ned_gauss
    k = np.clip(np.searchsorted(tr.t_s, m.t_s), 1, len(tr.t_s) - 1)
    turning = np.abs(tr.gyro_rad_s[k, 2]) > math.radians(10.0)
    assert turning.sum() > 20

    def angle_to_field_at(lag_s: float) -> np.ndarray:
        j = np.clip(np.searchsorted(tr.t_s, m.t_s - lag_s), 0, len(tr.t_s) - 1)
        pred = np.array([rot.rotate(rot.quat_conj(q), field_ned) for q in tr.quat_wxyz[j]])
        cos = np.sum(pred * m.field_true_gauss, axis=1) / (
            np.linalg.norm(pred, axis=1) * np.linalg.norm(m.field_true_gauss, axis=1)
        )
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))[turning]

    late, now = angle_to_field_at(0.1), angle_to_field_at(0.0)
    assert np.median(late) < 0.1  # the field of 0.1 s before (to the truth grid's 5 ms)
    assert np.median(now) > 0.5  # not the field at the stamp: >= 10 deg/s for 0.1 s


# ---------------------------------------------------------------- 7. motor vibration
def test_motor_vibration_behind_the_20hz_filter_aliases() -> None:
    run = simulate("vibe_motor", seed=1)
    t = run.imu.t_s
    err = run.imu.accel_m_s2 - run.truth.accel_m_s2
    pre = t < 14.0
    hover = _windows(run, "random_motion", margin=1.0)
    assert np.std(err[hover, 2]) > 5 * np.std(err[pre, 2])
    assert 0.2 < np.std(err[hover, 2]) < 3.0  # what survives 20 Hz of a 2nd-order low-pass
    # The motor lines (~105-118 Hz at hover) alias to ~82-95 Hz at 200 Hz point sampling.
    x = err[hover, 2] - err[hover, 2].mean()
    fr = np.fft.rfftfreq(len(x), 1.0 / 200.0)
    pw = np.abs(np.fft.rfft(x)) ** 2
    band = (fr > 75.0) & (fr < 99.0)
    assert pw[band].sum() > 5 * pw[(fr > 40.0) & (fr < 64.0)].sum()
    # Frequency follows throttle: armed at idle on the ground after landing (throttle 0.08, a fifth
    # of hover) the lines sit at sqrt(0.2) x 105-118 Hz = 47-53 Hz.
    idle = t > 110.0
    assert np.all(np.abs(run.truth.throttle[idle] - 0.08) < 1e-9)
    y = err[idle, 2] - err[idle, 2].mean()
    fr2 = np.fft.rfftfreq(len(y), 1.0 / 200.0)
    pw2 = np.abs(np.fft.rfft(y)) ** 2
    assert pw2[(fr2 > 40.0) & (fr2 < 60.0)].sum() > 5 * pw2[(fr2 > 75.0) & (fr2 < 99.0)].sum()
    # ideal switches the filter and the vibration off.
    nv = simulate("vibe_motor", seed=1, ideal=True, duration_s=40.0)
    assert np.abs(nv.imu.accel_m_s2 - nv.truth.accel_m_s2).max() < 1e-12


# ---------------------------------------------------------------- parser of the new keys
def test_new_keys_are_validated(tmp_path: Path) -> None:
    site = (
        "\n[site]\nlatitude_deg = -35.36\nlongitude_deg = 149.16\naltitude_m = 584.0\n"
        "mag_field_ned_gauss = [0.23, 0.05, -0.53]\n"
    )
    cases = {
        "w1": ('segments = [{ type = "hold", duration_s = 12 }]\n[wind]\nspeed = 3\n', "unknown key"),
        "w2": (
            ('vehicle = "fixedwing"\nsegments = [{ type = "hold", duration_s = 12 }]\n[wind]\n'
            "mean_ned_m_s = [1.0, 0.0, 0.0]\n"),
            "wind is modelled",
        ),
        "w3": (
            'vehicle = "handheld"\ndrag_k_per_s = 0.3\nsegments = [{ type = "hold", duration_s = 12 }]\n',
            "drag_k_per_s",
        ),
        "w4": ('segments = [{ type = "hold", duration_s = 12 }]\n[rates]\ngps_hz = 5\n', "unknown key"),
        "w5": (
            ('segments = [{ type = "hold", duration_s = 12 }]\n[wind]\nmean_ned_m_s = [1.0, 0.0, 0.0]\n'
            "profile_height_m = 10.0\nprofile_roughness_m = 20.0\n"),
            "profile_roughness_m",
        ),
    }
    for name, (body, match) in cases.items():
        p = tmp_path / f"{name}.toml"
        p.write_text(body + site, encoding="utf-8")
        with pytest.raises(ScenarioError, match=match):
            load_scenario(p)


# ---------------------------------------------------------------- CLI, tlog and mavutil
def test_cli_tlog_of_a_new_scenario_reads_back_with_mavutil(tmp_path: Path) -> None:
    import os

    from sitl.cli import main

    tlog = tmp_path / "fw.tlog"
    assert (
        main(["--scenario", "fw_turns", "--duration", "20", "--tlog", str(tlog), "--speed", "0", "--quiet"])
        == 0
    )
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil  # type: ignore[import-untyped, unused-ignore]

    conn = mavutil.mavlink_connection(str(tlog))
    counts: dict[str, int] = {}
    while (msg := conn.recv_match()) is not None:
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    conn.close()
    assert counts == {
        "HEARTBEAT": 21, "RAW_IMU": 4000, "SCALED_PRESSURE": 500, "GPS_RAW_INT": 100,
        "GLOBAL_POSITION_INT": 200, "VFR_HUD": 200, "SCALED_PRESSURE2": 200,
    }  # fmt: skip
    header = (tmp_path / "fw.truth.csv").read_text().splitlines()[0].split(",")
    assert header[-9:] == list(TRUTH_EXTRA_COLUMNS)
    # The scenario's [rates] set the CLI defaults; explicit options still win.
    tl2 = tmp_path / "hb.tlog"
    assert (
        main(["--scenario", "held_baro", "--duration", "5", "--tlog", str(tl2), "--speed", "0", "--quiet"])
        == 0
    )
    assert main(["--scenario", "held_baro", "--duration", "5", "--baro-rate", "25", "--tlog",
                 str(tmp_path / "hb25.tlog"), "--speed", "0", "--quiet"]) == 0  # fmt: skip
    n50 = sum(1 for m in _parse_tlog(tl2) if m.get_type() == "SCALED_PRESSURE")
    n25 = sum(1 for m in _parse_tlog(tmp_path / "hb25.tlog") if m.get_type() == "SCALED_PRESSURE")
    assert (n50, n25) == (246, 123)  # from the first 10 Hz reading at 0.1 s on


def _parse_tlog(path: Path) -> list[mavlink2.MAVLink_message]:
    data = path.read_bytes()
    parser = mavlink2.MAVLink(None)
    out: list[mavlink2.MAVLink_message] = []
    i = 0
    while i < len(data):
        n = data[i + 9] + 12 + (13 if data[i + 10] & 1 else 0)  # 8-byte stamp, then v2 header + payload
        out += parser.parse_buffer(data[i + 8 : i + 8 + n]) or []
        i += 8 + n
    return out


# ---------------------------------------------------------------- wind height profile (copter_shear)
def test_wind_grows_as_the_square_root_of_height_below_the_profile_height() -> None:
    from sitl.scenario import WindConfig
    from sitl.sensors.environment import Wind

    mean = (-3.5, 6.06, 0.0)
    wind = Wind(WindConfig(mean_ned_m_s=mean, profile_height_m=60.0), np.random.default_rng(1))
    h = np.array([0.0, 15.0, 30.0, 60.0, 120.0])
    w = wind(np.zeros(5), h)
    np.testing.assert_allclose(w, np.outer([0.0, 0.5, math.sqrt(0.5), 1.0, 1.0], mean), atol=1e-12)
    # without a profile (the default) the height does not matter
    flat = Wind(WindConfig(mean_ned_m_s=mean), np.random.default_rng(1))
    np.testing.assert_allclose(flat(np.zeros(5), h), np.tile(mean, (5, 1)), atol=1e-12)


def test_a_roughness_length_makes_the_profile_the_logarithmic_law() -> None:
    from sitl.scenario import WindConfig
    from sitl.sensors.environment import Wind

    mean = (-3.5, 6.06, 0.0)
    cfg = WindConfig(mean_ned_m_s=mean, profile_height_m=60.0, profile_roughness_m=0.1)
    wind = Wind(cfg, np.random.default_rng(1))
    h = np.array([0.05, 1.0, 10.0, 60.0, 120.0])
    expected = [0.0, math.log(10.0) / math.log(600.0), math.log(100.0) / math.log(600.0), 1.0, 1.0]
    np.testing.assert_allclose(wind(np.zeros(5), h), np.outer(expected, mean), atol=1e-12)
    # AND its shear grows toward the ground as 1 / h: dw/dh at 2 m is 10 times that at 20 m, against
    # sqrt(10) for the sqrt profile
    sq = Wind(WindConfig(mean_ned_m_s=mean, profile_height_m=60.0), np.random.default_rng(1))

    def slope(w: Wind, at: float) -> float:
        return float(np.diff(w.profile(np.array([at - 0.01, at + 0.01])))[0] / 0.02)
    assert slope(wind, 2.0) / slope(wind, 20.0) == pytest.approx(10.0, rel=1e-3)
    assert slope(sq, 2.0) / slope(sq, 20.0) == pytest.approx(math.sqrt(10.0), rel=1e-3)


def test_copter_shear_flies_through_the_profile() -> None:
    run = simulate("copter_shear", seed=1)
    hagl = run.truth.alt_m - run.truth.alt_m[0]
    speed = np.linalg.norm(run.truth.wind_ned_m_s[:, :2], axis=1)
    near_ground, at_50 = hagl < 0.5, hagl > 49.0
    assert near_ground.any() and at_50.any()
    # 7 m/s at 60 m: about 6.4 m/s at 50 m, nothing on the ground (turbulence 0.5 m/s per axis)
    assert abs(speed[at_50].mean() - 7.0 * math.sqrt(50.0 / 60.0)) < 1.0
    assert speed[near_ground].max() < 0.7
