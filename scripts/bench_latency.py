#!/usr/bin/env python3
"""Latency bench: RAW_IMU datagram sent -> the ATTITUDE_QUATERNION that includes it received, on loopback.

Three processes: a feeder (this script with --feeder: SITL RAW_IMU + SCALED_PRESSURE + HEARTBEAT, encoded
in-process by ``sitl.mavlink_out`` and paced with ``time.perf_counter``), the service (``mav-ahrs run``
with ``rates.attitude_hz`` = the IMU rate, so every IMU sample yields one ATTITUDE_QUATERNION), and the
receiver (this process). A sample and its output are matched by time: the service stamps
ATTITUDE_QUATERNION.time_boot_ms from the RAW_IMU time_usec, and the feeder offsets its stamps by 250 us
so that the millisecond is unique even at 1000 Hz. Both ends stamp with CLOCK_MONOTONIC (one clock for
every process on the machine).

For each IMU rate: p50 / p99 / max latency, the service's CPU as % of one core (utime + stime from
/proc/PID/stat over the streaming time), its peak RSS (VmHWM), the share of samples whose output came
back, and the backlog check (median latency of the first vs the last quarter of the run).
Printed, not a timed test. Usage: scripts/bench_latency.py [--rates 200,400,1000] [--duration 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MSG_RAW_IMU = 27
MSG_ATTITUDE_QUATERNION = 31
STAMP_OFFSET_S = 250e-6  # keeps every RAW_IMU time_usec off a millisecond boundary
TARGETS = {"p99_ms_at_400": 2.0, "cpu_pct_at_400": 15.0, "rss_mb": 100.0}
# Issue 13's live-service targets at a 1 kHz IMU (ATTITUDE at --attitude-hz).
TARGETS_1000 = {"p99_ms": 2.0, "cpu_pct": 10.0}
BACKLOG_TOLERANCE_MS = 1.0  # last-quarter median may exceed the first-quarter median by this much


def service_key(time_usec: int) -> int:
    """time_boot_ms as the service computes it (ingest: t_s = us * 1e-6; output: int(t_s * 1000))."""
    return int(max(time_usec * 1e-6, 0.0) * 1000.0) & 0xFFFFFFFF


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def msg_id(data: bytes) -> int:
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | data[8] << 8 | data[9] << 16
    return -1


def first_field(data: bytes, fmt: str) -> int:
    """The first payload field of a MAVLink 2 frame (trailing-zero truncation restored)."""
    size = struct.calcsize(fmt)
    payload = data[10 : 10 + data[1]].ljust(size, b"\0")
    return int(struct.unpack_from(fmt, payload)[0])


# ---------------------------------------------------------------------------- feeder process
def feeder_main(a: argparse.Namespace) -> int:
    from sitl import simulate
    from sitl.mavlink_out import encode_run

    run = simulate(a.scenario, a.seed, imu_rate_hz=a.rate, duration_s=a.duration)
    off = STAMP_OFFSET_S
    run = dataclasses.replace(
        run,
        imu=dataclasses.replace(run.imu, t_s=run.imu.t_s + off),
        mag=dataclasses.replace(run.mag, t_s=run.mag.t_s + off),
        baro=dataclasses.replace(run.baro, t_s=run.baro.t_s + off),
    )
    packets = [(p.t_s, p.msg_id, p.data) for p in encode_run(run)]
    n_imu = sum(1 for _, m, _ in packets if m == MSG_RAW_IMU)
    keys = np.zeros(n_imu, dtype=np.int64)
    sent_ns = np.zeros(n_imu, dtype=np.int64)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = ("127.0.0.1", a.port)
    print("start", flush=True)
    clock, sleep, stamp, send = time.perf_counter, time.sleep, time.monotonic_ns, sock.sendto
    t0 = clock() + 0.05
    j = 0
    for t, mid, data in packets:
        wait = t0 + t - clock()
        if wait > 0:
            sleep(wait)  # no spinning: the feeder must not steal the service's core
        ns = stamp()
        try:
            send(data, addr)
        except OSError:
            continue
        if mid == MSG_RAW_IMU:
            keys[j] = service_key(first_field(data, "<Q"))
            sent_ns[j] = ns
            j += 1
    print(f"done {j}", flush=True)
    np.save(a.log, np.vstack([keys[:j], sent_ns[:j]]))
    sock.close()
    return 0


# ---------------------------------------------------------------------------- receiver + orchestration
@dataclass
class Result:
    imu_hz: float
    sent: int
    matched: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    first_quarter_p50_ms: float
    last_quarter_p50_ms: float
    cpu_pct: float
    peak_rss_mb: float
    stream_s: float
    answered_frac: float = 1.0  # the share of samples an output answers: attitude_hz / imu_hz, at most 1

    @property
    def matched_frac(self) -> float:
        return self.matched / self.sent if self.sent else 0.0

    @property
    def backlog_grows(self) -> bool:
        grew = self.last_quarter_p50_ms - self.first_quarter_p50_ms > BACKLOG_TOLERANCE_MS
        return grew or self.matched_frac < 0.99 * self.answered_frac


class Receiver(threading.Thread):
    """The ground-station end: stamps every ATTITUDE_QUATERNION the moment recvfrom returns it."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(daemon=True)
        self.sock = sock
        self.stop = threading.Event()
        self.keys: list[int] = []
        self.recv_ns: list[int] = []

    def run(self) -> None:
        recv, stamp = self.sock.recv, time.monotonic_ns
        keys, times = self.keys, self.recv_ns
        while not self.stop.is_set():
            try:
                data = recv(65536)
            except TimeoutError:
                continue
            ns = stamp()
            if msg_id(data) == MSG_ATTITUDE_QUATERNION:
                keys.append(first_field(data, "<I"))
                times.append(ns)


def proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    # after "pid (comm)": state is field 3, utime 14 and stime 15 (1-based) -> indices 11, 12 here
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_hwm_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def service_command(
    port_in: int,
    port_out: int,
    imu_hz: float,
    site: Any,
    attitude_hz: float = 0.0,
    extra_sets: tuple[str, ...] | list[str] = (),
) -> list[str]:
    exe = Path(sys.executable).with_name("mav-ahrs")
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", "mav_ahrs.cli"]
    sets = {
        "rates.attitude_hz": f"{attitude_hz or imu_hz:g}",
        "system_id": "1",
        "estimator.latitude_deg": repr(site.latitude_deg),
        "estimator.longitude_deg": repr(site.longitude_deg),
        "estimator.altitude_m": repr(site.altitude_m),
        "estimator.decimal_year": "2026.5",
    }
    cmd = [*head, "run", "--input", f"udpin:127.0.0.1:{port_in}", "--out", f"udpout:127.0.0.1:{port_out}"]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={v}"]
    for item in extra_sets:
        cmd += ["--set", item]
    return cmd


def measure(imu_hz: float, a: argparse.Namespace, site: Any, tmp: Path) -> Result:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    port_out = int(rx.getsockname()[1])
    port_in = free_udp_port()
    log_path = tmp / f"service_{imu_hz:g}.log"
    with open(log_path, "wb") as log:
        service = subprocess.Popen(
            service_command(port_in, port_out, imu_hz, site, a.attitude_hz, a.set),
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    receiver = Receiver(rx)
    feeder: subprocess.Popen[str] | None = None
    try:
        deadline = time.monotonic() + 20.0
        while True:  # the service is up when its first HEARTBEAT arrives
            try:
                if msg_id(rx.recv(65536)) == 0:
                    break
            except TimeoutError:
                pass
            if service.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"service did not start:\n{log_path.read_text()[-2000:]}")
        receiver.start()
        send_log = tmp / f"sent_{imu_hz:g}.npy"
        feeder = subprocess.Popen(
            [
                sys.executable, __file__, "--feeder", "--port", str(port_in), "--rate", f"{imu_hz:g}",
                "--duration", f"{a.duration:g}", "--scenario", a.scenario, "--seed", str(a.seed),
                "--log", str(send_log),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        assert feeder.stdout is not None
        line = feeder.stdout.readline()
        if not line.startswith("start"):
            raise RuntimeError("feeder did not start")
        cpu0, wall0 = proc_cpu_s(service.pid), time.monotonic()
        line = feeder.stdout.readline()
        cpu1, wall1 = proc_cpu_s(service.pid), time.monotonic()
        if not line.startswith("done") or feeder.wait(30) != 0:
            raise RuntimeError("feeder failed")
        time.sleep(0.5)  # the last outputs
        peak_rss = proc_hwm_mb(service.pid)
    finally:
        receiver.stop.set()
        if feeder is not None and feeder.poll() is None:
            feeder.kill()
        if service.poll() is None:
            service.send_signal(signal.SIGINT)
            try:
                service.wait(10)
            except subprocess.TimeoutExpired:
                service.kill()
        if receiver.is_alive():
            receiver.join(2.0)
        rx.close()
    keys, sent_ns = np.load(send_log)
    recv: dict[int, int] = {}
    for k, ns in zip(receiver.keys, receiver.recv_ns, strict=True):
        recv.setdefault(k, ns)
    got = np.array([recv.get(int(k), -1) for k in keys], dtype=np.int64)
    ok = got >= 0
    lat_ms = (got[ok] - sent_ns[ok]) * 1e-6
    q = max(len(lat_ms) // 4, 1)
    return Result(
        imu_hz=imu_hz,
        sent=len(keys),
        matched=int(ok.sum()),
        p50_ms=float(np.percentile(lat_ms, 50)),
        p99_ms=float(np.percentile(lat_ms, 99)),
        max_ms=float(lat_ms.max()),
        first_quarter_p50_ms=float(np.median(lat_ms[:q])),
        last_quarter_p50_ms=float(np.median(lat_ms[-q:])),
        cpu_pct=100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        peak_rss_mb=peak_rss,
        stream_s=wall1 - wall0,
        answered_frac=min(1.0, a.attitude_hz / imu_hz) if a.attitude_hz else 1.0,
    )


def report(results: list[Result], a: argparse.Namespace) -> str:
    lines = [
        (
            f"{'IMU Hz':>7}{'sent':>8}{'matched':>9}{'p50 ms':>8}{'p99 ms':>8}{'max ms':>8}"
            f"{'CPU %core':>11}{'RSS MB':>8}{'p50 1st/last quarter ms':>26}"
        ),
    ]
    for r in results:
        lines.append(
            f"{r.imu_hz:7.0f}{r.sent:8d}{100 * r.matched_frac:8.1f}%{r.p50_ms:8.2f}{r.p99_ms:8.2f}"
            f"{r.max_ms:8.2f}{r.cpu_pct:11.1f}{r.peak_rss_mb:8.1f}"
            f"{r.first_quarter_p50_ms:15.2f} / {r.last_quarter_p50_ms:.2f}"
        )
    by = {r.imu_hz: r for r in results}
    lines.append("\ntargets:")

    def check(label: str, measured: str, ok: bool | None) -> None:
        verdict = "n/a" if ok is None else "PASS" if ok else "FAIL"
        lines.append(f"  {label:<32}{measured:<56}{verdict}")

    r400, r1000 = by.get(400.0), by.get(1000.0)
    check(
        "p99 <= 2 ms at 400 Hz",
        f"p99 {r400.p99_ms:.2f} ms" if r400 else "not measured",
        r400.p99_ms <= TARGETS["p99_ms_at_400"] if r400 else None,
    )
    check(
        "no backlog growth at 1000 Hz",
        (
            f"p50 {r1000.first_quarter_p50_ms:.2f} -> {r1000.last_quarter_p50_ms:.2f} ms, "
            f"{100 * r1000.matched_frac:.1f}% of samples answered"
        )
        if r1000
        else "not measured",
        (not r1000.backlog_grows) if r1000 else None,
    )
    check(
        "<= 15 % of one core at 400 Hz",
        f"{r400.cpu_pct:.1f} %" if r400 else "not measured",
        r400.cpu_pct <= TARGETS["cpu_pct_at_400"] if r400 else None,
    )
    check(
        "p99 <= 2 ms at 1000 Hz (#13)",
        f"{r1000.p99_ms:.2f} ms" if r1000 else "not measured",
        r1000.p99_ms <= TARGETS_1000["p99_ms"] if r1000 else None,
    )
    check(
        "<= 10 % of a core at 1 kHz (#13)",
        f"{r1000.cpu_pct:.1f} %" if r1000 else "not measured",
        r1000.cpu_pct <= TARGETS_1000["cpu_pct"] if r1000 else None,
    )
    rss = max((r.peak_rss_mb for r in results), default=float("nan"))
    check("RSS <= 100 MB", f"peak {rss:.1f} MB (VmHWM, worst rate)", rss <= TARGETS["rss_mb"])
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rates", default="200,400,1000", help="IMU rates, Hz (comma list)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds streamed per rate")
    p.add_argument("--scenario", default="maneuver")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument(
        "--attitude-hz", type=float, default=0.0,
        help="the service's ATTITUDE / ATTITUDE_QUATERNION rate (default 0: the IMU rate, every sample "
        "answered); e.g. 50, as deployed: latency is then of the samples that an output answers",
    )  # fmt: skip
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="passed to the service (repeatable), e.g. event_loop=asyncio for the standard loop",
    )  # fmt: skip
    p.add_argument("--json", help="also write the figures as JSON")
    p.add_argument("--feeder", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--rate", type=float, help=argparse.SUPPRESS)
    p.add_argument("--log", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.feeder:
        return feeder_main(a)
    from sitl import simulate

    site = simulate(a.scenario, a.seed, duration_s=1.0).site
    rates = [float(r) for r in a.rates.split(",") if r.strip()]
    load = os.getloadavg()
    print(
        f"mav-ahrs latency bench: SITL '{a.scenario}' seed {a.seed}, {a.duration:g} s per IMU rate, "
        f"loopback UDP; feeder, `mav-ahrs run` and receiver in 3 processes\n"
        f"service: --set rates.attitude_hz={a.attitude_hz or '<IMU rate>'} (one ATTITUDE_QUATERNION "
        f"per RAW_IMU at the IMU rate; ATTITUDE too); latency = RAW_IMU sendto -> ATTITUDE_QUATERNION "
        f"recv, CLOCK_MONOTONIC\n"
        f"machine: {os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at start\n",
        flush=True,
    )
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_latency_") as tmp:
        for hz in rates:
            results.append(measure(hz, a, site, Path(tmp)))
            r = results[-1]
            print(
                f"  {hz:6.0f} Hz: {r.stream_s:.1f} s streamed, p99 {r.p99_ms:.2f} ms, CPU {r.cpu_pct:.1f} %",
                flush=True,
            )
    print()
    print(report(results, a))
    if a.json:
        Path(a.json).write_text(json.dumps([dataclasses.asdict(r) for r in results], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
