"""End to end over loopback UDP: SITL feeder -> `mav-ahrs run` -> a pymavlink GCS socket (3 processes)."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.replay.sitl_eval import params_for_site, run_scenario
from sitl import simulate

BIN = os.path.join(os.path.dirname(sys.executable), "mav-ahrs")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Gcs:
    """A minimal ground station: a bound UDP socket and pymavlink's codec."""

    port: int
    sock: socket.socket = field(init=False)
    mav: Any = field(init=False)
    received: list[Any] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.port))
        self.sock.settimeout(0.2)
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None

    def pump(self, seconds: float, until: Any = None) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, self.peer = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for msg in self.mav.parse_buffer(data) or []:
                self.received.append(msg)
                if until is not None and until(msg):
                    return

    def of(self, mtype: str) -> list[Any]:
        return [m for m in self.received if m.get_type() == mtype]

    def close(self) -> None:
        self.sock.close()


def site_overrides(run: Any) -> list[str]:
    s = run.site
    return [
        "--set",
        f"estimator.latitude_deg={s.latitude_deg}",
        "--set",
        f"estimator.longitude_deg={s.longitude_deg}",
        "--set",
        f"estimator.altitude_m={s.altitude_m}",
        "--set",
        "estimator.decimal_year=2026.5",
    ]


@pytest.fixture
def service_and_gcs(tmp_path: Any) -> Iterator[tuple[subprocess.Popen[bytes], Gcs, int]]:
    run = simulate("maneuver", seed=3, duration_s=60.0)
    p_in, p_gcs = free_udp_port(), free_udp_port()
    gcs = Gcs(p_gcs)
    log = open(tmp_path / "service.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen(
        [
            BIN,
            "run",
            "--input",
            f"udpin:127.0.0.1:{p_in}",
            "--out",
            f"udpout:127.0.0.1:{p_gcs}",
            "--set",
            "system_id=1",
            *site_overrides(run),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        gcs.pump(15.0, until=lambda m: m.get_type() == "HEARTBEAT")
        assert gcs.of("HEARTBEAT"), "service never sent a heartbeat"
        yield proc, gcs, p_in
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()
        gcs.close()


def test_live_udp_loop_matches_offline_evaluation(service_and_gcs: tuple[Any, Gcs, int]) -> None:
    proc, gcs, p_in = service_and_gcs
    # GIVEN the SITL feeder sending the manoeuvre as an autopilot would (RAW_IMU + SCALED_PRESSURE)
    feeder = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl",
            "--scenario",
            "maneuver",
            "--seed",
            "3",
            "--duration",
            "60",
            "--udp",
            f"127.0.0.1:{p_in}",
            "--speed",
            "6",
            "--quiet",
        ],
    )
    try:
        # WHEN the service fuses it and a ground station listens, until the feeder has sent the whole
        # flight (it simulates first: on a loaded machine that alone can take tens of seconds) and the
        # service's last outputs are in (no new ATTITUDE_QUATERNION for a second)
        deadline = time.monotonic() + 200.0
        while feeder.poll() is None and time.monotonic() < deadline:
            gcs.pump(0.5)
        assert feeder.poll() == 0, "the feeder did not finish sending the flight"
        n = -1
        while n != len(gcs.of("ATTITUDE_QUATERNION")) and time.monotonic() < deadline:
            n = len(gcs.of("ATTITUDE_QUATERNION"))
            gcs.pump(1.0)
    finally:
        if feeder.poll() is None:
            feeder.kill()
    # THEN attitude arrives from our own component at the configured 50 Hz of sample time
    quats = gcs.of("ATTITUDE_QUATERNION")
    assert quats, "no ATTITUDE_QUATERNION"
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in quats} == {(1, 200)}
    t = np.array([m.time_boot_ms for m in quats]) / 1000.0
    assert len(quats) > 0.8 * 50 * 55
    assert gcs.of("ATTITUDE") and gcs.of("ALTITUDE") and gcs.of("SYS_STATUS")
    values = np.array([[m.q1, m.q2, m.q3, m.q4] for m in quats])
    assert np.isfinite(values).all()
    np.testing.assert_allclose(np.linalg.norm(values, axis=1), 1.0, atol=1e-5)
    # AND its accuracy matches the offline evaluation of the same scenario and seed
    run = simulate("maneuver", seed=3, duration_s=60.0)
    offline = run_scenario(run, params_for_site(run))
    live_euler = np.array([[m.roll, m.pitch, m.yaw] for m in gcs.of("ATTITUDE")])
    att_t = np.array([m.time_boot_ms for m in gcs.of("ATTITUDE")]) / 1000.0
    # Both are sent together; loopback UDP under a loaded machine may still lose the odd datagram.
    assert abs(len(att_t) - len(t)) <= 0.01 * len(t)
    idx = np.clip(np.searchsorted(run.truth.t_s, att_t - 1e-4), 0, len(run.truth.t_s) - 1)
    valid = att_t > 5.0

    def errors(euler: np.ndarray) -> np.ndarray:
        d = euler - run.truth.euler_rad[idx]
        return np.degrees((d + math.pi) % (2 * math.pi) - math.pi)[valid]

    live_rms = np.sqrt(np.mean(errors(live_euler) ** 2, axis=0))
    off_rms = np.sqrt(np.mean(errors(offline.euler_rad[idx]) ** 2, axis=0))
    # Stated tolerance: RAW_IMU's int16 mg / mrad/s / mgauss quantisation is the only difference.
    np.testing.assert_allclose(live_rms[:2], off_rms[:2], atol=0.3)
    np.testing.assert_allclose(live_rms[2], off_rms[2], atol=1.0)
    alts = gcs.of("ALTITUDE")
    alt_t = np.array([m.time_usec for m in alts]) / 1e6
    aidx = np.clip(np.searchsorted(run.truth.t_s, alt_t - 1e-4), 0, len(run.truth.t_s) - 1)
    alt_err = np.array([m.altitude_amsl for m in alts]) - run.truth.alt_m[aidx]
    assert np.sqrt(np.mean(alt_err[alt_t > 5.0] ** 2)) < 1.0
    assert proc.poll() is None, "service died"


def test_commands_addressed_to_us_are_answered_others_ignored(service_and_gcs: tuple[Any, Gcs, int]) -> None:
    proc, gcs, p_in = service_and_gcs
    sender = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:

        def send(msg: Any) -> None:
            sock.sendto(msg.pack(sender), ("127.0.0.1", p_in))

        # To us: set ATTITUDE_QUATERNION interval, an unsupported command, and one for the autopilot.
        send(
            sender.command_long_encode(
                1,
                200,
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                100000,
                0,
                0,
                0,
                0,
                0,
            )
        )
        send(
            sender.command_long_encode(1, 200, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        )
        send(sender.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        # Junk must not disturb it.
        sock.sendto(os.urandom(600), ("127.0.0.1", p_in))
        gcs.pump(3.0)
    finally:
        sock.close()
    acks = gcs.of("COMMAND_ACK")
    by_cmd = {a.command: a.result for a in acks}
    assert by_cmd.get(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL) == mavlink2.MAV_RESULT_ACCEPTED
    assert by_cmd.get(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM) == mavlink2.MAV_RESULT_UNSUPPORTED
    assert len([a for a in acks if a.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM]) == 1
    assert all(a.get_srcComponent() == 200 for a in acks)
    assert proc.poll() is None
