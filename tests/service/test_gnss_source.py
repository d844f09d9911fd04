"""A switch of GNSS message (GPS_RAW_INT <-> GPS_INPUT) reaches the fault log and the ground station."""

from __future__ import annotations

import time
from typing import Any

from conftest import CaptureLink
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import load_config
from mav_ahrs.io.mavlink.decode import GNSS_SOURCE_TIMEOUT_US
from mav_ahrs.service import Service

LAT_E7, LON_E7 = int(-35.3632e7), int(149.1652e7)


def _raw_imu(mav: Any, t_us: int) -> bytes:
    return bytes(mav.raw_imu_encode(t_us, 0, 0, -1000, 0, 0, 0, 200, 50, -500).pack(mav))


def test_a_gnss_source_switch_is_logged_and_told() -> None:
    service = Service(load_config(None, ["system_id=1"]))
    capture = CaptureLink()
    service._outputs.append(capture)  # type: ignore[arg-type]
    service.bit_text_min_interval_s = 0.0  # the texts' rate limit is on the wall clock; this runs faster
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    companion = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    hb = ap.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
    service.feed_bytes(bytes(hb.pack(ap)))
    # GIVEN the companion's GPS_INPUT in use
    t0 = 1_000_000
    service.feed_bytes(_raw_imu(ap, t0))
    gps_input = companion.gps_input_encode(
        0, 0, 0, 0, 0, 3, LAT_E7, LON_E7, 590.0, 0.8, 1.1, 0.0, 0.0, 0.0, 0.2, 0.9, 1.4, 12
    )
    service.feed_bytes(bytes(gps_input.pack(companion)))
    # WHEN it stops, and the autopilot's GPS_RAW_INT brings a fix after the timeout (the IMU's clock
    # is checked against the wall's: enough of it passes for the stamp's step to be an outage)
    time.sleep(GNSS_SOURCE_TIMEOUT_US * 1e-6 / 1.4)
    service.feed_bytes(_raw_imu(ap, t0 + GNSS_SOURCE_TIMEOUT_US + 5_000))
    raw = ap.gps_raw_int_encode(t0, 3, LAT_E7, LON_E7, 590000, 80, 110, 0, 0, 12)
    service.feed_bytes(bytes(raw.pack(ap)))
    service.input_tick()
    service.send_bit_texts()
    # THEN the switch is a fault-log row, and a STATUSTEXT says so
    (event,) = [e for e in service.take_fault_batch() if e.name == "input_gnss_source_switches"]
    assert (event.detail["count"], event.detail["total"]) == (1, 1)
    assert "AHRS: GNSS source switched" in [t.text for t in capture.of_type("STATUSTEXT")]
