"""Factory recording (``mav-ahrs run --record FILE``): every frame received on the input link, as a .tlog,
in factory mode only. End to end: the SITL feeder -> ``mav-ahrs run`` -> a GCS socket; the tlog read
back with pymavlink's mavutil and with our replay."""

from __future__ import annotations

import json
import struct
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from conftest import HOST, Gcs, free_udp_port, start_feeder, stop_process

from mav_ahrs.health.faultlog import FaultLog
from mav_ahrs.io.samples import ImuSample
from mav_ahrs.replay.engine import iter_items
from mav_ahrs.service.tlog_recorder import TlogRecorder

KEY_HEX = bytes(range(32)).hex()
DURATION_S = 7.0  # all on the ground: a short SITL run arms only in its last HEARTBEAT (t = duration)
IMU_HZ = 200


def _run(
    start_service: Callable[..., Any], tmp_path: Path, *args: str, duration_s: float = DURATION_S
) -> tuple[Any, Gcs, Path]:
    p_in, p_gcs = free_udp_port(), free_udp_port()
    gcs = Gcs(p_gcs)
    db = tmp_path / "faults.sqlite"
    svc = start_service(
        "--input",
        f"udpin:{HOST}:{p_in}",
        "--out",
        f"udpout:{HOST}:{p_gcs}",
        "--set",
        f"faults.db={json.dumps(str(db))}",
        "--set",
        f"params_file={json.dumps(str(tmp_path / 'params.json'))}",
        *args,
    )
    svc.wait_up()  # its port is bound (no fixed sleep: a loaded machine may take longer)
    feeder = start_feeder(p_in, duration_s=duration_s, speed=4.0)
    try:
        end = time.monotonic() + duration_s / 4.0 + 120.0  # the feeder ends first; a loaded machine is slow
        while feeder.poll() is None and time.monotonic() < end:
            gcs.pump(0.1)
        gcs.pump(0.5)
    finally:
        stop_process(feeder)
        gcs.close()
    assert svc.stop() == 0, svc.log_text()[-3000:]
    return svc, gcs, db


def _records(path: Path) -> list[tuple[int, bytes]]:
    """Split a tlog by hand: 8-byte big-endian us timestamp, then one MAVLink 2 frame."""
    data = path.read_bytes()
    out, i = [], 0
    while i < len(data):
        (stamp,) = struct.unpack(">Q", data[i : i + 8])
        assert data[i + 8] == 0xFD
        n = 10 + data[i + 9] + 2 + (13 if data[i + 10] & 1 else 0)
        out.append((stamp, data[i + 8 : i + 8 + n]))
        i += 8 + n
    return out


def test_factory_mode_records_a_tlog_that_replays(tmp_path: Path, start_service: Callable[..., Any]) -> None:
    # GIVEN the service asked for factory mode with a key, recording; the SITL feeder as the autopilot
    tlog = tmp_path / "factory.tlog"
    t0 = time.time()
    svc, gcs, _db = _run(
        start_service, tmp_path, "--factory", "--set", f"factory_key_hex={KEY_HEX}", "--record", str(tlog)
    )
    # THEN it was in factory mode, and said that it records
    assert 1 in {m.custom_mode for m in gcs.of("HEARTBEAT")}
    assert "AHRS: recording tlog (factory mode)" in [m.text for m in gcs.of("STATUSTEXT")]
    # AND every frame received is in the file, power-on included, with wall-clock stamps in order, up
    # to the armed HEARTBEAT at the end that leaves factory mode (after it: that instant's RAW_IMU and
    # SCALED_PRESSURE)
    counters = svc.final_counters()["counters"]
    records = _records(tlog)
    assert len(records) == counters["record_frames"] > 0
    assert counters["rx_messages"] - 2 <= len(records) <= counters["rx_messages"]
    stamps = [s for s, _ in records]
    assert stamps == sorted(stamps) and t0 - 1 < stamps[0] / 1e6 < stamps[-1] / 1e6 < time.time()
    # AND pymavlink reads it as a tlog: the feeder's 200 Hz RAW_IMU for 7 s, and its heartbeats
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog))
    types: Counter[str] = Counter()
    while (msg := conn.recv_match()) is not None:
        types[msg.get_type()] += 1
    conn.close()
    assert 0.95 * DURATION_S * IMU_HZ <= types["RAW_IMU"] <= DURATION_S * IMU_HZ + 1, types
    assert types["HEARTBEAT"] >= DURATION_S - 1 and types["SCALED_PRESSURE"] > 0
    # AND our replay takes it: one IMU sample per RAW_IMU
    imu = sum(isinstance(item, ImuSample) for item in iter_items(tlog))
    assert imu == types["RAW_IMU"]
    assert counters["record_refused"] == 0 and counters["record_errors"] == 0


