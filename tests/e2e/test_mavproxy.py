"""MAVProxy routing between the SITL feeder, the service and a ground station (4 processes, loopback UDP).

Topology (as on a companion computer where MAVProxy is the router)::

    SITL --> MAVProxy master 1 (udpin:A)          MAVProxy --out udpout:B --> service input (udpin:B)
    service outputs (udpout:S) --> MAVProxy master 2 (udpin:S)
    MAVProxy --out udpout:C --> ground station (pymavlink socket bound on C)

MAVProxy forwards everything from both masters to both outs, so the ground station sees the autopilot's
RAW_IMU and our ATTITUDE_QUATERNION side by side, and the service also gets its own messages echoed back.
``set link 2; set mavfwd_link 2`` makes the service MAVProxy's primary link, so MAVProxy's own traffic
(heartbeats, stream-rate requests, parameter and FTP requests) and whatever the ground station sends go
to the service: none of it may disturb it.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    HOST,
    Gcs,
    ServiceProcess,
    command_long,
    free_udp_port,
    site_overrides,
    start_feeder,
    stop_process,
)
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.core.rotation import quat_to_euler, wrap_pi
from sitl import simulate

MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(not os.access(MAVPROXY, os.X_OK), reason=f"MAVProxy not installed at {MAVPROXY}"),
]
SEED = 4
SPEED = 2.0
DURATION_S = 40.0
REQUEST_MESSAGE = mavlink2.MAV_CMD_REQUEST_MESSAGE
ARM_DISARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM


def test_our_attitude_reaches_the_gcs_through_mavproxy_and_its_traffic_does_not_disturb_us(
    start_service: Callable[..., ServiceProcess], tmp_path: Path
) -> None:
    run = simulate("maneuver", seed=SEED, duration_s=DURATION_S)
    p_sitl, p_svc_out, p_svc_in, p_gcs = (free_udp_port() for _ in range(4))
    gcs = Gcs(p_gcs)
    service = start_service(
        "--input",
        f"udpin:{HOST}:{p_svc_in}",
        "--out",
        f"udpout:{HOST}:{p_svc_out}",
        "--set",
        "system_id=1",
        *site_overrides(run),
    )
    mp_log = open(tmp_path / "mavproxy.log", "wb")  # noqa: SIM115 - handed to the child
    mavproxy = subprocess.Popen(
        [
            MAVPROXY,
            f"--master=udpin:{HOST}:{p_sitl}",
            f"--master=udpin:{HOST}:{p_svc_out}",
            f"--out=udpout:{HOST}:{p_svc_in}",
            f"--out=udpout:{HOST}:{p_gcs}",
            "--non-interactive",
            "--no-state",
            "--default-modules=link,param,ftp,misc,cmdlong",
            "--cmd=set link 2; set mavfwd_link 2",
        ],
        stdout=mp_log,
        stderr=subprocess.STDOUT,
        cwd=tmp_path,  # whatever it writes stays in the test's directory
    )
    feeder = None
    try:
        # GIVEN MAVProxy forwarding the service's heartbeat to the ground station
        assert gcs.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 200), (
            "no heartbeat of ours through MAVProxy"
        )
        # WHEN the SITL streams the autopilot's MAVLink into MAVProxy
        feeder = start_feeder(p_sitl, duration_s=DURATION_S, speed=SPEED, seed=SEED)
        gcs.pump(6.0)
        # AND the ground station, like any GCS, sends heartbeats and commands, through MAVProxy
        hb = gcs.sender.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.send(hb)
        t_cmd = time.monotonic()
        gcs.send(command_long(gcs, REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS))
        gcs.send(command_long(gcs, ARM_DISARM, 1, target=(1, 1)))  # for the autopilot, not us
        for _ in range(8):
            gcs.pump(0.5)
            gcs.send(hb)
        assert service.alive(), service.log_text()[-3000:]
        assert mavproxy.poll() is None, (tmp_path / "mavproxy.log").read_text()[-3000:]
    finally:
        if feeder is not None:
            stop_process(feeder)
        stop_process(mavproxy)  # rc 1 on SIGTERM is MAVProxy's normal
        mp_log.close()
        gcs.close()

    # THEN our ATTITUDE_QUATERNION arrived at the ground station through MAVProxy, from component 200,
    # at our 50 Hz of sample time, finite and unit-norm
    quats = [m for m in gcs.of("ATTITUDE_QUATERNION") if m.get_srcComponent() == 200]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in gcs.of("ATTITUDE_QUATERNION")} == {(1, 200)}
    assert len(quats) > 0.6 * 50 * SPEED * 8.0, f"only {len(quats)} ATTITUDE_QUATERNION in ~10 s"
    t_ms = np.array([m.time_boot_ms for m in quats])
    assert np.all(np.diff(t_ms) > 0)
    span = (t_ms[-1] - t_ms[0]) / 1000.0
    assert (len(quats) - 1) / span == pytest.approx(50.0, rel=0.1)
    q = np.array([[m.q1, m.q2, m.q3, m.q4] for m in quats])
    assert np.isfinite(q).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    # AND correct: roll and pitch follow the SITL truth once aligned
    for m, qi, ti in zip(quats, q, t_ms / 1000.0, strict=True):
        if ti > 5.0:
            k = int(np.clip(np.searchsorted(run.truth.t_s, ti - 1e-4), 0, len(run.truth.t_s) - 1))
            pairs = zip(quat_to_euler(tuple(qi)), run.truth.euler_rad[k], strict=True)
            err = [math.degrees(wrap_pi(a - b)) for a, b in pairs]
            assert abs(err[0]) < 3.0 and abs(err[1]) < 3.0, (ti, err, m)
    # AND the autopilot's own stream is routed alongside ours
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in gcs.of("RAW_IMU")} == {(1, 1)}
    ours = {m.get_type() for m in gcs.received if m.get_srcComponent() == 200}
    assert {"ATTITUDE", "ALTITUDE", "SYS_STATUS"} <= ours

    # AND the ground station's command to us was answered through MAVProxy; the one for the autopilot was not
    acks = [m for m in gcs.of("COMMAND_ACK", since=t_cmd) if m.get_srcComponent() == 200]
    by_cmd = {a.command: a for a in acks}
    ack = by_cmd.get(REQUEST_MESSAGE)
    assert ack is not None, f"no COMMAND_ACK through MAVProxy; got {[str(a) for a in acks]}"
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert ARM_DISARM not in by_cmd
    assert [m for m in gcs.of("ESTIMATOR_STATUS", since=t_cmd) if m.get_srcComponent() == 200]

    # AND the service stayed up through MAVProxy's traffic and its own echo, lost and rejected nothing
    assert service.alive(), service.log_text()[-3000:]
    assert service.stop() == 0
    final = service.final_counters()
    c, est, ing = final["counters"], final["estimator"], final["ingest"]
    assert c.get("internal_errors", 0) == 0 and c["rx_bad_data"] == 0, c
    assert c["commands_for_us"] >= 1 and c["commands_not_for_us"] >= 1, c
    assert ing["ignored_type"] > 0  # MAVProxy's requests, heartbeats and our own echoed outputs
    assert est["imu_accepted"] == ing["imu"] > 0.9 * 200 * SPEED * 8.0, (est, ing)
    assert est["imu_rejected_time"] == est["imu_rejected_range"] == est["imu_rejected_nonfinite"] == 0
    assert c["tx_nonfinite_skipped"] == 0
    assert "Detected vehicle 1:200" in (tmp_path / "mavproxy.log").read_text()
