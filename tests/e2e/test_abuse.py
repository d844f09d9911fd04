"""Issue #9 over real loopback UDP: ``mav-ahrs run`` fed by a paced pymavlink autopilot, a pymavlink ground
station on its output, and attackers on its input. Every wait is on a condition with a generous deadline.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from conftest import HOST, Gcs, ServiceProcess, command_long, free_udp_port
from peers import Autopilot, crash_datagram, mav, send_once
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import load_config
from mav_ahrs.service import Service

ATT_Q = "ATTITUDE_QUATERNION"


class Rig:
    def __init__(self, svc: ServiceProcess, gcs: Gcs, port_in: int, ap: Autopilot | None) -> None:
        self.svc, self.gcs, self.port_in, self.ap = svc, gcs, port_in, ap

    def wait(
        self, what: str, until: Callable[[Any], bool], timeout_s: float = 30.0, since: float | None = None
    ) -> Any:
        """The first message for which ``until`` holds: one already received at or after ``since`` (a
        ``time.monotonic()``), else the next to arrive within ``timeout_s``."""
        if since is not None:
            for m, t in zip(self.gcs.received, self.gcs.arrival, strict=True):
                if t >= since and until(m):
                    return m
        found: list[Any] = []

        def hit(m: Any) -> bool:
            if until(m):
                found.append(m)
                return True
            return False

        assert self.gcs.pump(timeout_s, hit), (
            f"no {what} within {timeout_s} s:\n{self.svc.log_text()[-3000:]}"
        )
        return found[0]

    def rate(self, mtype: str, seconds: float) -> float:
        t0 = time.monotonic()
        self.gcs.pump(seconds)
        return len(self.gcs.of(mtype, since=t0)) / seconds

    def counters(self) -> dict[str, dict[str, int]]:
        assert self.svc.stop() == 0, self.svc.log_text()[-3000:]
        assert "Traceback" not in self.svc.log_text(), self.svc.log_text()[-3000:]
        return self.svc.final_counters()


@pytest.fixture
def rig(start_service: Callable[..., ServiceProcess]) -> Iterator[Callable[..., Rig]]:
    made: list[tuple[Gcs, Autopilot | None]] = []

    def make(*args: str, autopilot: bool = True, **ap_kwargs: Any) -> Rig:
        port_in, port_gcs = free_udp_port(), free_udp_port()
        gcs = Gcs(port_gcs)
        svc = start_service("--input", f"udpin:{HOST}:{port_in}", "--out", f"udpout:{HOST}:{port_gcs}", *args)
        ap = Autopilot(port_in, **ap_kwargs) if autopilot else None
        made.append((gcs, ap))
        r = Rig(svc, gcs, port_in, ap)
        if ap is not None:
            ap.start()
            r.wait("an aligned output", lambda m: m.get_type() == ATT_Q)
        return r

    yield make
    for gcs, ap in made:
        if ap is not None:
            ap.stop()
        gcs.close()


def _roll_deg(r: Rig, seconds: float) -> list[float]:
    t0 = time.monotonic()
    r.gcs.pump(seconds)
    return [math.degrees(m.roll) for m in r.gcs.of("ATTITUDE", since=t0)]


# ---------------------------------------------------------------------------- one datagram
def test_one_crash_datagram_does_not_end_the_service(rig: Callable[..., Rig]) -> None:
    r = rig()
    # WHEN the datagram (time_usec = 2**64-1, from the autopilot's ids) arrives, five times
    send_once(r.port_in, [crash_datagram()] * 5)
    # THEN the service lives on and keeps its output rate, on the autopilot's clock
    assert r.rate(ATT_Q, 2.0) > 10.0
    assert r.svc.alive()
    times = [m.time_boot_ms for m in r.gcs.of(ATT_Q)[-10:]]
    assert max(times) < 3_600_000, "an output carries the attacker's timestamp"
    c = r.counters()
    assert c["ingest"]["imu_time_invalid"] >= 5


def test_a_task_body_that_raises_is_counted_logged_once_and_restarted() -> None:
    service = Service(load_config(None, ["system_id=1"]))
    calls = []

    async def body() -> None:
        calls.append(1)
        if len(calls) < 4:
            raise ValueError("boom")

    asyncio.run(service._supervised("test body", body))
    assert len(calls) == 4 and service.stats.counters["internal_errors"] == 3
    events = [e for e in service.take_fault_batch() if e.name == "internal_error"]
    assert len(events) == 1 and "ValueError" in events[0].detail["error"]  # once per kind


# ---------------------------------------------------------------------------- spoofed sensors
def test_hijack_half_a_second_ahead_is_refused_and_reported(rig: Callable[..., Rig]) -> None:
    r = rig()
    assert r.ap is not None
    # GIVEN an attacker with the autopilot's system AND component id, stamping 0.5 s ahead, tilted 30 deg
    attacker = Autopilot(r.port_in, clock_offset_s=0.5, roll_deg=30.0, heartbeat=False, seed=7)
    attacker.boot = r.ap.boot
    # ... and another on the autopilot's system id but component 2, 1 s ahead
    other = Autopilot(r.port_in, component=2, clock_offset_s=1.0, roll_deg=-30.0, heartbeat=False, seed=8)
    other.boot = r.ap.boot
    t_attack = time.monotonic()
    attacker.start()
    other.start()
    try:
        rolls = _roll_deg(r, 4.0)
    finally:
        attacker.stop()
        other.stop()
    # THEN the solution stays on the real (level) autopilot, and the service says so (the STATUSTEXT
    # usually came while the rolls were collected: look there first, then wait for it)
    assert rolls and max(abs(x) for x in rolls) < 5.0, max(rolls, key=abs)
    r.wait(
        "a STATUSTEXT about a second clock",
        lambda m: m.get_type() == "STATUSTEXT" and "clock" in m.text,
        since=t_attack,
    )
    c = r.counters()["ingest"]
    assert c["imu_two_clocks"] >= 1 and c["imu_time_jump"] > 100
    assert c["wrong_component"] > 100


def test_a_second_autopilot_clock_does_not_reset_the_estimator(rig: Callable[..., Rig]) -> None:
    r = rig()
    # GIVEN a second autopilot with the same ids and its own boot clock, 1000 s on
    second = Autopilot(r.port_in, clock_offset_s=1000.0, heartbeat=False, seed=9)
    second.start()
    try:
        rate = r.rate(ATT_Q, 3.0)
    finally:
        second.stop()
    assert rate > 10.0
    c = r.counters()
    assert c["ingest"]["imu_two_clocks"] >= 1 and c["ingest"]["imu_clock_changes"] == 0
    assert c["estimator"].get("time_resets", 0) == 0


def test_a_fake_first_heartbeat_does_not_lock_the_real_autopilot_out(rig: Callable[..., Rig]) -> None:
    # GIVEN no configured system id, and a fake autopilot (system 7) heard first, for 2 s
    r = rig(autopilot=False)
    fake = Autopilot(r.port_in, system=7, heartbeat=True, sensors=True, seed=3)
    fake.start()
    r.gcs.pump(2.0)
    fake.stop()
    # WHEN the real one (system 1) starts
    ap = Autopilot(r.port_in, seed=4)
    r.ap = ap
    ap.start()
    try:
        t0 = time.monotonic()
        # THEN its outputs come within seconds (source silence 2 s + alignment 2 s), from system 1
        r.wait(
            "output after the real autopilot", lambda m: m.get_type() == ATT_Q and m.get_srcSystem() == 1, 20
        )
        assert time.monotonic() - t0 < 15.0
        assert r.rate(ATT_Q, 2.0) > 10.0
    finally:
        ap.stop()
    c = r.counters()["ingest"]
    assert c["source_changes"] >= 1


def test_autopilot_reboot_is_followed(rig: Callable[..., Rig]) -> None:
    r = rig()
    assert r.ap is not None
    r.gcs.pump(1.0)
    r.ap.reboot()  # its clock restarts near zero
    t0 = time.monotonic()
    r.wait("output on the new clock", lambda m: m.get_type() == ATT_Q and m.time_boot_ms < 5000, 20)
    assert time.monotonic() - t0 < 10.0
    c = r.counters()["ingest"]
    assert c["imu_reboots"] == 1 and c["imu_two_clocks"] == 0


# ---------------------------------------------------------------------------- outage
def test_input_outage_is_flagged_within_a_second_and_recovers(rig: Callable[..., Rig]) -> None:
    r = rig()
    assert r.ap is not None
    r.wait("an ACTIVE heartbeat", lambda m: m.get_type() == "HEARTBEAT" and m.system_status == 4)
    r.ap.paused.set()
    t0 = time.monotonic()
    hb = r.wait("a non-ACTIVE heartbeat", lambda m: m.get_type() == "HEARTBEAT" and m.system_status != 4, 10)
    t_hb = time.monotonic() - t0
    ahrs = mavlink2.MAV_SYS_STATUS_AHRS
    r.wait(
        "SYS_STATUS without AHRS health",
        lambda m: m.get_type() == "SYS_STATUS" and not m.onboard_control_sensors_health & ahrs,
        10,
    )
    att = mavlink2.ESTIMATOR_ATTITUDE
    r.wait(
        "ESTIMATOR_STATUS without attitude",
        lambda m: m.get_type() == "ESTIMATOR_STATUS" and not m.flags & att,
        10,
    )
    t_all = time.monotonic() - t0
    print(f"outage flagged: HEARTBEAT after {t_hb:.2f} s, all three after {t_all:.2f} s")
    assert hb.system_status == mavlink2.MAV_STATE_CRITICAL
    assert t_hb < 1.0 + 0.5  # 0.5 s of silence + the 0.1 s poll; slack for a loaded machine
    r.ap.paused.clear()
    r.wait("ACTIVE again", lambda m: m.get_type() == "HEARTBEAT" and m.system_status == 4, 15)
    r.wait(
        "SYS_STATUS healthy again",
        lambda m: m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & ahrs,
        10,
    )
    assert r.counters()["counters"]["input_stale"] == 1


def test_drop_rate_cannot_be_driven_by_interleaved_sequence_numbers(rig: Callable[..., Rig]) -> None:
    r = rig()
    # GIVEN two senders that are not the source, each skipping numbers, interleaved at 200 Hz
    senders = [mav(1, 2), mav(42, 1)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(600):
            m = senders[i % 2]
            m.seq = (i * 37) % 256
            s.sendto(m.heartbeat_encode(6, 8, 0, 0, 0).pack(m), (HOST, r.port_in))
            time.sleep(0.003)
    r.gcs.pump(1.5)
    drop = [m.drop_rate_comm for m in r.gcs.of("SYS_STATUS")[-2:]]
    assert drop and max(drop) < 200, drop  # under 2 % (a loaded loopback may lose a few of ours)


# ---------------------------------------------------------------------------- commands and replies
def test_set_message_interval_from_a_stranger_is_denied(rig: Callable[..., Rig]) -> None:
    r = rig()
    before = r.rate(ATT_Q, 1.0)
    stranger = Gcs(free_udp_port(), src_system=42, src_component=1)
    try:
        off = command_long(stranger, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 31, -1)
        stranger.send(off, (HOST, r.port_in))
        flood = command_long(stranger, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 1, 1)
        stranger.send(flood, (HOST, r.port_in))
        r.wait(
            "the DENIED ack",
            lambda m: m.get_type() == "COMMAND_ACK" and m.result == mavlink2.MAV_RESULT_DENIED,
            10,
        )
        during = r.rate(ATT_Q, 1.5)
        sys_status = r.rate("SYS_STATUS", 2.0)
        assert not stranger.pump(0.3), "the stranger got an answer"
    finally:
        stranger.close()
    assert during > 0.7 * before and sys_status < 3.0
    # a ground station (255) may, but only up to 10 Hz for SYS_STATUS
    gcs_cmd = command_long(r.gcs, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 1, 1)
    r.gcs.send(gcs_cmd, (HOST, r.port_in))
    r.wait(
        "the ACCEPTED ack",
        lambda m: m.get_type() == "COMMAND_ACK" and m.result == mavlink2.MAV_RESULT_ACCEPTED,
        10,
    )
    assert r.rate("SYS_STATUS", 2.0) < 13.0
    assert r.counters()["counters"]["command_unauthorized"] == 2


def test_param_request_list_is_not_reflected_to_its_sender(rig: Callable[..., Rig]) -> None:
    r = rig("--set", "system_id=1")
    stranger = Gcs(free_udp_port(), src_system=255, src_component=190)
    try:
        req = stranger.sender.param_request_list_encode(1, 0)
        for _ in range(20):
            stranger.send(req, (HOST, r.port_in))
        got = stranger.pump(1.5, lambda m: True)
        assert not got, "PARAM_VALUE reflected to the requester's address"
        r.gcs.pump(1.0)
    finally:
        stranger.close()
    values = r.gcs.of("PARAM_VALUE")
    n_params = values[0].param_count
    assert n_params <= len(values) <= 2 * n_params  # answered on the output, and 20 requests != 20 lists
    assert r.counters()["counters"]["reply_rate_limited"] >= 10


# ---------------------------------------------------------------------------- validity on the wire
def test_a_lost_validity_is_on_the_wire_at_once_not_at_the_next_health_tick() -> None:
    from conftest import CaptureLink
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from mav_ahrs.core.health import HealthFlags
    from mav_ahrs.io.mavlink.encode import ESTIMATOR_ATTITUDE
    from sitl import simulate
    from sitl.mavlink_out import encode_run

    # GIVEN an in-process service (no health task runs: nothing sends ESTIMATOR_STATUS on the wall
    # clock) fed the SITL's stream until its attitude is valid
    run = simulate("static", seed=2, duration_s=40.0)
    site = [f"estimator.{k}={v}" for k, v in (("latitude_deg", run.site.latitude_deg),
                                               ("longitude_deg", run.site.longitude_deg))]  # fmt: skip
    service = Service(load_config(None, ["system_id=1", *site]))
    capture = CaptureLink()
    service._outputs.append(capture)  # type: ignore[arg-type]
    packets = iter(encode_run(run, heartbeat_hz=1.0))
    for p in packets:
        service.feed_bytes(p.data)
        if p.t_s > 15.0 and service.estimator.output().flags & HealthFlags.ATTITUDE_VALID:
            break
    assert service.estimator.output().flags & HealthFlags.ATTITUDE_VALID
    capture.messages.clear()
    # WHEN the gyro goes to +-32767 mrad/s (inside a 2000 deg/s range) for 0.5 s
    parser, sender = mavlink2.MAVLink(None), mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    sign, t_bad = 1, None
    for p in packets:
        data = p.data
        for msg in parser.parse_buffer(p.data) or []:
            if msg.get_type() == "RAW_IMU":
                t_bad = p.t_s if t_bad is None else t_bad
                sign = -sign
                msg.xgyro, msg.ygyro, msg.zgyro = 32767 * sign, -32767 * sign, 32767 * sign
                data = msg.pack(sender)
        service.feed_bytes(data)
        if t_bad is not None and p.t_s > t_bad + 0.5:
            break
    # THEN the attitude is invalid, and an ESTIMATOR_STATUS without the attitude bit and a HEARTBEAT
    # that is no longer ACTIVE went out with it, within the attack, without any health tick
    assert not service.estimator.output().flags & HealthFlags.ATTITUDE_VALID
    status = capture.of_type("ESTIMATOR_STATUS")
    assert status and not status[-1].flags & ESTIMATOR_ATTITUDE, [s.flags for s in status]
    beats = capture.of_type("HEARTBEAT")
    assert beats and beats[-1].system_status != mavlink2.MAV_STATE_ACTIVE
    assert service.stats.counters["validity_pushes"] >= 1
