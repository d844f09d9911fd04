"""The compass calibration over MAVLink (MAV_CMD_DO_START/ACCEPT/CANCEL_MAG_CAL, MAG_CAL_PROGRESS/REPORT):
the pure session, the service in-process, and end to end from a ground station over loopback UDP."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import HOST, CaptureLink, Gcs, ServiceProcess, free_udp_port, site_overrides
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

import sitl
from mav_ahrs.calibration.accel import AccelCalibration
from mav_ahrs.calibration.magcal_session import (
    MagCalOptions,
    MagCalSession,
    MagCalStatus,
    mag_record,
    sphere_centre,
)
from mav_ahrs.calibration.store import CalibrationRecord, load_calibration, save_calibration
from mav_ahrs.config import load_config
from mav_ahrs.io.samples import ImuSample, MagSample
from mav_ahrs.service import Service
from mav_ahrs.service.mode_machine import Mode
from sitl.mavlink_out import encode_run
from sitl.runner import UdpSender

KEY = bytes(range(32))
SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing timestamps: 10 us units since 2015-01-01
START, ACCEPT, CANCEL = (
    mavlink2.MAV_CMD_DO_START_MAG_CAL,
    mavlink2.MAV_CMD_DO_ACCEPT_MAG_CAL,
    mavlink2.MAV_CMD_DO_CANCEL_MAG_CAL,
)


@pytest.fixture(scope="module")
def magcal_run() -> Any:
    # 100 Hz IMU: the compass stays at 50 Hz, the live test feeds half the messages
    return sitl.simulate("magcal", seed=1, imu_rate_hz=100.0)


def _feed(session: MagCalSession, t: np.ndarray, u: np.ndarray, every: int = 10) -> list[Any]:
    """All samples into the session; the progress every ``every`` samples (and at the end)."""
    progress = []
    for i, (ti, ui) in enumerate(zip(t, u, strict=True)):
        ended = session.add_sample(float(ti), ui)
        if i % every == 0 or ended:
            progress.append(session.progress())
        if ended:
            break
    return progress


def _mask_bits(mask: bytes) -> set[int]:
    return {i for i in range(80) if mask[i // 8] >> (i % 8) & 1}


def _ellipsoid_samples(
    directions: np.ndarray, B: float, h: np.ndarray, S_si: np.ndarray, noise_g: float = 0.0025, seed: int = 0
) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = B * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    return np.asarray(m @ S_si.T + h + rng.normal(0, noise_g, m.shape))


def _tumble_directions(n: int, seed: int = 0, hemisphere: bool = False) -> np.ndarray:
    """A continuous random walk over the sphere (as a hand-held tumble), optionally kept to z > 0."""
    rng = np.random.default_rng(seed)
    d = np.empty((n, 3))
    v = np.array([0.0, 0.0, 1.0])
    for i in range(n):
        v = v + rng.normal(0, 0.08, 3)
        if hemisphere:
            v[2] = abs(v[2])
        v /= np.linalg.norm(v)
        d[i] = v
    return d


H_TEST = np.array([0.12, -0.08, 0.2])
S_TEST = np.array([[1.05, 0.03, -0.02], [0.03, 0.96, 0.04], [-0.02, 0.04, 1.02]])


# ------------------------------------------------------------------------------------------ the session
def test_status_values_are_mavlinks() -> None:
    for s in MagCalStatus:
        assert getattr(mavlink2, f"MAG_CAL_{s.name}") == int(s)


def test_session_on_the_magcal_tumble_covers_the_sphere_and_recovers_the_iron(magcal_run: Any) -> None:
    # GIVEN the SITL hand-held tumble with its uncalibrated compass (0.25 G hard iron, 8 % / 4 % soft iron)
    run = magcal_run
    B = run.site.field_strength_gauss
    session = MagCalSession(B)
    # WHEN its raw samples are fed in
    progress = _feed(session, run.mag.t_s, run.mag.field_gauss)
    # THEN it walks step one (300 samples) -> step two -> SUCCESS, with the completion never falling
    statuses = [p.status for p in progress]
    assert statuses[0] is MagCalStatus.RUNNING_STEP_ONE and statuses[-1] is MagCalStatus.SUCCESS
    assert MagCalStatus.RUNNING_STEP_TWO in statuses
    pcts = [p.completion_pct for p in progress]
    assert pcts == sorted(pcts) and pcts[-1] == 100 and max(pcts[:-1]) <= 99
    assert len(set(pcts)) > 10
    # AND the completion mask holds one bit per covered sector, in the 30 bits of our grid
    for p in progress:
        bits = _mask_bits(p.completion_mask)
        assert len(bits) == p.sectors_hit and all(b < 30 for b in bits)
    assert progress[-2].sectors_hit >= 24  # 80 % of the sphere before the fit was tried
    # AND the fit recovers the hard and soft iron (as mav-ahrs calibrate does on the same data)
    r = session.result
    assert r is not None and r.status is MagCalStatus.SUCCESS and r.calibration is not None
    hard = np.linalg.norm(r.calibration.offset_gauss - run.truth.mag_hard_iron_gauss) / B
    soft = np.max(np.abs(r.calibration.soft_iron - run.truth.mag_soft_iron))
    assert hard < 0.02 and soft < 0.02
    # AND the MAVLink numbers follow ArduPilot: ofs = -h in mGauss, S = scale_factor * M
    f = r.report_fields()
    np.testing.assert_allclose([f["ofs_x"], f["ofs_y"], f["ofs_z"]], -1e3 * r.calibration.offset_gauss)
    M = np.array(
        [
            [f["diag_x"], f["offdiag_x"], f["offdiag_y"]],
            [f["offdiag_x"], f["diag_y"], f["offdiag_z"]],
            [f["offdiag_y"], f["offdiag_z"], f["diag_z"]],
        ]
    )
    np.testing.assert_allclose(f["scale_factor"] * M, r.calibration.matrix, atol=1e-12)
    assert 0.9 < f["scale_factor"] < 1.1 and 1.0 < f["fitness"] < 5.0  # mG: the sensor noise
    print(f"session: hard {100 * hard:.3f} % of |B|, soft {100 * soft:.3f} %, {r.report.n_samples} samples")  # type: ignore[union-attr]


def test_session_fails_on_a_half_sphere_at_the_timeout() -> None:
    # GIVEN a tumble that never turns the compass past the horizon (field directions with z > 0)
    d = _tumble_directions(3000, hemisphere=True)
    u = _ellipsoid_samples(d, 0.5, H_TEST, S_TEST)
    t = np.arange(len(u)) / 50.0
    session = MagCalSession(0.5, MagCalOptions(timeout_s=40.0))
    progress = _feed(session, t, u)
    # THEN the completion stops short (about half the sectors) and it fails for coverage at 40 s
    assert session.status is MagCalStatus.FAILED
    r = session.result
    assert r is not None and r.calibration is None
    assert r.reasons[0] == "cal failed: timed out"
    assert any(x.startswith("poor coverage") for x in r.reasons), r.reasons
    assert max(p.sectors_hit for p in progress) <= 18
    assert max(p.completion_pct for p in progress) < 90
    assert r.text().startswith("Mag(0) cal failed: timed out")
    assert 40.0 <= t[len(progress) * 10 - 10] <= 40.5


def test_session_static_compass_times_out_and_delay_waits() -> None:
    # GIVEN a compass that does not move, and a 5 s start delay (param4)
    session = MagCalSession(0.5, MagCalOptions(timeout_s=20.0, delay_s=5.0))
    u0 = np.array([0.3, 0.1, -0.4])
    rng = np.random.default_rng(1)
    ended_at = None
    for i in range(2000):
        t = i / 50.0
        if session.add_sample(t, u0 + rng.normal(0, 0.0025, 3)):
            ended_at = t
            break
        if t < 5.0:
            assert session.status is MagCalStatus.WAITING_TO_START and session.n_samples == 0
        else:
            assert session.progress().sectors_hit <= 2  # a noise cloud is no coverage
    # THEN it gives up 20 s after collection began
    assert ended_at is not None and 25.0 < ended_at < 25.1
    assert session.status is MagCalStatus.FAILED
    assert session.result is not None and session.result.reasons[0] == "cal failed: timed out"


def test_session_fails_on_high_residuals_and_bad_radius_and_retries() -> None:
    d = _tumble_directions(4000, seed=3)
    t = np.arange(len(d)) / 50.0
    # High residuals: 30 mG of noise (tolerance 16 mG RMS)
    noisy = MagCalSession(0.5)
    _feed(noisy, t, _ellipsoid_samples(d, 0.5, H_TEST, S_TEST, noise_g=0.03))
    assert noisy.status is MagCalStatus.FAILED_RESIDUALS_HIGH
    assert noisy.result is not None and noisy.result.text().startswith("Mag(0) bad fit: fitness")
    # A compass reading 0.1 G where 0.5 G is expected: ArduPilot's "bad radius"
    small = MagCalSession(0.5)
    _feed(small, t, _ellipsoid_samples(d, 0.1, H_TEST, S_TEST, noise_g=0.0005))
    assert small.status is MagCalStatus.FAILED_RADIUS
    assert small.result is not None and small.result.text().startswith("Mag(0) bad radius 99 expected 500")
    # With param2 (retry) a failed fit starts attempt 2 instead of ending
    retry = MagCalSession(0.5, MagCalOptions(retry=True))
    u = _ellipsoid_samples(d, 0.5, H_TEST, S_TEST, noise_g=0.03)
    for ti, ui in zip(t, u, strict=True):
        retry.add_sample(float(ti), ui)
        if retry.attempt == 2:
            break
    assert retry.attempt == 2 and retry.status.running and retry.n_samples == 0
    assert retry.result is not None and retry.result.status is MagCalStatus.FAILED_RESIDUALS_HIGH


def test_session_cancel_and_outside_failure() -> None:
    session = MagCalSession(0.5)
    session.add_sample(0.0, (0.3, 0.1, -0.4))
    session.cancel()
    assert session.status is MagCalStatus.NOT_STARTED and not session.add_sample(0.1, (0.3, 0.1, -0.4))
    other = MagCalSession(0.5)
    other.fail("cal failed: no compass data")
    assert other.status is MagCalStatus.FAILED and other.result is not None
    assert other.result.report_fields()["diag_x"] == 1.0  # no fit: identity, all finite on the wire


def test_sphere_centre_and_mag_record_merge() -> None:
    u = _ellipsoid_samples(_tumble_directions(500), 0.5, H_TEST, np.eye(3), noise_g=0.0)
    fit = sphere_centre(u)
    assert fit is not None
    np.testing.assert_allclose(fit[0], H_TEST, atol=1e-9)
    assert fit[1] == pytest.approx(0.5)
    # the new mag section joins an existing record; its other sections stay
    d = _tumble_directions(4000, seed=5)
    session = MagCalSession(0.5)
    _feed(session, np.arange(4000) / 50.0, _ellipsoid_samples(d, 0.5, H_TEST, S_TEST))
    assert session.result is not None and session.status is MagCalStatus.SUCCESS
    accel = AccelCalibration(np.array([0.01, 0.0, -0.02]), np.eye(3))
    old = CalibrationRecord("imu-7", "2026-01-01", accel=accel, metrics={"accel": {"rms": 0.1}})
    rec = mag_record(old, session.result, "imu-7", "2026-12-13T12:00:00+00:00")
    assert rec.accel is accel and rec.metrics["accel"] == {"rms": 0.1} and rec.mag is not None
    assert rec.metrics["mag"]["coverage"] >= 0.8 and rec.source["mag"].startswith("MAVLink")


# ------------------------------------------------------------------------------------- in-process service
def _signer(key: bytes | None, component: int = 190) -> Any:
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=component)
    if key is not None:
        gcs.signing.secret_key = key
        gcs.signing.sign_outgoing = True
        gcs.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 1e5)
    return gcs


def _factory_service(tmp_path: Path, *extra: str) -> tuple[Service, CaptureLink]:
    overrides = [
        "system_id=1",
        "factory=true",
        f"factory_key_hex={KEY.hex()}",
        f"params_file={json.dumps(str(tmp_path / 'params.json'))}",
        "estimator.mag_field_gauss=0.5",
        *extra,
    ]
    service = Service(load_config(None, overrides))
    capture = CaptureLink()
    service._outputs.append(capture)  # type: ignore[arg-type]
    for i in range(1000):
        service.push_sample(ImuSample(i * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665)))
        if service.modes.mode is not Mode.POWER_ON:
            break
    assert service.modes.mode is Mode.FACTORY
    return service, capture


def _command(service: Service, capture: CaptureLink, gcs: Any, command: int, *params: float) -> int:
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    before = len(capture.of_type("COMMAND_ACK"))
    service.feed_bytes(gcs.command_long_encode(1, 200, command, 0, *p).pack(gcs))
    gcs.seq = (gcs.seq + 1) % 256
    acks = capture.of_type("COMMAND_ACK")[before:]
    assert [a.command for a in acks] == [command]
    return int(acks[0].result)


def _tumble(service: Service, n: int = 4000, t0: float = 10.0) -> None:
    d = _tumble_directions(n, seed=7)
    for i, u in enumerate(_ellipsoid_samples(d, 0.5, H_TEST, S_TEST)):
        service.push_sample(MagSample(t0 + i / 50.0, (float(u[0]), float(u[1]), float(u[2]))))
        if service.magcal.session is None or not service.magcal.session.status.running:
            return


def _texts(capture: CaptureLink) -> list[str]:
    return [t.text for t in capture.of_type("STATUSTEXT")]


def test_service_start_progress_cancel_and_refusals(tmp_path: Path) -> None:
    service, capture = _factory_service(
        tmp_path, f"calibration_file={json.dumps(str(tmp_path / 'cal.json'))}"
    )
    signed, unsigned = _signer(KEY), _signer(None, 191)
    c = service.stats.counters
    # unsigned START in factory mode: DENIED (the lockout's signature check), no session
    assert _command(service, capture, unsigned, START) == mavlink2.MAV_RESULT_DENIED
    assert service.magcal.session is None and c["param_set_unsigned"] == 1
    # ACCEPT with nothing fitted: FAILED; a compass we do not have: FAILED
    assert _command(service, capture, signed, ACCEPT) == mavlink2.MAV_RESULT_FAILED
    assert "Mag(0) accept refused: no successful fit" in _texts(capture)
    assert _command(service, capture, signed, START, 2) == mavlink2.MAV_RESULT_FAILED
    # signed START: ACCEPTED, progress at once
    assert _command(service, capture, signed, START) == mavlink2.MAV_RESULT_ACCEPTED
    (p,) = capture.of_type("MAG_CAL_PROGRESS")
    assert (p.compass_id, p.cal_mask, p.cal_status, p.attempt) == (0, 1, MagCalStatus.WAITING_TO_START, 1)
    for i in range(100):
        service.push_sample(MagSample(10.0 + i / 50, (0.3, 0.1, -0.4)))
    now = time.monotonic()
    service.magcal.tick(now)
    assert capture.of_type("MAG_CAL_PROGRESS")[-1].cal_status == MagCalStatus.RUNNING_STEP_ONE
    assert _command(service, capture, signed, ACCEPT) == mavlink2.MAV_RESULT_FAILED  # still running
    # CANCEL: ACCEPTED, and the progress stops
    assert _command(service, capture, signed, CANCEL) == mavlink2.MAV_RESULT_ACCEPTED
    n = len(capture.of_type("MAG_CAL_PROGRESS"))
    for k in range(1, 20):
        service.magcal.tick(now + 0.25 * k)
    assert len(capture.of_type("MAG_CAL_PROGRESS")) == n and not capture.of_type("MAG_CAL_REPORT")
    assert (c["magcal_started"], c["magcal_cancelled"], c["magcal_accept_refused"]) == (1, 1, 2)
    assert not (tmp_path / "cal.json").exists()


def test_service_no_compass_data_fails_and_is_logged(tmp_path: Path) -> None:
    service, capture = _factory_service(tmp_path)
    assert _command(service, capture, _signer(KEY), START) == mavlink2.MAV_RESULT_ACCEPTED
    service.magcal.tick(time.monotonic() + 10.0)
    (rep,) = capture.of_type("MAG_CAL_REPORT")
    assert rep.cal_status == MagCalStatus.FAILED and rep.autosaved == 0
    assert "Mag(0) cal failed: no compass data" in _texts(capture)
    assert service.stats.counters["magcal_failed"] == 1
    assert any(e.name == "magcal_failed" for e in service.take_fault_batch())
    # an ACCEPT of the failure (MAVProxy sends one on every report) is FAILED and stops the reports
    assert _command(service, capture, _signer(KEY), ACCEPT) == mavlink2.MAV_RESULT_FAILED
    for k in range(1, 5):
        service.magcal.tick(time.monotonic() + 10.0 + k)
    assert len(capture.of_type("MAG_CAL_REPORT")) == 1 and service.magcal.session is None


def test_service_accept_without_calibration_file_is_refused(tmp_path: Path) -> None:
    service, capture = _factory_service(tmp_path)  # calibration_file: none
    signed = _signer(KEY)
    assert _command(service, capture, signed, START) == mavlink2.MAV_RESULT_ACCEPTED
    _tumble(service)
    (rep,) = capture.of_type("MAG_CAL_REPORT")
    assert rep.cal_status == MagCalStatus.SUCCESS
    assert _command(service, capture, signed, ACCEPT) == mavlink2.MAV_RESULT_FAILED
    assert "Mag(0) not saved: no calibration_file configured" in _texts(capture)
    assert service.corrector.mag is None
    # the report goes on at 1 Hz (nothing accepted), for a while, then stops
    now = time.monotonic()
    for k in range(200):
        service.magcal.tick(now + 0.5 * k)
    assert len(capture.of_type("MAG_CAL_REPORT")) == 60


def test_service_autosave_merges_into_the_loaded_record_and_applies(tmp_path: Path) -> None:
    # GIVEN a calibration file with an accel section, loaded at power-on
    path = tmp_path / "cal.json"
    accel = AccelCalibration(np.array([0.01, 0.0, -0.02]), np.eye(3))
    save_calibration(path, CalibrationRecord("imu-7", "2026-01-01", accel=accel))
    service, capture = _factory_service(
        tmp_path, f"calibration_file={json.dumps(str(path))}", "sensor_id=imu-7"
    )
    assert service.calibration is not None and service.calibration.mag is None
    service.estimator._s.nominal.mag_bias_gauss = (0.05, -0.02, 0.01)  # learned on the raw input
    # WHEN a calibration with param3 = 1 (autosave) succeeds
    assert _command(service, capture, _signer(KEY), START, 0, 0, 1) == mavlink2.MAV_RESULT_ACCEPTED
    _tumble(service)
    # THEN it is saved without ACCEPT, the report says so, and the fit is in use at once
    (rep,) = capture.of_type("MAG_CAL_REPORT")
    assert rep.cal_status == MagCalStatus.SUCCESS and rep.autosaved == 1
    rec = load_calibration(path, "imu-7")
    assert rec.mag is not None and rec.accel is not None
    np.testing.assert_allclose(rec.mag.offset_gauss, H_TEST, atol=0.01)
    np.testing.assert_allclose(
        -1e-3 * np.array([rep.ofs_x, rep.ofs_y, rep.ofs_z]), rec.mag.offset_gauss, atol=1e-6
    )
    assert service.corrector.mag is not None and service.calibration is not None
    assert service.calibration.mag is not None
    assert "Mag(0) calibration saved" in _texts(capture)
    # AND the estimator's hard-iron states start again: zero, at their initial uncertainty
    from mav_ahrs.core.state import MAG_BIAS

    assert service.estimator._s.nominal.mag_bias_gauss == (0.0, 0.0, 0.0)
    sigma = service.estimator.params.mag_bias_initial_sigma_gauss
    np.testing.assert_allclose(np.diag(service.estimator.covariance)[MAG_BIAS], sigma**2)
    # a later ACCEPT is harmless
    assert _command(service, capture, _signer(KEY, 192), ACCEPT) == mavlink2.MAV_RESULT_ACCEPTED
    assert service.magcal.session is None


# ------------------------------------------------------------------------------------------ end to end, UDP
SPEED = 8.0


def _feeder(run: Any, port: int, speed: float, stop: threading.Event) -> threading.Thread:
    """The SITL stream as a *disarmed* autopilot sends it: a hand-held calibration is never armed (the
    SITL CLI's heartbeat arms after the ground hold, and arming ends factory mode)."""
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def heartbeat() -> bytes:
        return bytes(
            ap.heartbeat_encode(
                mavlink2.MAV_TYPE_QUADROTOR,
                mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                0,
                mavlink2.MAV_STATE_STANDBY,
            ).pack(ap)
        )

    def loop() -> None:
        sender = UdpSender(HOST, port, speed)
        next_hb = 0.0
        try:
            for pkt in encode_run(run, heartbeat_hz=0.0):
                if stop.is_set():
                    return
                if pkt.t_s >= next_hb:
                    sender.sock.sendto(heartbeat(), sender.addr)
                    next_hb += 1.0
                sender(pkt)
        finally:
            sender.close()

    thread = threading.Thread(target=loop, name="sitl feeder", daemon=True)
    thread.start()
    return thread


def _ack(gcs: Gcs, command: int, since: float, timeout_s: float = 60.0) -> int:
    """The result of the first COMMAND_ACK for ``command`` since ``since`` (a generous deadline: a
    loaded machine may take seconds; the wait ends as soon as it comes)."""

    def found(m: Any) -> bool:
        return m.get_type() == "COMMAND_ACK" and m.command == command

    if not [m for m in gcs.of("COMMAND_ACK", since) if m.command == command]:
        gcs.pump(timeout_s, until=found)
    acks = [m for m in gcs.of("COMMAND_ACK", since) if m.command == command]
    assert acks, f"no COMMAND_ACK for {command}"
    return int(acks[0].result)


def _after_last_ack(gcs: Gcs, command: int, mtype: str) -> list[Any]:
    """Messages of ``mtype`` the service sent after its last ACK of ``command`` (one socket, so in order)."""
    acks = [i for i, m in enumerate(gcs.received) if m.get_type() == "COMMAND_ACK" and m.command == command]
    last = max(acks)
    return [m for m in gcs.received[last + 1 :] if m.get_type() == mtype]


def test_mag_cal_end_to_end_from_a_ground_station(tmp_path: Path, magcal_run: Any) -> None:
    t_begin = time.monotonic()
    run = magcal_run
    B = run.site.field_strength_gauss
    p_in, p_gcs = free_udp_port(), free_udp_port()
    cal_path = tmp_path / "cal.json"
    args = [
        "--input",
        f"udpin:{HOST}:{p_in}",
        "--out",
        f"udpout:{HOST}:{p_gcs}",
        "--factory",
        "--set",
        f"factory_key_hex={KEY.hex()}",
        "--set",
        "system_id=1",
        "--set",
        f"calibration_file={json.dumps(str(cal_path))}",
        "--set",
        "sensor_id=imu-e2e",
        "--set",
        f"params_file={json.dumps(str(tmp_path / 'params.json'))}",
        "--set",
        f"faults.db={json.dumps(str(tmp_path / 'faults.sqlite'))}",
        *site_overrides(run),
    ]
    gcs = Gcs(p_gcs)
    service = ServiceProcess(tmp_path / "service.log", args)
    stop = threading.Event()
    feeder = None
    try:
        assert gcs.pump(60.0, until=lambda m: m.get_type() == "HEARTBEAT"), "service never sent a heartbeat"
        # GIVEN the SITL tumble streamed at 8x real time by a disarmed autopilot
        feeder = _feeder(run, p_in, SPEED, stop)
        factory: Callable[[Any], bool] = lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 1  # noqa: E731
        assert gcs.pump(120.0, until=factory), "no factory mode"
        signed = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        signed.signing.secret_key = KEY
        signed.signing.sign_outgoing = True
        signed.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 1e5)
        unsigned = mavlink2.MAVLink(None, srcSystem=255, srcComponent=191)

        def send(mav: Any, command: int, *params: float) -> float:
            p = [float(x) for x in params] + [0.0] * (7 - len(params))
            t = time.monotonic()
            assert gcs.peer is not None
            gcs.sock.sendto(mav.command_long_encode(1, 200, command, 0, *p).pack(mav), gcs.peer)
            mav.seq = (mav.seq + 1) % 256
            return t

        # WHEN an unsigned START comes: DENIED
        assert _ack(gcs, START, send(unsigned, START)) == mavlink2.MAV_RESULT_DENIED
        # an ACCEPT before any fit: FAILED
        assert _ack(gcs, ACCEPT, send(signed, ACCEPT)) == mavlink2.MAV_RESULT_FAILED
        # a signed START: ACCEPTED and progress flows; CANCEL: ACCEPTED and the progress stops
        assert _ack(gcs, START, send(signed, START)) == mavlink2.MAV_RESULT_ACCEPTED
        t_cancel = send(signed, CANCEL)
        assert _ack(gcs, CANCEL, t_cancel) == mavlink2.MAV_RESULT_ACCEPTED
        assert gcs.of("MAG_CAL_PROGRESS"), "no progress before the cancel"
        gcs.pump(0.8)
        assert not _after_last_ack(gcs, CANCEL, "MAG_CAL_PROGRESS"), "progress after CANCEL"
        # the real run: START, progress rising, an ACCEPT while running fails, then the REPORT
        t_start = send(signed, START)
        assert _ack(gcs, START, t_start) == mavlink2.MAV_RESULT_ACCEPTED
        gcs.pump(0.5)
        assert _ack(gcs, ACCEPT, send(signed, ACCEPT)) == mavlink2.MAV_RESULT_FAILED
        assert gcs.pump(180.0, until=lambda m: m.get_type() == "MAG_CAL_REPORT"), "no MAG_CAL_REPORT"
        (report,) = gcs.of("MAG_CAL_REPORT")
        assert (report.compass_id, report.cal_mask) == (0, 1)
        assert report.cal_status == mavlink2.MAG_CAL_SUCCESS and report.autosaved == 0
        progress = gcs.of("MAG_CAL_PROGRESS", t_start)
        pcts = [m.completion_pct for m in progress]
        assert len(progress) >= 8 and pcts == sorted(pcts) and pcts[-1] >= 66
        assert {(m.get_srcSystem(), m.get_srcComponent()) for m in progress} == {(1, 200)}
        # THEN the offsets (ArduPilot's sign: ofs = -h, mGauss) match the injected hard iron within 2 % of
        # |B|, and S = scale_factor * M the injected soft iron
        h = -1e-3 * np.array([report.ofs_x, report.ofs_y, report.ofs_z])
        M = np.array(
            [
                [report.diag_x, report.offdiag_x, report.offdiag_y],
                [report.offdiag_x, report.diag_y, report.offdiag_z],
                [report.offdiag_y, report.offdiag_z, report.diag_z],
            ]
        )
        S = report.scale_factor * M
        hard_err = float(np.linalg.norm(h - run.truth.mag_hard_iron_gauss) / B)
        soft_err = float(np.max(np.abs(np.linalg.inv(S) - run.truth.mag_soft_iron)))
        assert hard_err < 0.02 and soft_err < 0.02
        assert 0 < report.fitness < 16.0
        # the report repeats (1 Hz) until accepted
        assert gcs.pump(30.0, until=lambda m: m.get_type() == "MAG_CAL_REPORT"), "the report did not repeat"
        # AND ACCEPT stores the fit in the calibration file, and the reports stop
        t_acc = send(signed, ACCEPT)
        assert _ack(gcs, ACCEPT, t_acc) == mavlink2.MAV_RESULT_ACCEPTED
        rec = load_calibration(cal_path, "imu-e2e")
        assert rec.mag is not None
        np.testing.assert_allclose(rec.mag.offset_gauss, h, atol=1e-4)  # the report is float32
        np.testing.assert_allclose(rec.mag.matrix, S, atol=1e-5)
        assert rec.metrics["mag"]["coverage"] >= 0.8 and rec.sensor_id == "imu-e2e"
        gcs.pump(1.5)
        assert not _after_last_ack(gcs, ACCEPT, "MAG_CAL_REPORT"), "report after ACCEPT"
        texts = [m.text for m in gcs.of("STATUSTEXT")]
        assert "Mag(0) cal started" in texts and "Mag(0) calibration saved" in texts
        assert any(t.startswith("Mag(0) cal success") for t in texts)
        assert service.alive(), "service died"
    finally:
        stop.set()
        if feeder is not None:
            feeder.join(20.0)
        service.stop()
        gcs.close()
    counters = service.final_counters()["counters"]
    assert counters["magcal_started"] == 2 and counters["magcal_success"] == 1
    assert counters["magcal_cancelled"] == 1 and counters["magcal_accepted"] == 1
    assert counters["magcal_accept_refused"] == 2 and counters["param_set_unsigned"] == 1
    assert counters["internal_errors"] == 0
    print(
        f"end to end: hard-iron error {100 * hard_err:.3f} % of |B|, soft-iron max element error "
        f"{100 * soft_err:.3f} %, fitness {report.fitness:.2f} mG, "
        f"{time.monotonic() - t_begin:.1f} s wall"
    )
    assert math.isfinite(hard_err)


