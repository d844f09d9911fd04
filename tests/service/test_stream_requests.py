"""The service asks the autopilot for its input streams (mav_ahrs/io/stream_requests.py).

GIVEN a pymavlink autopilot on loopback UDP that sends only HEARTBEAT until it is asked for more
WHEN `mav-ahrs run` starts (or the autopilot reboots)
THEN the service asks with SET_MESSAGE_INTERVAL (or REQUEST_DATA_STREAM when that is not answered),
the autopilot starts streaming, and one log line gives the rates, with what to set on the autopilot
when it will not send them.
"""

from __future__ import annotations

import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import HOST, ServiceProcess, free_udp_port, stop_process
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import ConfigError, StreamsConfig, load_config
from mav_ahrs.io.mavlink.decode import IngestConfig
from mav_ahrs.io.stream_requests import StreamRequester, wanted_streams

ID = {name: int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")) for name in (
    "RAW_IMU", "SCALED_PRESSURE", "GPS_RAW_INT", "ATTITUDE", "VFR_HUD", "SYSTEM_TIME")}  # fmt: skip
GROUPS = {
    mavlink2.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_IMU", "SCALED_PRESSURE"),
    mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: ("GPS_RAW_INT",),
    mavlink2.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink2.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink2.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME",),
}


