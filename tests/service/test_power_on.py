"""Power-on (issue #5): the calibration applied at run time, uncalibrated / refused calibration shown on
every output, the power-on self-test, and site parameters (site, declination) from the autopilot's GPS.

End to end where a user would see it: the SITL feeder -> ``mav-ahrs run`` (UDP, MQTT, fault log) -> a
ground-station socket; in-process (``Service.push_sample`` / ``feed_bytes``) where the check is numeric.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import (
    HOST,
    MAV_AHRS,
    Gcs,
    MqttCollector,
    free_udp_port,
    site_overrides,
    start_feeder,
    stop_process,
)
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.calibration import AccelCalibration, CalibrationRecord, MagCalibration
from mav_ahrs.calibration.store import save_calibration
from mav_ahrs.config import SelftestConfig, load_config
from mav_ahrs.core.aid_sources.mag_heading import tilt_compensated_heading
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.wmm import decimal_year, geomagnetic_field
from mav_ahrs.health.bit import BitLimits
from mav_ahrs.health.faultlog import FaultLog
from mav_ahrs.health.selftest import SelfTest
from mav_ahrs.io.mavlink.encode import (
    SENSOR_3D_ACCEL,
    SENSOR_3D_GYRO,
    SENSOR_3D_MAG,
    SENSOR_ABSOLUTE_PRESSURE,
)
from mav_ahrs.io.mavlink.health_bits import uncalibrated_bits
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample
from mav_ahrs.service import Service
from sitl import simulate

IMU_BITS = SENSOR_3D_GYRO | SENSOR_3D_ACCEL
G = 9.80665


# --------------------------------------------------------------------------------------------------
# helpers


def _record(**kw: Any) -> CalibrationRecord:
    return CalibrationRecord(sensor_id="imu-0001", date="2026-12-13", **kw)


def _full_record() -> CalibrationRecord:
    return _record(
        mag=MagCalibration(np.zeros(3), np.eye(3)),
        accel=AccelCalibration(np.zeros(3), np.eye(3)),
        gyro_bias_rad_s=(0.0, 0.0, 0.0),
    )


def _corrupt(path: Path) -> None:
    """Change one stored value without fixing the checksum (as a hand edit would)."""
    doc = json.loads(path.read_text())
    doc["content"]["date"] = "2026-12-14"
    path.write_text(json.dumps(doc))


def _run_e2e(
    start_service: Callable[..., Any],
    tmp_path: Path,
    *args: str,
    feeder_extra: tuple[str, ...] = (),
    duration_s: float = 12.0,
    mqtt: MqttCollector | None = None,
    wait_selftest: bool = False,
) -> tuple[Any, Gcs, Path]:
    """SITL feeder (``maneuver``: 15 s still on the ground) -> ``mav-ahrs run`` -> GCS socket."""
    run = simulate("maneuver", seed=3, duration_s=5.0)
    p_in, p_gcs = free_udp_port(), free_udp_port()
    gcs = Gcs(p_gcs)
    db = tmp_path / "faults.sqlite"
    mqtt_args = ["--mqtt", f"mqtt://{HOST}:{mqtt.port}/{mqtt.prefix}"] if mqtt is not None else []
    svc = start_service(
        "--input",
        f"udpin:{HOST}:{p_in}",
        "--out",
        f"udpout:{HOST}:{p_gcs}",
        "--set",
        f"faults.db={json.dumps(str(db))}",
        "--set",
        "selftest.window_s=1.5",
        "--set",
        f"params_file={json.dumps(str(tmp_path / 'params.json'))}",
        *site_overrides(run),
        *mqtt_args,
        *args,
    )
    svc.wait_up()  # its port is bound (no fixed sleep: a loaded machine may take longer)
    feeder = start_feeder(p_in, duration_s=duration_s, speed=4.0, extra=feeder_extra)
    try:
        end = time.monotonic() + duration_s / 4.0 + 120.0  # the feeder ends first; a loaded machine is slow
        while feeder.poll() is None and time.monotonic() < end:
            gcs.pump(0.1)
        gcs.pump(0.6)
        if wait_selftest:  # the verdict comes window_s after the first sample, on the wall clock

            def verdict(m: Any) -> bool:
                done = ("AHRS: selftest pass", "AHRS: selftest FAIL:")
                return m.get_type() == "STATUSTEXT" and m.text.startswith(done)

            seen = any(verdict(m) for m in gcs.received)
            assert seen or gcs.pump(60.0, until=verdict), "no self-test verdict"
            gcs.pump(0.6)
            if mqtt is not None:  # MQTT health is 1 Hz: wait for the first one after the verdict
                end = time.monotonic() + 30.0
                while time.monotonic() < end and not (
                    mqtt.health() and mqtt.health()[-1].get("selftest", {}).get("state") != "pending"
                ):
                    gcs.pump(0.2)
    finally:
        stop_process(feeder)
        gcs.close()
    assert svc.stop() == 0, svc.log_text()[-3000:]
    return svc, gcs, db


# The self-test window opens at the first sample or window_s after start: on a loaded machine the feeder
# process (numpy, the simulation) can take seconds to send its first packet, so these take a long window
# and wait for the verdict rather than racing a 1.5 s one.
SELFTEST_LONG = ("--set", "selftest.window_s=8")


def _texts(gcs: Gcs) -> list[str]:
    return [m.text for m in gcs.of("STATUSTEXT")]


def _rows(db: Path, name: str | None = None) -> list[dict[str, Any]]:
    with FaultLog(db, readonly=True) as flog:
        return flog.query(name=name)


# --------------------------------------------------------------------------------------------------
# 1. the calibration is applied to live samples (raw for the BIT, corrected for the estimator)


def _service(tmp_path: Path, *extra: str) -> Service:
    return Service(
        load_config(None, ["system_id=1", f"params_file={json.dumps(str(tmp_path / 'params.json'))}", *extra])
    )


def _still(service: Service, gyro: tuple[float, float, float], accel: tuple[float, float, float]) -> None:
    mag = (0.2, 0.0, 0.45)
    for i in range(800):
        t = i * 0.005
        service.push_sample(ImuSample(t, gyro, accel, 30.0))
        if i % 4 == 0:
            service.push_sample(MagSample(t, mag))
        if i % 8 == 0:
            service.push_sample(BaroSample(t, 95000.0 + (i % 16), 25.0))


def test_calibration_is_applied_to_gyro_accel_and_mag(tmp_path: Path) -> None:
    # GIVEN a sensor with a 0.5 m/s^2 accel bias on x, a 0.01 rad/s gyro bias on x, and a compass hard
    # iron of 0.1 G on y; and a calibration file that knows all three
    gyro, accel = (0.01, 0.0, 0.0), (0.5, 0.0, -G)
    cal = tmp_path / "cal.json"
    save_calibration(
        cal,
        _record(
            accel=AccelCalibration(np.array([0.5, 0.0, 0.0]), np.eye(3)),
            gyro_bias_rad_s=(0.01, 0.0, 0.0),
            mag=MagCalibration(np.array([0.0, 0.1, 0.0]), np.eye(3)),
        ),
    )
    raw = _service(tmp_path)
    calibrated = _service(tmp_path, f"calibration_file={json.dumps(str(cal))}")
    # WHEN both see the same raw samples, still and level, nose north (mag of the calibrated frame +
    # the hard iron)
    for svc in (raw, calibrated):
        mag = (0.2, 0.1, 0.45)
        for i in range(800):
            t = i * 0.005
            svc.push_sample(ImuSample(t, gyro, accel, 30.0))
            if i % 4 == 0:
                svc.push_sample(MagSample(t, mag))
    # THEN the calibrated one is level, heading north, with no gyro bias left to estimate
    out_raw, out_cal = raw.estimator.output(), calibrated.estimator.output()
    roll, pitch, yaw = (math.degrees(a) for a in out_cal.euler_rad)
    assert abs(pitch) < 0.05 and abs(roll) < 0.05 and abs(yaw) < 0.1, (roll, pitch, yaw)
    assert max(map(abs, out_cal.gyro_bias_rad_s)) < 1e-4
    # AND the raw one shows each error: pitch from the accel bias, a heading error, the gyro bias
    assert math.degrees(out_raw.euler_rad[1]) == pytest.approx(math.degrees(math.asin(0.5 / G)), abs=0.2)
    assert abs(math.degrees(out_raw.euler_rad[2])) > 20.0
    assert out_raw.gyro_bias_rad_s[0] == pytest.approx(0.01, abs=1e-4)
    # AND the BIT judged the raw values (a raw sample at full scale is still saturation)
    fs = calibrated.bit.limits.gyro_full_scale_rad_s
    calibrated.push_sample(ImuSample(4.0, (fs, 0.0, 0.0), accel))
    assert calibrated.bit.faults["gyro_saturation"].count == 1


def test_mav_ahrs_run_applies_the_compass_calibration(
    tmp_path: Path, start_service: Callable[..., Any]
) -> None:
    # GIVEN a calibration file with a hard iron of 0.05 G on x (the SITL compass has none: the
    # "corrected" field is off by it, so the heading must move by a predictable angle)
    h = np.array([0.05, 0.0, 0.0])
    cal = tmp_path / "cal.json"
    save_calibration(cal, _record(mag=MagCalibration(h, np.eye(3))))
    run = simulate("maneuver", seed=3, duration_s=12.0)
    still = run.mag.t_s < 10.0  # still on the ground
    u = run.mag.field_gauss[still].mean(axis=0)
    roll, pitch, _ = run.truth.euler_rad[run.truth.t_s < 10.0].mean(axis=0)
    shift = tilt_compensated_heading(tuple(u - h), roll, pitch) - tilt_compensated_heading(
        tuple(u), roll, pitch
    )
    shift = math.remainder(shift, 2 * math.pi)
    assert abs(math.degrees(shift)) > 8.0

    def yaw_error(*args: str) -> float:
        _, gcs, _ = _run_e2e(start_service, tmp_path, *args)
        errors = []
        for m in gcs.of("ATTITUDE"):
            t = m.time_boot_ms * 1e-3
            if 4.0 < t < 11.0:
                truth = float(np.interp(t, run.truth.t_s, np.unwrap(run.truth.euler_rad[:, 2])))
                errors.append(math.remainder(m.yaw - truth, 2 * math.pi))
        assert len(errors) > 100
        return float(np.median(errors))

    # WHEN mav-ahrs run applies it to the SITL feed, and runs without it
    calibrated, uncalibrated = yaw_error("--calibration", str(cal)), yaw_error()
    # THEN the yaw moves by that angle
    assert abs(math.degrees(uncalibrated)) < 3.0
    moved = math.degrees(calibrated - uncalibrated)
    assert moved == pytest.approx(math.degrees(shift), abs=0.5), (moved, math.degrees(shift))


def test_the_fast_per_sample_correction_is_the_correctors_own() -> None:
    from mav_ahrs.calibration import Corrector, ThermalBiasModel
    from mav_ahrs.calibration.correction import SampleCorrection

    rng = np.random.default_rng(5)
    c = Corrector(
        mag=MagCalibration(rng.normal(size=3) * 0.1, np.eye(3) + 0.05 * np.diag(rng.normal(size=3))),
        accel=AccelCalibration(rng.normal(size=3) * 0.1, np.eye(3) + rng.normal(size=(3, 3)) * 0.01),
        accel_cal_temperature_c=25.0,
        gyro_thermal=ThermalBiasModel(rng.normal(size=(3, 3)) * 1e-3, 40.0, 20.0, 60.0),
        accel_thermal=ThermalBiasModel(rng.normal(size=(3, 3)) * 1e-2, 40.0, 20.0, 60.0),
    )
    fast = SampleCorrection(c)
    for temperature in (*rng.uniform(0.0, 80.0, 30), None):  # inside, outside the range, none
        tc = None if temperature is None else float(temperature)
        s = ImuSample(0.0, tuple(rng.normal(size=3)), tuple(rng.normal(size=3) * 9.0), tc)  # type: ignore[arg-type]
        g, a = fast.imu(s)
        assert np.allclose(g, c.correct_gyro(np.array(s.gyro_rad_s), tc), rtol=0, atol=1e-12)
        assert np.allclose(a, c.correct_accel(np.array(s.accel_m_s2), tc), rtol=0, atol=1e-12)
        m = MagSample(0.0, tuple(rng.normal(size=3) * 0.5))  # type: ignore[arg-type]
        assert np.allclose(fast.mag(m), c.correct_mag(np.array(m.field_gauss)), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# 2. uncalibrated and refused calibration: visible on every output


def test_refused_calibration_shows_on_every_output(
    tmp_path: Path, start_service: Callable[..., Any], broker: Any
) -> None:
    pytest.importorskip("aiomqtt")
    # GIVEN a calibration file edited after it was written (checksum no longer matches)
    cal = tmp_path / "cal.json"
    save_calibration(cal, _full_record())
    _corrupt(cal)
    mqtt = MqttCollector(broker.port, "cal")
    mqtt.start()
    assert mqtt.ready.wait(5.0)
    try:
        # WHEN the service runs with it on SITL input
        svc, gcs, db = _run_e2e(start_service, tmp_path, "--calibration", str(cal), mqtt=mqtt)
    finally:
        mqtt.stop.set()
        mqtt.join(5.0)
    # THEN a STATUSTEXT names the problem
    assert "AHRS: cal refused: checksum" in _texts(gcs), _texts(gcs)
    # AND SYS_STATUS has the gyro, accel and mag health bits clear (present and enabled), baro healthy
    sys_status = gcs.of("SYS_STATUS")
    assert sys_status
    for m in sys_status:
        assert m.onboard_control_sensors_present & (IMU_BITS | SENSOR_3D_MAG) == IMU_BITS | SENSOR_3D_MAG
        assert m.onboard_control_sensors_health & (IMU_BITS | SENSOR_3D_MAG) == 0
    assert sys_status[-1].onboard_control_sensors_health & SENSOR_ABSOLUTE_PRESSURE
    # AND MQTT health says so
    health = mqtt.health()
    assert health and all(h["calibration"]["ok"] is False for h in health)
    assert health[-1]["calibration"]["reason"] == "checksum"
    assert health[-1]["calibration"]["uncalibrated"] == ["gyro", "accel", "mag"]
    # AND it is counted, and logged in the fault log with the reason
    counters = svc.final_counters()["counters"]
    assert counters["calibration_refused"] == 1 and counters["uncalibrated"] == 1
    rows = _rows(db, "calibration_refused")
    assert len(rows) == 1 and rows[0]["event"] == "occurrence"
    assert rows[0]["detail"]["reason"] == "checksum" and rows[0]["detail"]["file"] == str(cal)
    # AND the self-test failed its calibration item
    assert [r["event"] for r in _rows(db, "selftest_calibration")] == ["set"]


def test_a_valid_calibration_keeps_the_sensors_healthy(
    tmp_path: Path, start_service: Callable[..., Any]
) -> None:
    cal = tmp_path / "cal.json"
    save_calibration(cal, _record(mag=MagCalibration(np.zeros(3), np.eye(3))))  # a compass cal only
    svc, gcs, db = _run_e2e(start_service, tmp_path, "--calibration", str(cal), "--set", "sensor_id=imu-0001")
    assert "AHRS: cal loaded, uncalibrated: gyro accel" in _texts(gcs), _texts(gcs)
    last = gcs.of("SYS_STATUS")[-1]
    assert last.onboard_control_sensors_health & SENSOR_3D_MAG
    assert last.onboard_control_sensors_health & IMU_BITS == 0
    counters = svc.final_counters()["counters"]
    assert counters["calibration_refused"] == 0 and counters["uncalibrated"] == 1
    assert not _rows(db, "calibration_refused") and not _rows(db, "selftest_calibration")


@pytest.mark.parametrize("problem", ["missing", "checksum", "sensor_id"])
def test_required_calibration_refuses_to_start_with_one_line(tmp_path: Path, problem: str) -> None:
    cal = tmp_path / "cal.json"
    if problem != "missing":
        save_calibration(cal, _full_record())
    if problem == "checksum":
        _corrupt(cal)
    sensor = "imu-0002" if problem == "sensor_id" else "imu-0001"
    args = ["run", "--calibration", str(cal), "--require-calibration", "--set", f"sensor_id={sensor}"]
    args += ["--input", f"udpin:{HOST}:0", "--set", "faults.db=none", "--set", "params_file=none"]
    done = subprocess.run([MAV_AHRS, *args], capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.startswith("mav-ahrs:")]
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert f"({problem})" in lines[0] and str(cal) in lines[0]


def test_require_calibration_without_a_file_is_a_config_error() -> None:
    done = subprocess.run([MAV_AHRS, "run", "--require-calibration"], capture_output=True, text=True)
    assert done.returncode == 2
    assert "config error: calibration_required" in done.stderr


def test_no_calibration_file_is_flagged_not_silent(tmp_path: Path) -> None:
    service = _service(tmp_path)
    st = service.calibration_state
    assert (st.ok, st.reason, uncalibrated_bits(st.uncalibrated)) == (
        False,
        "not_configured",
        IMU_BITS | SENSOR_3D_MAG,
    )
    assert service.stats.counters["uncalibrated"] == 1
    assert [e.name for e in service.take_fault_batch()] == ["uncalibrated"]


# --------------------------------------------------------------------------------------------------
# 3. the power-on self-test


def test_selftest_without_baro_input_fails_baro(
    tmp_path: Path, start_service: Callable[..., Any], broker: Any
) -> None:
    pytest.importorskip("aiomqtt")
    mqtt = MqttCollector(broker.port, "st")
    mqtt.start()
    assert mqtt.ready.wait(30.0)
    try:
        # GIVEN an autopilot that sends RAW_IMU but no SCALED_PRESSURE
        svc, gcs, db = _run_e2e(
            start_service, tmp_path, *SELFTEST_LONG, feeder_extra=("--messages", "raw_imu"), mqtt=mqtt,
            wait_selftest=True,
        )  # fmt: skip
    finally:
        mqtt.stop.set()
        mqtt.join(5.0)
    # THEN the self-test fails its baro item, and only that: fault log, STATUSTEXT, MQTT, counter
    rows = _rows(db)
    assert {r["name"] for r in rows if r["name"].startswith("selftest_")} == {"selftest_baro"}
    (baro,) = [r for r in rows if r["name"] == "selftest_baro"]
    assert baro["event"] == "set" and baro["detail"]["reason"] == "absent"
    (summary,) = [r for r in rows if r["name"] == "selftest"]
    assert summary["detail"]["state"] == "fail" and summary["detail"]["failed"] == ["baro"]
    assert summary["detail"]["items"]["imu"]["ok"] is True
    texts = _texts(gcs)
    assert "AHRS: selftest baro FAIL: absent" in texts and "AHRS: selftest FAIL: baro" in texts, texts
    final = mqtt.health()[-1]
    assert final["selftest"]["state"] == "fail" and final["selftest"]["failed"] == ["baro"]
    assert "selftest_baro" in {f["name"] for f in final["faults"]}
    assert svc.final_counters()["counters"]["selftest_failed"] == 1
    # AND mode entry is unchanged: normal mode at the end of alignment
    assert gcs.of("HEARTBEAT")[-1].custom_mode == 0


def test_selftest_passes_with_full_sitl_input(tmp_path: Path, start_service: Callable[..., Any]) -> None:
    svc, gcs, db = _run_e2e(start_service, tmp_path, *SELFTEST_LONG, wait_selftest=True)
    rows = _rows(db)
    assert not [r for r in rows if r["name"].startswith("selftest_")], rows
    (summary,) = [r for r in rows if r["name"] == "selftest"]
    assert summary["detail"]["state"] == "pass" and summary["severity"] == 6
    items = summary["detail"]["items"]
    assert items["imu"]["ok"] and items["mag"]["ok"] and items["baro"]["ok"] and items["faultlog"]["ok"]
    assert items["calibration"] == {"ok": None, "reason": "not configured"}
    assert "AHRS: selftest pass" in _texts(gcs)
    assert svc.final_counters()["counters"]["selftest_failed"] == 0


def _selftest(**kw: Any) -> tuple[SelfTest, list[float]]:
    now = [0.0]
    st = SelfTest(SelftestConfig(window_s=2.0, **kw), BitLimits(), clock=lambda: now[0])
    st.start()
    return st, now


def test_selftest_flags_a_ground_station_rate_and_out_of_range_values() -> None:
    # GIVEN RAW_IMU at 4 Hz (a GCS stream rate), mag at 50 Hz with 1 in 5 samples at 3 G, baro at 25 Hz
    st, now = _selftest()
    for k in range(200):  # 4 s of sample time, arriving over 2 s of wall clock
        now[0] = 0.5 + k * 0.01
        t = k * 0.02
        if k % 12 == 0:
            st.imu(ImuSample(t, (0.0, 0.0, 0.0), (0.0, 0.0, -G)))
        st.mag(MagSample(t, (3.0, 0.0, 0.0) if k % 5 == 0 else (0.2, 0.0, 0.4)))
        if k % 2 == 0:
            st.baro(BaroSample(t, 95000.0))
    assert st.poll((None, "-"), (True, "ok"), now=2.4) is None  # the window is not over yet
    results = st.poll((None, "-"), (True, "ok"), now=2.6)
    assert results is not None
    by = {r.name: r for r in results}
    assert by["imu"].ok is False and by["imu"].reason.startswith("rate 4.2 Hz")
    assert by["mag"].ok is False and by["mag"].reason == "40/200 out of range"
    assert by["baro"].ok is True and by["calibration"].ok is None
    assert st.state == "fail" and st.summary()["failed"] == ["imu", "mag"]
    assert st.poll((None, "-"), (True, "ok"), now=9.0) is None  # once
    assert not st.collecting


def test_selftest_without_any_input_waits_one_window_then_fails() -> None:
    st, _now = _selftest()
    assert st.poll((True, "x"), (None, "x"), now=3.9) is None
    results = st.poll((True, "x"), (None, "x"), now=4.0)
    assert results is not None
    assert [r.name for r in results if r.ok is False] == ["imu", "mag", "baro"]


def test_selftest_config_errors_name_the_key() -> None:
    from mav_ahrs.config import ConfigError

    with pytest.raises(ConfigError, match=r"^selftest\.window_s"):
        load_config(None, ["selftest.window_s=0"])
    with pytest.raises(ConfigError, match=r"^selftest\.rate_tolerance"):
        load_config(None, ["selftest.rate_tolerance=1.5"])
    with pytest.raises(ConfigError, match=r"did you mean 'selftest\.imu_rate_hz'"):
        load_config(None, ["selftest.imu_rate=50"])


# --------------------------------------------------------------------------------------------------
# 4. site parameters from the autopilot's GPS


class Autopilot:
    """Sends MAVLink as the autopilot (system 1, component 1) to a UDP port."""

    def __init__(self, port: int) -> None:
        import socket

        self.addr = (HOST, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def heartbeat(self) -> None:
        self.send(
            self.mav.heartbeat_encode(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3
            )
        )

    def position(self, lat: float, lon: float, alt_m: float) -> None:
        self.send(
            self.mav.global_position_int_encode(
                1000, int(lat * 1e7), int(lon * 1e7), int(alt_m * 1e3), 0, 0, 0, 0, 0
            )
        )

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def running_service(tmp_path: Path) -> Iterator[Callable[..., tuple[Service, Autopilot, Gcs]]]:
    """``Service.run`` in a thread on real UDP sockets; an autopilot socket and a GCS socket."""
    started: list[tuple[threading.Thread, asyncio.AbstractEventLoop, asyncio.Event, Autopilot, Gcs]] = []

    def start(*extra: str) -> tuple[Service, Autopilot, Gcs]:
        p_in, p_gcs = free_udp_port(), free_udp_port()
        gcs = Gcs(p_gcs)
        cfg = load_config(
            None,
            [
                f"input=udpin:{HOST}:{p_in}",
                f'outputs=["udpout:{HOST}:{p_gcs}"]',
                "faults.db=none",
                "params_file=none",
                *extra,
            ],
        )
        service = Service(cfg)
        loop = asyncio.new_event_loop()
        stop = asyncio.Event()
        thread = threading.Thread(target=lambda: loop.run_until_complete(service.run(stop)), daemon=True)
        thread.start()
        ap = Autopilot(p_in)
        started.append((thread, loop, stop, ap, gcs))
        # bound: its links are open (no fixed sleep: a loaded machine may take longer)
        assert _wait(lambda: len(service._outputs) == len(cfg.outputs) and bool(service._inputs), 60.0)
        ap.heartbeat()
        return service, ap, gcs

    yield start
    for thread, loop, stop, ap, gcs in started:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)
        loop.close()
        ap.close()
        gcs.close()


def _wait(cond: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_site_and_declination_learned_from_global_position_int(
    running_service: Callable[..., tuple[Service, Autopilot, Gcs]],
) -> None:
    pygeomag = pytest.importorskip("pygeomag")
    service, ap, gcs = running_service()
    assert service.estimator.output().flags & HealthFlags.SITE_UNKNOWN
    # GIVEN the autopilot's clock (SYSTEM_TIME: 2027-03-01) and its position (Zurich)
    when = datetime(2027, 3, 1, tzinfo=UTC).timestamp()
    ap.send(ap.mav.system_time_encode(int(when * 1e6), 1000))
    ap.position(47.3977, 8.5456, 488.0)
    assert _wait(lambda: service.stats.counters["site_learned"] == 1)
    # THEN the declination in use is the WMM's for that place and date, and pygeomag agrees
    year = decimal_year(when)
    expected = geomagnetic_field(47.3977, 8.5456, 488.0, year).declination_deg
    used = math.degrees(service.estimator._s.declination_rad)
    assert used == pytest.approx(expected, abs=1e-3)  # GLOBAL_POSITION_INT carries 1e-7 deg
    ref = pygeomag.GeoMag(coefficients_file="wmm/WMM_2025.COF").calculate(
        glat=47.3977, glon=8.5456, alt=0.488, time=year
    )
    assert used == pytest.approx(ref.d, abs=0.05)
    assert 2.0 < used < 5.0  # Zurich, 2027: about +3.6 deg east
    flags = service.estimator.output().flags
    assert not flags & (HealthFlags.SITE_UNKNOWN | HealthFlags.HEADING_MAGNETIC)
    # AND a STATUSTEXT says so
    assert gcs.pump(30.0, until=lambda m: m.get_type() == "STATUSTEXT" and "site from GPS" in m.text)
    assert f"decl {expected:+.1f}" in gcs.of("STATUSTEXT")[-1].text
    # WHEN the vehicle reports a position 10 km away, and a GPS_RAW_INT with a 2-D fix far away
    n = service.stats.counters["rx_messages"]
    ap.position(47.4877, 8.5456, 488.0)
    ap.send(ap.mav.gps_raw_int_encode(0, 2, int(-35e7), int(149e7), 0, 0, 0, 0, 0, 8))
    ap.heartbeat()  # handled after both: once it is counted, they were handled
    assert _wait(lambda: service.stats.counters["rx_messages"] >= n + 3)
    assert service.stats.counters["site_learned"] == 1  # nothing relearned
    # WHEN it is more than 50 km from the site (a 3-D fix in Canberra)
    ap.send(ap.mav.gps_raw_int_encode(0, 3, int(-35.3632 * 1e7), int(149.1652 * 1e7), 584000, 0, 0, 0, 0, 8))
    assert _wait(lambda: service.stats.counters["site_learned"] == 2)
    canberra = geomagnetic_field(-35.3632, 149.1652, 584.0, year).declination_deg
    assert math.degrees(service.estimator._s.declination_rad) == pytest.approx(canberra, abs=1e-3)
    assert service.estimator.params.latitude_deg == pytest.approx(-35.3632)


def test_configured_site_wins_over_gps(
    running_service: Callable[..., tuple[Service, Autopilot, Gcs]],
) -> None:
    service, ap, _ = running_service("estimator.latitude_deg=-35.36", "estimator.longitude_deg=149.17")
    before = service.estimator._s.declination_rad
    ap.position(47.3977, 8.5456, 488.0)
    assert _wait(lambda: service.stats.counters["rx_messages"] >= 2)  # it did arrive
    assert service.stats.counters["site_learned"] == 0
    assert service.estimator._s.declination_rad == before
    assert service.estimator.params.latitude_deg == -35.36


def test_configured_declination_wins_but_the_site_is_learned(tmp_path: Path) -> None:
    service = _service(tmp_path, "estimator.declination_deg=10.0")
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = ap.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
    service.feed_bytes(hb.pack(ap))
    service.feed_bytes(ap.global_position_int_encode(0, 473977000, 85456000, 488000, 0, 0, 0, 0, 0).pack(ap))
    assert service.stats.counters["site_learned"] == 1
    assert math.degrees(service.estimator._s.declination_rad) == pytest.approx(10.0)
    assert not service.estimator.output().flags & HealthFlags.SITE_UNKNOWN


def test_learning_the_site_while_aligned_turns_only_the_heading(tmp_path: Path) -> None:
    # GIVEN an aligned service with no site (heading magnetic)
    service = _service(tmp_path)
    _still(service, (0.0, 0.0, 0.0), (0.3, -0.2, -G))
    before = service.estimator.output()
    assert before.flags & HealthFlags.HEADING_MAGNETIC and before.attitude_valid
    # WHEN the autopilot's position arrives (Canberra: declination about +12 deg)
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = ap.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
    service.feed_bytes(hb.pack(ap))
    service.feed_bytes(
        ap.global_position_int_encode(0, -353632000, 1491652000, 584000, 0, 0, 0, 0, 0).pack(ap)
    )
    after = service.estimator.output()
    decl = math.degrees(service.estimator._s.declination_rad)
    # THEN roll and pitch do not move, yaw steps by exactly the declination, sigma is unchanged
    assert after.euler_rad[0] == pytest.approx(before.euler_rad[0], abs=1e-9)
    assert after.euler_rad[1] == pytest.approx(before.euler_rad[1], abs=1e-9)
    assert math.degrees(after.euler_rad[2] - before.euler_rad[2]) == pytest.approx(decl, abs=1e-6)
    assert after.sigma_yaw_rad == pytest.approx(before.sigma_yaw_rad, rel=1e-6)
    assert 10.0 < decl < 14.0
    # AND the filter keeps fusing the compass with the new reference (no disturbance, no jump)
    t0 = service.estimator.output().time_s
    for i in range(1, 400):
        t = t0 + i * 0.005
        service.push_sample(ImuSample(t, (0.0, 0.0, 0.0), (0.3, -0.2, -G)))
        if i % 4 == 0:
            service.push_sample(MagSample(t, (0.2, 0.0, 0.45)))
    end = service.estimator.output()
    assert not end.flags & HealthFlags.MAG_DISTURBED
    assert math.degrees(end.euler_rad[2] - after.euler_rad[2]) == pytest.approx(0.0, abs=0.2)