def test_broadcast_mag_cal_commands_are_ours_only_in_factory_mode(tmp_path: Path) -> None:
    # GIVEN a factory-mode service, and MAVProxy's habit of sending `magcal start` to component 0
    service, capture = _factory_service(tmp_path)
    signed = _signer(KEY)

    def broadcast(svc: Service, command: int) -> None:
        svc.feed_bytes(signed.command_long_encode(1, 0, command, 0, 0, 0, 0, 0, 0, 0, 0).pack(signed))
        signed.seq = (signed.seq + 1) % 256

    # WHEN a signed START and then CANCEL go to every component
    broadcast(service, START)
    started = service.magcal.session is not None
    broadcast(service, CANCEL)
    # THEN they are ours: acknowledged, and the session starts and stops
    acks = [(a.command, a.result) for a in capture.of_type("COMMAND_ACK")]
    assert started and service.magcal.session is None
    assert acks == [(START, mavlink2.MAV_RESULT_ACCEPTED), (CANCEL, mavlink2.MAV_RESULT_ACCEPTED)]
    # AND in normal mode the same broadcast is the autopilot's: not answered, not denied, not logged
    normal = Service(load_config(None, ["system_id=1"]))
    out = CaptureLink()
    normal._outputs.append(out)  # type: ignore[arg-type]
    for i in range(300):
        normal.push_sample(ImuSample(i * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665)))
    assert normal.modes.mode is Mode.NORMAL
    broadcast(normal, START)
    assert not out.of_type("COMMAND_ACK") and normal.stats.counters["commands_not_for_us"] == 1
    assert normal.stats.counters["calibration_denied"] == 0


def test_session_keeps_one_sample_of_a_still_hold_not_every_reading() -> None:
    # GIVEN a compass held still for 10 s at 50 Hz with 2.5 mG of noise (a 0.5 G field)
    rng = np.random.default_rng(4)
    session = MagCalSession(0.5)
    still = np.array([0.3, 0.1, -0.39]) + rng.normal(0.0, 0.0025, size=(500, 3))
    # WHEN it is fed, then turned by 10 degrees
    for i, u in enumerate(still):
        session.add_sample(i / 50.0, u)
    kept_still = session.n_samples
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    session.add_sample(10.0, np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ still[-1])
    # THEN the hold weighs a few samples, not 500, and a real turn is kept
    assert kept_still <= 5 and session.thinned >= 495
    assert session.n_samples == kept_still + 1