class AskedAutopilot(threading.Thread):
    """An autopilot that sends HEARTBEAT (1 Hz) and nothing else until asked.

    ``commands``: "accept" (SET_MESSAGE_INTERVAL applied and ACKed), "deny" (ACK DENIED), "ignore"
    (no ACK: an old firmware or a one-way link). ``data_streams``: whether REQUEST_DATA_STREAM works.
    """

    def __init__(self, port: int, commands: str, data_streams: bool, autopilot: int = 3) -> None:
        super().__init__(daemon=True)
        self.addr = (HOST, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.settimeout(0.002)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.commands, self.data_streams, self.autopilot = commands, data_streams, autopilot
        self.lock = threading.Lock()
        self.intervals_s: dict[str, float] = {}  # what it streams now
        self.requests: list[tuple[float, Any]] = []  # (monotonic, message) of every request received
        self.sent: dict[str, int] = {}
        self.boot = time.monotonic()
        self.silent_until = 0.0
        self.stopped = threading.Event()

    def reboot(self, silence_s: float) -> None:
        """Power-cycle: silent for ``silence_s``, then back with its boot clock and its streams reset."""
        with self.lock:
            self.silent_until = time.monotonic() + silence_s
            self.intervals_s.clear()
            self.boot = self.silent_until

    def of(self, mtype: str, command: int | None = None) -> list[Any]:
        with self.lock:
            return [
                m
                for _, m in self.requests
                if m.get_type() == mtype and (command is None or m.command == command)
            ]

    def _send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) % 256
        name = msg.get_type()
        self.sent[name] = self.sent.get(name, 0) + 1

    def _on_request(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype not in ("COMMAND_LONG", "REQUEST_DATA_STREAM") or msg.target_system != 1:
            return
        with self.lock:
            self.requests.append((time.monotonic(), msg))
        if mtype == "COMMAND_LONG" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            if self.commands == "ignore":
                return
            ok = self.commands == "accept"
            name = next((n for n, i in ID.items() if i == int(msg.param1)), None)
            if ok and name is not None:
                with self.lock:
                    self.intervals_s[name] = msg.param2 * 1e-6
            result = mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_DENIED
            ack = self.mav.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
            self._send(ack)
        elif mtype == "REQUEST_DATA_STREAM" and self.data_streams and msg.start_stop:
            with self.lock:
                for name in GROUPS.get(msg.req_stream_id, ()):
                    self.intervals_s[name] = 1.0 / msg.req_message_rate

    def _message(self, name: str, t: float) -> Any:
        ms = int(t * 1000) & 0xFFFFFFFF
        if name == "RAW_IMU":
            n = int(t * 1e6) % 3 - 1  # one LSB of motion: nothing looks held
            return self.mav.raw_imu_encode(int(t * 1e6), n, 0, -1000, n, 0, 0, 230 + n, 52, -530, 0, 2500)
        if name == "SCALED_PRESSURE":
            return self.mav.scaled_pressure_encode(ms, 1013.25 + 0.01 * math.sin(t), 0.0, 2500)
        if name == "GPS_RAW_INT":
            return self.mav.gps_raw_int_encode(
                int(t * 1e6), 3, 473977420, 85455940, 430000, 80, 120, 0, 0, 12
            )
        if name == "ATTITUDE":
            return self.mav.attitude_encode(ms, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
        return self.mav.system_time_encode(int(time.time() * 1e6), ms)

    def run(self) -> None:
        next_hb = time.monotonic()
        due: dict[str, float] = {}
        while not self.stopped.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
                for msg in self.parser.parse_buffer(data) or []:
                    self._on_request(msg)
            except (TimeoutError, BlockingIOError):
                pass
            except OSError:
                return
            now = time.monotonic()
            with self.lock:
                if now < self.silent_until:
                    due.clear()
                    continue
                streams = dict(self.intervals_s)
                t = now - self.boot
            if now >= next_hb:
                next_hb = now + 1.0
                self._send(
                    self.mav.heartbeat_encode(
                        mavlink2.MAV_TYPE_QUADROTOR, self.autopilot, 0, 0, mavlink2.MAV_STATE_STANDBY
                    )
                )
            for name, interval in streams.items():
                nxt = due.get(name, now)
                if now >= nxt:
                    self._send(self._message(name, t))
                    due[name] = nxt + interval if nxt + interval > now - 0.5 else now + interval

    def stop(self) -> None:
        self.stopped.set()
        self.join(5.0)
        self.sock.close()


def _run_service(start_service: Callable[..., ServiceProcess], port: int, *extra: str) -> ServiceProcess:
    return start_service(
        "--input", f"udpin:{HOST}:{port}",
        "--out", f"udpout:{HOST}:{free_udp_port()}",
        "--set", "streams.imu_hz=100",
        "--set", "streams.check_after_s=2",
        "--set", "faults.db=none",
        "--set", "params_file=none",
        *extra,
    )  # fmt: skip


def _wait_for(svc: ServiceProcess, pattern: str, timeout_s: float = 30.0, count: int = 1) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        lines = [ln for ln in svc.log_text().splitlines() if re.search(pattern, ln)]
        if len(lines) >= count:
            return lines
        assert svc.alive(), svc.log_text()[-3000:]
        time.sleep(0.1)
    raise AssertionError(f"no {count} x {pattern!r} in the log:\n{svc.log_text()[-3000:]}")


@pytest.fixture
def autopilot() -> Any:
    made: list[AskedAutopilot] = []

    def make(port: int, commands: str, data_streams: bool, autopilot: int = 3) -> AskedAutopilot:
        ap = AskedAutopilot(port, commands, data_streams, autopilot)
        made.append(ap)
        ap.start()
        return ap

    yield make
    for ap in made:
        ap.stop()


def test_set_message_interval_is_sent_and_the_autopilot_starts_streaming(
    start_service: Callable[..., ServiceProcess], autopilot: Any
) -> None:
    port = free_udp_port()
    svc = _run_service(start_service, port)
    svc.wait_up()
    ap = autopilot(port, "accept", data_streams=False)
    line = _wait_for(svc, r"autopilot streams")[0]
    # Every input message was asked for, at the configured rate, of the autopilot's own component.
    asked = {int(m.param1): m.param2 for m in ap.of("COMMAND_LONG", mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert asked[ID["RAW_IMU"]] == pytest.approx(10_000.0)  # 100 Hz in microseconds
    assert asked[ID["SCALED_PRESSURE"]] == pytest.approx(40_000.0)  # baro_hz 25
    assert asked[ID["GPS_RAW_INT"]] == pytest.approx(200_000.0)
    assert asked[ID["ATTITUDE"]] == pytest.approx(100_000.0)
    assert ID["SYSTEM_TIME"] in asked
    assert not ap.of("REQUEST_DATA_STREAM"), "every command was accepted: no fallback"
    assert "autopilot streams ok (SET_MESSAGE_INTERVAL accepted 6/6)" in line, line
    rate = float(re.search(r"RAW_IMU (\d+) Hz", line).group(1))  # type: ignore[union-attr]
    assert 80 <= rate <= 120, line
    assert svc.stop() == 0
    counters = svc.final_counters()
    assert counters["counters"]["stream_requests"] == 6
    assert counters["ingest"]["imu"] > 100  # the samples reached the estimator


def test_no_ack_falls_back_to_request_data_stream(
    start_service: Callable[..., ServiceProcess], autopilot: Any
) -> None:
    port = free_udp_port()
    svc = _run_service(start_service, port, "--set", "streams.ack_timeout_s=0.3")
    svc.wait_up()
    ap = autopilot(port, "ignore", data_streams=True)
    line = _wait_for(svc, r"autopilot streams")[0]
    # One command sent twice (confirmation 0 then 1) and no more: nothing answers commands here.
    cmds = ap.of("COMMAND_LONG", mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert [(int(m.param1), m.confirmation) for m in cmds] == [(ID["RAW_IMU"], 0), (ID["RAW_IMU"], 1)]
    groups = {m.req_stream_id: m.req_message_rate for m in ap.of("REQUEST_DATA_STREAM")}
    assert groups == {
        mavlink2.MAV_DATA_STREAM_RAW_SENSORS: 100,
        mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: 5,
        mavlink2.MAV_DATA_STREAM_EXTRA1: 10,
        mavlink2.MAV_DATA_STREAM_EXTRA2: 10,
        mavlink2.MAV_DATA_STREAM_EXTRA3: 1,
    }
    assert "autopilot streams ok" in line, line
    assert "REQUEST_DATA_STREAM RAW_SENS+EXT_STAT+EXTRA1+EXTRA2+EXTRA3" in line, line
    assert "unanswered: 6" in line, line
    assert "WARNING" not in line


def test_refused_everywhere_says_what_to_set_on_px4(
    start_service: Callable[..., ServiceProcess], autopilot: Any
) -> None:
    port = free_udp_port()
    svc = _run_service(start_service, port)
    svc.wait_up()
    ap = autopilot(port, "deny", data_streams=False, autopilot=mavlink2.MAV_AUTOPILOT_PX4)
    line = _wait_for(svc, r"autopilot streams")[0]
    assert len(ap.of("COMMAND_LONG", mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)) == 6  # each answered: DENIED
    assert "WARNING" in line and "short of what the estimator needs" in line, line
    assert "refused: DENIED" in line and "RAW_IMU 0/100 Hz" in line and "SCALED_PRESSURE 0/25 Hz" in line
    assert "mavlink stream -d /dev/ttySx -s RAW_IMU -r 100" in line, line
    assert 'ingest.imu_message = "HIGHRES_IMU"' in line  # PX4's own IMU message
    assert "SRn_RAW_SENS" not in line  # a PX4 HEARTBEAT: no ArduPilot advice
    assert "docs/autopilot.md" in line


def test_ardupilot_advice_when_nothing_works(
    start_service: Callable[..., ServiceProcess], autopilot: Any
) -> None:
    port = free_udp_port()
    svc = _run_service(start_service, port, "--set", "streams.ack_timeout_s=0.3")
    svc.wait_up()
    autopilot(port, "ignore", data_streams=False)
    line = _wait_for(svc, r"autopilot streams")[0]
    assert "SERIALn_PROTOCOL=2" in line and "SRn_RAW_SENS=50 for RAW_IMU+SCALED_PRESSURE" in line, line
    assert "mavlink stream" not in line


def test_asks_again_after_the_autopilot_reboots(
    start_service: Callable[..., ServiceProcess], autopilot: Any
) -> None:
    port = free_udp_port()
    svc = _run_service(start_service, port)
    svc.wait_up()
    ap = autopilot(port, "accept", data_streams=False)
    _wait_for(svc, r"autopilot streams ok")
    n_before = len(ap.of("COMMAND_LONG"))
    imu_before = ap.sent.get("RAW_IMU", 0)
    assert imu_before > 0
    ap.reboot(silence_s=4.0)
    time.sleep(4.5)
    assert not ap.intervals_s or len(ap.of("COMMAND_LONG")) > n_before  # reset by the reboot...
    _wait_for(svc, r"back after \d+\.\d s of silence: asking for its streams again")
    lines = _wait_for(svc, r"autopilot streams ok", count=2)  # ...and asked for again
    assert len(ap.of("COMMAND_LONG")) == 2 * n_before
    assert ap.intervals_s.get("RAW_IMU") == pytest.approx(0.01)
    assert "accepted 6/6" in lines[1]


def test_request_streams_off_sends_nothing(
    start_service: Callable[..., ServiceProcess], autopilot: Any
) -> None:
    port = free_udp_port()
    svc = _run_service(start_service, port, "--set", "streams.request=false")
    svc.wait_up()
    ap = autopilot(port, "accept", data_streams=True)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not ap.requests:
        time.sleep(0.1)
    assert ap.requests == []
    assert svc.stop() == 0
    assert svc.final_counters()["counters"]["stream_requests"] == 0


# ------------------------------------------------------------------ the pure parts
def test_wanted_streams_follow_the_ingest_config() -> None:
    px4 = IngestConfig(imu_message="HIGHRES_IMU", baro_message="HIGHRES_IMU")
    names = [(w.name, w.hz, w.required) for w in wanted_streams(StreamsConfig(imu_hz=250), px4)]
    assert names == [
        ("HIGHRES_IMU", 250.0, True),  # IMU, mag and baro in one message: asked for once
        ("GPS_RAW_INT", 5.0, False),
        ("ATTITUDE", 10.0, False),
        ("VFR_HUD", 10.0, False),  # a fixed-wing's airspeed: asked for, never judged
        ("SYSTEM_TIME", 1.0, False),
    ]
    two = wanted_streams(
        StreamsConfig(gps_hz=0, attitude_hz=0, airspeed_hz=0), IngestConfig(mag_message="SCALED_IMU2")
    )
    assert [w.name for w in two] == ["RAW_IMU", "SCALED_IMU2", "SCALED_PRESSURE", "SYSTEM_TIME"]


def test_requester_waits_for_an_autopilot_heartbeat() -> None:
    r = StreamRequester(StreamsConfig(), IngestConfig(), started_s=0.0)
    assert r.poll(1.0) == []
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    hb = gcs.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb.pack(gcs)
    r.observe(hb, 1.5)  # a ground station's heartbeat is nobody to ask
    assert r.poll(2.0) == [] and r.state == "waiting"
    ap = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    hb = ap.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
    hb.pack(ap)
    r.observe(hb, 3.0)
    (cmd,) = r.poll(3.1)
    assert (cmd.target_system, cmd.target_component, cmd.command) == (
        7,
        1,
        mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
    )
    assert r.poll(3.2) == []  # waiting for its ACK
    (again,) = r.poll(4.2)  # ack_timeout_s 1: once more, confirmation 1
    assert again.confirmation == 1 and again.param1 == cmd.param1


@pytest.mark.parametrize(
    "key", ["streams.imu_hz=0", "streams.imu_hz=5000", "streams.gps_hz=-1", "streams.check_after_s=0"]
)
def test_stream_config_bounds(key: str) -> None:
    with pytest.raises(ConfigError, match=key.partition("=")[0]):
        load_config(None, [key])


def test_streams_that_stop_after_an_ok_verdict_are_asked_for_again(caplog: pytest.LogCaptureFixture) -> None:
    """A router or GCS resetting the rates later (MAVProxy's periodic REQUEST_DATA_STREAM): asked again."""
    cfg = StreamsConfig(imu_hz=100, baro_hz=20, gps_hz=0, attitude_hz=0, airspeed_hz=0, check_after_s=2)
    r = StreamRequester(cfg, IngestConfig(), started_s=0.0)
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def msg(m: Any) -> Any:
        m.pack(ap)
        return m

    hb = msg(ap.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0))
    imu = msg(ap.raw_imu_encode(0, 0, 0, -1000, 0, 0, 0, 230, 52, -530, 0, 2500))
    baro = msg(ap.scaled_pressure_encode(0, 1013.0, 0.0, 2500))
    sent: list[tuple[float, Any]] = []
    t, imu_on = 0.0, True
    caplog.set_level("INFO", logger="mav_ahrs.streams")

    def tick() -> None:
        nonlocal t
        t = round(t + 0.1, 3)
        if t % 1.0 < 0.05:
            r.observe(hb, t)
        for _ in range(10 if imu_on else 0):
            r.observe(imu, t)
        for _ in range(2):  # 20 Hz
            r.observe(baro, t)
        for m in r.poll(t):
            sent.append((t, m))
            if m.get_type() == "COMMAND_LONG":  # the autopilot accepts at once
                ack = ap.command_ack_encode(m.command, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, 1, 200)
                r.observe(msg(ack), t)

    while r.state != "watching" and t < 20:
        tick()
    assert r.result is not None and r.result.startswith("autopilot streams ok"), r.result
    assert r.rates_hz["RAW_IMU"] == pytest.approx(100, rel=0.1)
    first_round = len(sent)
    assert first_round == 3  # RAW_IMU (with the mag), SCALED_PRESSURE, SYSTEM_TIME
    imu_on = False
    stopped = t
    while r.rounds < 2 and t < stopped + 60:
        tick()
    assert r.rounds == 2, "asked for again once the IMU stopped"
    assert 30.0 - 5 <= t - stopped <= 30.0 + 2 * cfg.check_after_s + 1  # not before REASK_MIN_S of the round
    assert "autopilot streams dropped after they were set (RAW_IMU 0/100 Hz)" in caplog.text
    tick()
    assert len(sent) > first_round and sent[-1][1].param1 == mavlink2.MAVLINK_MSG_ID_RAW_IMU


MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")


@pytest.mark.skipif(not os.access(MAVPROXY, os.X_OK), reason="MAVProxy not installed (scripts/setup)")
def test_stream_requests_through_mavproxy_as_the_router(
    start_service: Callable[..., ServiceProcess], autopilot: Any, tmp_path: Path
) -> None:
    """The wiring of docs/autopilot.md: autopilot -> MAVProxy (master 1) -> the service's input; the
    service's requests go back through MAVProxy to the autopilot, and its ACKs forward to us."""
    p_ap, p_svc_in, p_svc_out, p_gcs = (free_udp_port() for _ in range(4))
    svc = start_service(
        "--input", f"udpin:{HOST}:{p_svc_in}",
        "--out", f"udpout:{HOST}:{p_svc_out}",
        "--set", "streams.imu_hz=100",
        "--set", "streams.check_after_s=2",
        "--set", "faults.db=none",
        "--set", "params_file=none",
    )  # fmt: skip
    svc.wait_up()
    with open(tmp_path / "mavproxy.log", "wb") as mp_log:
        mavproxy = subprocess.Popen(
            [
                MAVPROXY,
                f"--master=udpin:{HOST}:{p_ap}",
                f"--master=udpin:{HOST}:{p_svc_out}",
                f"--out=udpout:{HOST}:{p_svc_in}",
                f"--out=udpout:{HOST}:{p_gcs}",
                "--streamrate=-1",  # MAVProxy must not reset the rates we ask for
                "--non-interactive",
                "--no-state",
                "--default-modules=link",
            ],
            stdout=mp_log, stderr=subprocess.STDOUT, cwd=tmp_path,
        )  # fmt: skip
    try:
        ap = autopilot(p_ap, "accept", data_streams=False)
        line = _wait_for(svc, r"autopilot streams", timeout_s=60.0)[0]
        ours = [m for m in ap.of("COMMAND_LONG") if m.get_srcComponent() == 200]
        assert {int(m.param1) for m in ours} >= {ID["RAW_IMU"], ID["SCALED_PRESSURE"]}, ours
        assert not [m for m in ap.of("REQUEST_DATA_STREAM") if m.get_srcComponent() != 200]  # --streamrate=-1
        assert "autopilot streams ok (SET_MESSAGE_INTERVAL accepted 6/6)" in line, line
        assert mavproxy.poll() is None, (tmp_path / "mavproxy.log").read_text()[-3000:]
    finally:
        stop_process(mavproxy)
