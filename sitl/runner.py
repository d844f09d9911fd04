"""Deliver an encoded run: real-time (or faster) UDP, and/or a .tlog file; write the truth CSV.

tlog format: each record is an 8-byte big-endian uint64 timestamp (microseconds since the Unix
epoch) followed by the raw MAVLink packet. Timestamps are the simulated send time offset from a
fixed epoch, so the file is byte-for-byte deterministic.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

import numpy as np

from .mavlink_out import Packet
from .simulation import SimulationRun

TLOG_EPOCH_US = int(datetime(2026, 7, 1, tzinfo=UTC).timestamp()) * 1_000_000  # fixed, 2026.5

TRUTH_COLUMNS = (
    "t_s", "qw", "qx", "qy", "qz", "roll_rad", "pitch_rad", "yaw_rad", "lat_rad", "lon_rad", "alt_m",
    "vn", "ve", "vd", "gyro_bias_x", "gyro_bias_y", "gyro_bias_z", "accel_bias_x", "accel_bias_y",
    "accel_bias_z", "temperature_c", "mag_disturbed",
)  # fmt: skip
# Appended only for scenarios that use an opt-in model (``run.new_models``), so older files are unchanged.
TRUTH_EXTRA_COLUMNS = (
    "wind_n", "wind_e", "wind_d", "airspeed_m_s", "throttle", "current_a", "gyro_drift_x", "gyro_drift_y",
    "gyro_drift_z",
)  # fmt: skip


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class TlogWriter:
    def __init__(self, fh: IO[bytes], epoch_us: int = TLOG_EPOCH_US) -> None:
        self.fh = fh
        self.epoch_us = epoch_us
        self.count = 0

    def __call__(self, pkt: Packet) -> None:
        self.fh.write(struct.pack(">Q", self.epoch_us + int(round(pkt.t_s * 1e6))) + pkt.data)
        self.count += 1


class UdpSender:
    """Send each packet when its simulated time comes (``speed`` x real time; 0 = no pacing)."""

    def __init__(self, host: str, port: int, speed: float = 1.0, sock: socket.socket | None = None) -> None:
        self.addr = (host, port)
        self.speed = speed
        self.sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.own_sock = sock is None
        self.t0: float | None = None
        self.count = 0

    def __call__(self, pkt: Packet) -> None:
        if self.speed > 0:
            now = time.monotonic()
            if self.t0 is None:
                self.t0 = now - pkt.t_s / self.speed
            wait = self.t0 + pkt.t_s / self.speed - now
            if wait > 0.0005:
                time.sleep(wait)
        try:
            self.sock.sendto(pkt.data, self.addr)
        except ConnectionRefusedError:
            pass  # nobody listening yet (ICMP port unreachable): keep streaming like an autopilot
        self.count += 1

    def close(self) -> None:
        if self.own_sock:
            self.sock.close()


def deliver(packets: Iterable[Packet], sinks: Iterable[Callable[[Packet], None]]) -> int:
    outs = list(sinks)
    n = 0
    for pkt in packets:
        for out in outs:
            out(pkt)
        n += 1
    return n


def write_tlog(packets: Iterable[Packet], path: str | Path, epoch_us: int = TLOG_EPOCH_US) -> int:
    with open(path, "wb") as fh:
        w = TlogWriter(fh, epoch_us)
        return deliver(packets, [w])


def truth_columns(run: SimulationRun) -> tuple[str, ...]:
    return TRUTH_COLUMNS + (TRUTH_EXTRA_COLUMNS if run.new_models else ())


def truth_table(run: SimulationRun) -> np.ndarray:
    tr = run.truth
    cols = [
        tr.t_s, tr.quat_wxyz, tr.euler_rad, tr.lat_rad, tr.lon_rad, tr.alt_m, tr.vel_ned_m_s,
        tr.gyro_bias_rad_s, tr.accel_bias_m_s2, tr.temperature_c, tr.mag_disturbed.astype(float),
    ]  # fmt: skip
    if run.new_models:
        cols += [tr.wind_ned_m_s, tr.airspeed_m_s, tr.throttle, tr.current_a, tr.gyro_drift_rad_s]
    return np.column_stack(cols)


def write_truth_csv(run: SimulationRun, path: str | Path) -> int:
    """Truth at the IMU sample times; angles rad, SI units, biases as applied. Returns rows written."""
    table = truth_table(run)
    fmt = ["%.6f"] + ["%.10g"] * 7 + ["%.12f", "%.12f"] + ["%.6f"] * 4 + ["%.8g"] * 6 + ["%.4f", "%d"]
    if run.new_models:
        fmt += ["%.5f"] * 4 + ["%.4f", "%.3f"] + ["%.8g"] * 3
    np.savetxt(path, table, delimiter=",", header=",".join(truth_columns(run)), comments="", fmt=fmt)
    return len(table)