def test_unsigned_arming_holds_writes_and_the_recording_goes_on(
    tmp_path: Path, start_service: Callable[..., Any]
) -> None:
    # GIVEN a feed that arms at 15 s (the end of the maneuver's ground hold) and goes on to 22 s
    tlog = tmp_path / "armed.tlog"
    svc, gcs, _ = _run(
        start_service,
        tmp_path,
        "--factory",
        "--set",
        f"factory_key_hex={KEY_HEX}",
        "--record",
        str(tlog),
        duration_s=22.0,
    )
    texts = [m.text for m in gcs.of("STATUSTEXT")]
    # THEN the SITL's arming HEARTBEAT is unsigned (anyone can send one): it holds writes but does not
    # end the factory session (issue #9; a signed one does, tests/io/test_signing.py), so the recording
    # goes on to the end
    assert "AHRS: unsigned armed heartbeat: writes held" in texts
    assert "AHRS: factory mode left: vehicle armed" not in texts
    assert gcs.of("HEARTBEAT")[-1].custom_mode == 1
    counters = svc.final_counters()["counters"]
    recorded = len(_records(tlog))
    assert recorded == counters["record_frames"] and counters["factory_arm_unsigned"] == 1
    assert recorded / counters["rx_messages"] > 0.9


def test_normal_mode_refuses_recording(tmp_path: Path, start_service: Callable[..., Any]) -> None:
    tlog = tmp_path / "normal.tlog"
    svc, gcs, db = _run(start_service, tmp_path, "--record", str(tlog))
    assert not tlog.exists()
    assert gcs.of("HEARTBEAT")[-1].custom_mode == 0
    assert "AHRS: record refused (normal mode)" in [m.text for m in gcs.of("STATUSTEXT")]
    counters = svc.final_counters()["counters"]
    assert counters["record_refused"] == 1 and counters["record_frames"] == 0
    with FaultLog(db, readonly=True) as flog:
        rows = flog.query(name="record_refused")
    assert len(rows) == 1 and rows[0]["detail"]["file"] == str(tlog)


def test_an_io_error_stops_the_recording_not_the_service(
    tmp_path: Path, start_service: Callable[..., Any]
) -> None:
    # GIVEN a recording to a device that is always full (every write fails with ENOSPC)
    svc, gcs, db = _run(
        start_service, tmp_path, "--factory", "--set", f"factory_key_hex={KEY_HEX}", "--record", "/dev/full"
    )
    # THEN the recording stopped with a fault event, and the service kept running to the end
    texts = [m.text for m in gcs.of("STATUSTEXT")]
    assert "AHRS: recording stopped: I/O error" in texts, texts
    counters = svc.final_counters()["counters"]
    assert counters["record_errors"] == 1 and counters["internal_errors"] == 0
    with FaultLog(db, readonly=True) as flog:
        rows = flog.query(name="record_io_error")
    assert len(rows) == 1 and "No space left" in rows[0]["detail"]["reason"]
    attitude = gcs.of("ATTITUDE_QUATERNION")
    assert len(attitude) > 0.9 * 50 * (DURATION_S - 2.5)  # outputs to the end of the feed


def test_recorder_buffers_power_on_flushes_and_caps(tmp_path: Path) -> None:
    now = [1000.0]
    path = tmp_path / "cap.tlog"
    rec = TlogRecorder(str(path), max_bytes=10_000, clock=lambda: now[0])
    frame = bytes([0xFD, 9]) + bytes(19)
    for _ in range(10):
        rec.frame(frame)  # power-on: held in memory
    assert not path.exists()
    assert rec.start() and path.stat().st_size == 10 * (8 + len(frame))  # written at once
    rec.frame(frame)
    rec.tick()  # the interval has not passed: still buffered
    assert path.stat().st_size == 10 * 29
    now[0] += 1.0
    rec.tick()
    assert path.stat().st_size == 11 * 29
    for _ in range(400):  # 11.6 kB > the cap
        rec.frame(frame)
    rec.stop("done")
    assert rec.state == "failed" and "size limit" in rec.reason
    assert path.stat().st_size <= 10_000
