"""Serial end to end over a pseudo-terminal pair: the autopilot's stream in, our outputs back, same results.

GIVEN ``mav-ahrs run --input /dev/pts/N,921600 --set output_to_input=true`` (the service opens the slave
side through its asyncio serial transport) and a ground station on UDP that sends heartbeats like any
GCS, WHEN the test writes the SITL's MAVLink stream into the master side in arbitrary pieces (frames split
across reads, as a UART delivers them), THEN our ATTITUDE_QUATERNION comes back over the same serial line
from component 200, finite and unit-norm, and identical to what the service computes from the same bytes
in-process: nothing lost, nothing corrupted, no frame broken by the other link's traffic.
"""

from __future__ import annotations

import math
import os
import pty
import select
import time
import tty
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from conftest import HOST, Gcs, ServiceProcess, free_udp_port, site_overrides
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import load_config
from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.core.rotation import quat_to_euler, wrap_pi
from mav_ahrs.service import Service
from sitl import simulate
from sitl.mavlink_out import encode_run

pytest.importorskip("serial_asyncio_fast", reason="the serial extra (pyserial-asyncio-fast) is not installed")
pytestmark = pytest.mark.timeout(120)
SEED = 2
DURATION_S = 20.0
SPEED = 4.0
PIECE = 37  # bytes per write: not a divisor of any frame length, so frames straddle writes


def test_serial_stream_end_to_end_over_a_pty(start_service: Callable[..., ServiceProcess]) -> None:
    run = simulate("maneuver", seed=SEED, duration_s=DURATION_S)
    packets = list(encode_run(run))
    n_imu = sum(p.msg_id == mavlink2.MAVLINK_MSG_ID_RAW_IMU for p in packets)
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)  # no echo before the service configures the line itself
    device = os.ttyname(slave)
    gcs = Gcs(free_udp_port())
    overrides = ["--set", "system_id=1", "--set", "output_to_input=true", *site_overrides(run)]
    service = start_service("--input", f"{device},921600", "--out", f"udpout:{HOST}:{gcs.port}", *overrides)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    back: list[Any] = []
    bad_back = 0

    def read_back(timeout_s: float) -> None:
        nonlocal bad_back
        ready, _, _ = select.select([master], [], [], timeout_s)
        if ready:
            for msg in parser.parse_buffer(os.read(master, 65536)) or []:
                if msg.get_type() == "BAD_DATA":
                    bad_back += 1
                else:
                    back.append(msg)

    try:
        # GIVEN the service up (its heartbeat comes back over the serial line: the system id is configured)
        deadline = time.monotonic() + 15.0
        while not any(m.get_type() == "HEARTBEAT" for m in back):
            assert time.monotonic() < deadline, f"no heartbeat over serial: {service.log_text()[-2000:]}"
            assert service.alive(), service.log_text()[-3000:]
            read_back(0.1)
        gcs.pump(1.5, until=lambda m: m.get_type() == "HEARTBEAT")
        assert gcs.peer is not None, "no heartbeat at the UDP ground station"
        gcs_hb = gcs.sender.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # WHEN the autopilot's stream goes in at SPEED x real time, in PIECE-byte writes
        t0 = time.monotonic()
        pending = b""
        i = 0
        next_hb = 0.0
        while i < len(packets) or pending:
            now = time.monotonic() - t0
            while i < len(packets) and packets[i].t_s / SPEED <= now:
                pending += packets[i].data
                i += 1
            while len(pending) >= PIECE or (pending and i == len(packets)):
                os.write(master, pending[:PIECE])
                pending = pending[PIECE:]
            if now >= next_hb:
                gcs.send(gcs_hb)  # 20 Hz of GCS heartbeats on the other link, mid-frame on the serial one
                next_hb += 0.05
            read_back(0.001)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            read_back(0.05)
        assert service.alive(), service.log_text()[-3000:]
    finally:
        rc = service.stop()
        os.close(master)
        os.close(slave)
        gcs.close()
    assert rc == 0, service.log_text()[-3000:]

    # THEN our outputs came back over serial from (1, 200), undamaged
    assert bad_back == 0
    quats = [m for m in back if m.get_type() == "ATTITUDE_QUATERNION"]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in quats} == {(1, 200)}
    q = np.array([[m.q1, m.q2, m.q3, m.q4] for m in quats])
    assert np.isfinite(q).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    t_ms = [m.time_boot_ms for m in quats]
    # 50 Hz of sample time over the whole run: every IMU sample arrived, none was lost to a broken frame
    assert len(quats) == pytest.approx(50 * DURATION_S, abs=2)
    assert (len(t_ms) - 1) / ((t_ms[-1] - t_ms[0]) / 1000.0) == pytest.approx(50.0, rel=0.02)
    for qi, ti in zip(q, np.array(t_ms) / 1000.0, strict=True):
        if ti > 5.0:
            k = int(np.clip(np.searchsorted(run.truth.t_s, ti - 1e-4), 0, len(run.truth.t_s) - 1))
            pairs = zip(quat_to_euler(tuple(qi)), run.truth.euler_rad[k], strict=True)
            err = [math.degrees(wrap_pi(a - b)) for a, b in pairs]
            assert abs(err[0]) < 3.0 and abs(err[1]) < 3.0, (ti, err)

    # AND they are exactly what the service computes from the same bytes in-process
    expected: dict[int, tuple[float, ...]] = {}

    def record(out: EstimatorOutput) -> None:
        expected.setdefault(int(out.time_s * 1000.0), tuple(out.quaternion_wxyz))

    reference = Service(load_config(None, [o for o in overrides if o != "--set"]), on_output=record)
    for p in packets:
        reference.feed_bytes(p.data)
    for m, qi in zip(quats, q, strict=True):
        ref = expected.get(m.time_boot_ms)
        assert ref is not None, f"no in-process output at {m.time_boot_ms} ms"
        np.testing.assert_allclose(qi, ref, atol=1e-7)  # float32 on the wire
    assert len(quats) == reference.stats.tx_by_type["ATTITUDE_QUATERNION"]

    # AND the service's own counters agree: every IMU sample fused, no bad data, nothing lost
    final = service.final_counters()
    c, est, ing = final["counters"], final["estimator"], final["ingest"]
    assert c["rx_bad_data"] == 0, c
    assert c.get("rx_seq_lost", 0) == 0, c
    assert ing["imu"] == est["imu_accepted"] == n_imu, (ing, est)
    assert c.get("internal_errors", 0) == 0
