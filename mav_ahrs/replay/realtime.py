"""``--realtime``: re-broadcast a log and our estimate on UDP at the log's own pace.

A .tlog's original packets go out unchanged (so a ground station sees the vehicle as it flew), paced
by their autopilot timestamps; interleaved with them go our HEARTBEAT (1 Hz, MAV_TYPE_ONBOARD_CONTROLLER
as the service sends it), ATTITUDE_QUATERNION and ATTITUDE at the recording rate, ALTITUDE and
ESTIMATOR_STATUS at 5 Hz, from the vehicle's system id and MAV_COMP_ID_IMU (200). For .bin and .ulg
only our messages are sent (paced by sample time). ``speed`` is x real time; 0 sends as fast as it can.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.io.logs import detect_format
from mav_ahrs.io.logs.records import Item
from mav_ahrs.io.mavlink.encode import SYSTEM_STATUS_FOR, NonFiniteOutput, OutputEncoder
from mav_ahrs.io.samples import ImuSample
from mav_ahrs.replay.engine import replay_log
from mav_ahrs.replay.fleet import Settings


@dataclass
class BroadcastStats:
    log: str
    sent_log_packets: int = 0
    sent_estimates: int = 0
    skipped_nonfinite: int = 0
    duration_s: float = 0.0
    wall_s: float = 0.0

    def __str__(self) -> str:
        return (
            f"{Path(self.log).name}: re-broadcast {self.sent_log_packets} log packets and "
            f"{self.sent_estimates} estimate messages over {self.duration_s:.1f} s of log "
            f"in {self.wall_s:.1f} s"
        )


def _parse(target: str) -> tuple[str, int]:
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"--udp: expected HOST:PORT, got {target!r}")
    return host or "127.0.0.1", int(port)


class _Pacer:
    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.t0_log: float | None = None
        self.t0_wall = 0.0

    def wait(self, t_log: float) -> None:
        if self.speed <= 0:
            return
        if self.t0_log is None or t_log < self.t0_log - 1.0:  # start, or an autopilot reboot
            self.t0_log, self.t0_wall = t_log, time.monotonic()
            return
        delay = self.t0_wall + (t_log - self.t0_log) / self.speed - time.monotonic()
        if delay > 0.0005:
            time.sleep(delay)


def rebroadcast(
    log: str,
    udp: str,
    speed: float,
    settings: Settings,
    quiet: bool = False,
    sock: socket.socket | None = None,
) -> BroadcastStats:
    addr = _parse(udp)
    own = sock is None
    s = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stats = BroadcastStats(log)
    pacer = _Pacer(speed)
    enc = OutputEncoder(1)
    next_slow = [0.0]
    next_hb = [0.0]
    t_first: list[float] = []

    def send(data: bytes) -> None:
        try:
            s.sendto(data, addr)
        except OSError:  # nobody listening (ICMP unreachable): keep going, like an autopilot
            pass

    def on_message(wall_us: int, msg: Any) -> None:
        t = getattr(msg, "time_boot_ms", None)
        if t is not None:
            pacer.wait(t * 1e-3)
        elif msg.get_type() in ("RAW_IMU", "HIGHRES_IMU"):
            pacer.wait(msg.time_usec * 1e-6)
        if msg.get_type() == "HEARTBEAT" and msg.autopilot != 8 and msg.type != 6:
            enc.system_id = msg.get_srcSystem()
        send(bytes(msg.get_msgbuf()))
        stats.sent_log_packets += 1

    is_tlog = detect_format(log) == "tlog"

    def tap(item: Item) -> None:
        if not is_tlog and isinstance(item, ImuSample):  # a tlog is paced by its messages instead
            pacer.wait(item.t_s)

    def on_output(out: EstimatorOutput) -> None:
        t = out.time_s
        if not t_first:
            t_first.append(t)
        ms, us = int(t * 1000) & 0xFFFFFFFF, int(t * 1e6)
        try:
            msgs = [enc.attitude_quaternion(out, ms), enc.attitude(out, ms)]
            if t >= next_slow[0]:
                next_slow[0] = t + 0.2
                msgs += [enc.altitude(out, us), enc.estimator_status(out, us)]
            if t >= next_hb[0]:
                next_hb[0] = t + 1.0
                msgs.append(enc.heartbeat(SYSTEM_STATUS_FOR(out.flags)))
        except NonFiniteOutput:
            stats.skipped_nonfinite += 1
            return
        for m in msgs:
            send(m)
        stats.sent_estimates += len(msgs)

    wall0 = time.monotonic()
    try:
        result = replay_log(log, settings.options(), tap=tap, on_output=on_output, on_message=on_message)
    finally:
        if own:
            s.close()
    stats.duration_s = result.t_end_s - result.t0_s
    stats.wall_s = time.monotonic() - wall0
    if not quiet and not result.verdict.ok:
        print(f"{Path(log).name}: {result.verdict.reason}")
    return stats
