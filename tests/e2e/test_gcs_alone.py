"""A ground station on a bench link with only the service on it (issue #12): no false alarms.

MAVProxy's fence module reads SYS_STATUS's GEOFENCE health bit on its own; a 0 there ("error") for a
fence we do not have made it say "fence breach" as soon as our first SYS_STATUS arrived.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import HOST, Gcs, ServiceProcess, command_long, free_udp_port, stop_process
from peers import Autopilot
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")


@pytest.mark.skipif(not os.access(MAVPROXY, os.X_OK), reason="MAVProxy not installed (scripts/setup)")
def test_mavproxy_alone_with_the_service_sees_it_and_no_fence_breach(
    start_service: Callable[..., ServiceProcess], tmp_path: Path
) -> None:
    p_in, p_gcs = free_udp_port(), free_udp_port()
    svc = start_service(
        "--input", f"udpin:{HOST}:{p_in}", "--out", f"udpout:{HOST}:{p_gcs}",
        "--set", "system_id=1", "--set", "faults.db=none", "--set", "params_file=none",
    )  # fmt: skip
    svc.wait_up()
    log = tmp_path / "mavproxy.log"
    with open(log, "wb") as out:
        mavproxy = subprocess.Popen(
            [
                MAVPROXY, f"--master=udpin:{HOST}:{p_gcs}", "--non-interactive", "--no-state",
                "--default-modules=link,fence", "--target-system=1", "--target-component=200",
            ],
            stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 30.0
        while "Detected vehicle 1:200" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert "Detected vehicle 1:200" in log.read_text(), log.read_text()[-2000:]
        time.sleep(4.0)  # several SYS_STATUS at 1 Hz
        assert mavproxy.poll() is None, log.read_text()[-2000:]
    finally:
        stop_process(mavproxy)
    text = log.read_text()
    assert "fence breach" not in text, text[-2000:]
    assert svc.alive()


def _ahrs2_run(
    start_service: Callable[..., ServiceProcess], *extra: str
) -> tuple[ServiceProcess, Gcs, Autopilot]:
    p_in, gcs = free_udp_port(), Gcs(free_udp_port())
    svc = start_service(
        "--input", f"udpin:{HOST}:{p_in}", "--out", f"udpout:{HOST}:{gcs.port}",
        "--set", "faults.db=none", "--set", "params_file=none", "--set", "streams.request=false",
        "--set", "estimator.alignment_duration_s=1.0", *extra,
    )  # fmt: skip
    svc.wait_up()
    ap = Autopilot(p_in, rate_hz=100.0, roll_deg=10.0)
    ap.start()
    return svc, gcs, ap


def test_ahrs2_is_offered_beside_the_autopilots_attitude(
    start_service: Callable[..., ServiceProcess],
) -> None:
    svc, gcs, ap = _ahrs2_run(start_service, "--set", "rates.ahrs2_hz=10")
    try:
        assert gcs.pump(30.0, lambda m: len(gcs.of("AHRS2")) >= 20), svc.log_text()[-2000:]
        t0 = gcs.arrival[len(gcs.received) - 1]
        gcs.pump(3.0)
    finally:
        ap.stop()
        gcs.close()
    ahrs2 = gcs.of("AHRS2")
    last = ahrs2[-1]
    assert (last.get_srcSystem(), last.get_srcComponent()) == (1, 200)
    assert math.degrees(last.roll) == pytest.approx(10.0, abs=2.0)  # the autopilot's tilt, from our filter
    att = gcs.of("ATTITUDE")[-1]
    assert last.pitch == pytest.approx(att.pitch, abs=0.02)
    rate = len(gcs.of("AHRS2", since=t0)) / 3.0
    assert 6.0 <= rate <= 14.0, rate  # 10 Hz of sample time at 1x


def test_ahrs2_is_off_by_default_and_a_gcs_can_turn_it_on(
    start_service: Callable[..., ServiceProcess],
) -> None:
    svc, gcs, ap = _ahrs2_run(start_service)
    try:
        assert gcs.pump(30.0, lambda m: len(gcs.of("ATTITUDE")) >= 50), svc.log_text()[-2000:]
        assert gcs.of("AHRS2") == []
        gcs.send(
            command_long(gcs, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_AHRS2, 200_000)
        )
        assert gcs.pump(10.0, lambda m: m.get_type() == "AHRS2"), "no AHRS2 after SET_MESSAGE_INTERVAL"
        acks = [a for a in gcs.of("COMMAND_ACK") if a.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL]
        assert acks and acks[-1].result == mavlink2.MAV_RESULT_ACCEPTED
    finally:
        ap.stop()
        gcs.close()


@pytest.mark.skipif(not os.access(MAVPROXY, os.X_OK), reason="MAVProxy not installed (scripts/setup)")
def test_mavproxy_alone_shows_our_attitude_with_the_documented_command(
    start_service: Callable[..., ServiceProcess], tmp_path: Path
) -> None:
    """docs/autopilot.md: `mavproxy.py --master=udpin:...:14550 --target-system=1 --target-component=200`,
    then `status ATTITUDE`, shows the service's attitude with nothing else on the link."""
    _svc, gcs, ap = _ahrs2_run(start_service)
    gcs.close()  # MAVProxy takes the ground station's port
    try:
        with open(tmp_path / "mavproxy.log", "wb") as out:
            mavproxy = subprocess.Popen(
                [
                    MAVPROXY, f"--master=udpin:{HOST}:{gcs.port}", "--no-state", "--default-modules=link",
                    "--target-system=1", "--target-component=200",
                ],
                stdin=subprocess.PIPE, stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path,
            )  # fmt: skip
        assert mavproxy.stdin is not None
        deadline = time.monotonic() + 30.0
        log = tmp_path / "mavproxy.log"
        while "Detected vehicle 1:200" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(2.0)
        mavproxy.stdin.write(b"status ATTITUDE\n")
        mavproxy.stdin.flush()
        while "ATTITUDE {" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        mavproxy.stdin.write(b"exit\n")
        mavproxy.stdin.close()
        stop_process(mavproxy)
    finally:
        ap.stop()
    text = log.read_text()
    assert "ATTITUDE {time_boot_ms" in text and "roll :" in text, text[-2000:]
