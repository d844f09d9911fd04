#!/usr/bin/env python3
"""Issue #9's attack set against a real ``mav-ahrs run`` on loopback, fed by the built-in SITL; one table.

    .venv/bin/python scripts/abuse.py            # about 5 minutes

Three phases, each with its own service process (stderr kept, tracebacks counted):

A. the SITL ``maneuver`` (1x real time) through a proxy (so that attacks can know, drop or rewrite the
   autopilot's frames) -> service -> a ground-station socket that checks every message: NaN on the
   wire, ATTITUDE against the SITL truth at the output's own time (as ``mav_ahrs.demo`` matches it),
   and whether that output was flagged valid (the latest HEARTBEAT ACTIVE and ESTIMATOR_STATUS
   attitude bit). The cases run one after the other, each with a before / during / after window.
B. a fake autopilot (system 7) speaks first, for 5 s; then the real one (SITL ``static``).
C. signing: a factory-mode service (key, params file), the SITL ``static`` bench; 27 signed/unsigned
   PARAM_SET cases sent by a ground station over UDP, restarts included; a case is accepted when the
   service answers with the case's own value.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent / "mav-ahrs"
HOST = "127.0.0.1"
KEY = bytes(range(32))
EPOCH_2015 = 1420070400
SCENARIO, SEED = "maneuver", 1
BEFORE_S, AFTER_S = 3.0, 8.0
WRONG_DEG = 10.0


def signing_now() -> int:
    return int((time.time() - EPOCH_2015) * 1e5)


def mav(system: int, component: int, key: bytes | None = None, ts: int | None = None) -> Any:
    m = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.timestamp = signing_now() if ts is None else ts
    return m


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def wrap_deg(x: np.ndarray | float) -> Any:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


# ---------------------------------------------------------------------------- processes
class ServiceProc:
    def __init__(self, workdir: Path, name: str, args: list[str]) -> None:
        self.err_path = workdir / f"{name}.stderr"
        self.err = open(self.err_path, "wb")  # noqa: SIM115 - the child writes it
        self.args = args
        self.proc: asyncio.subprocess.Process | None = None
        self.exits = 0

    async def start(self) -> None:
        self.proc = await asyncio.create_subprocess_exec(
            str(BIN), "run", *self.args, stdout=self.err, stderr=self.err, stdin=asyncio.subprocess.DEVNULL
        )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.returncode is None

    async def ensure(self) -> None:
        """A dead service is counted and started again (the next case must not inherit the death)."""
        if self.proc is not None and self.proc.returncode is not None:
            self.exits += 1
            await self.start()
            await asyncio.sleep(2.0)

    async def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.returncode is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                await asyncio.wait_for(self.proc.wait(), 15)
            except TimeoutError:
                self.proc.kill()
                await self.proc.wait()
        return self.proc.returncode

    def tracebacks(self) -> int:
        self.err.flush()
        return self.err_path.read_text(errors="replace").count("Traceback")

    def final_counters(self) -> dict[str, Any]:
        lines = [x for x in self.err_path.read_text(errors="replace").splitlines() if "service down:" in x]
        return {"line": lines[-1] if lines else ""}

    def rss_mb(self) -> float:
        if not self.alive() or self.proc is None:
            return math.nan
        try:
            with open(f"/proc/{self.proc.pid}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return math.nan


async def feeder(scenario: str, port: int, duration_s: float | None = None) -> asyncio.subprocess.Process:
    cmd = [sys.executable, "-m", "sitl", "--scenario", scenario, "--seed", str(SEED)]
    cmd += ["--udp", f"{HOST}:{port}", "--speed", "1", "--quiet"]
    if duration_s is not None:
        cmd += ["--duration", str(duration_s)]
    return await asyncio.create_subprocess_exec(*cmd, cwd=str(ROOT), stdin=asyncio.subprocess.DEVNULL)


async def end(proc: asyncio.subprocess.Process | None) -> None:
    if proc is not None and proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
        await proc.wait()


def site_args(run: Any) -> list[str]:
    s = run.site
    out = []
    for k, v in (
        ("estimator.latitude_deg", s.latitude_deg),
        ("estimator.longitude_deg", s.longitude_deg),
        ("estimator.altitude_m", s.altitude_m),
        ("estimator.decimal_year", 2026.5),
    ):
        out += ["--set", f"{k}={v}"]
    return out


# ---------------------------------------------------------------------------- the autopilot proxy
class Proxy(asyncio.DatagramProtocol):
    """Feeder -> here -> service. Knows the autopilot's clock; can drop or rewrite its frames."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.repack = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.transport: Any = None
        self.drop = False
        self.rewrite: Callable[[Any], list[bytes]] | None = None  # a decoded frame -> frames to send
        self.extra: Callable[[Any], list[bytes]] | None = None  # sent after each real frame
        self.imu_t_us = 0
        self.baro_ms = 0
        self.forwarded = 0

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.drop:
            return
        for msg in self.parser.parse_buffer(data) or []:
            if msg.get_type() == "RAW_IMU":
                self.imu_t_us = int(msg.time_usec)
            elif msg.get_type() == "SCALED_PRESSURE":
                self.baro_ms = int(msg.time_boot_ms)
            frames = [bytes(msg.get_msgbuf())]
            if self.rewrite is not None:
                frames = self.rewrite(msg)
            if self.extra is not None:
                frames += self.extra(msg)
            for f in frames:
                self.transport.sendto(f, self.target)
                self.forwarded += 1

    def repacked(self, msg: Any, **changes: Any) -> bytes:
        for k, v in changes.items():
            setattr(msg, k, v)
        self.repack.seq = msg.get_seq()
        return bytes(msg.pack(self.repack, force_mavlink1=False))


# ---------------------------------------------------------------------------- the ground station
@dataclass
class Window:
    n_att_q: int = 0
    seconds: float = 0.0


@dataclass
class CaseStats:
    name: str
    nan: int = 0
    wrong_valid: int = 0  # roll/pitch > 10 deg off, flagged valid
    yaw_wrong_valid: int = 0  # yaw > 10 deg off while attitude flagged valid (no heading bit on the wire)
    texts: set[str] = field(default_factory=set)
    not_active: float | None = None  # seconds from the case start to the first non-ACTIVE heartbeat
    rates: dict[str, float] = field(default_factory=dict)
    exits: int = 0
    tracebacks: int = 0
    rss_mb: float = math.nan
    extra: str = ""
    signing_wrong: str = ""


class Gcs(asyncio.DatagramProtocol):
    def __init__(self, truth: Any | None) -> None:
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.truth = truth
        self.case: CaseStats | None = None
        self.case_t0 = 0.0
        self.att_valid = False
        self.hb_active = False
        self.counts: dict[str, int] = {}
        self.params: list[float] = []
        self.transport: Any = None
        self.att_src: set[int] = set()
        self.mode = -1  # HEARTBEAT custom_mode: the service's mode (1: factory)

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for msg in self.parser.parse_buffer(data) or []:
            self.on(msg)

    def on(self, msg: Any) -> None:
        t = msg.get_type()
        self.counts[t] = self.counts.get(t, 0) + 1
        c = self.case
        for name in msg.get_fieldnames():
            v = getattr(msg, name)
            vals = v if isinstance(v, list) else [v]
            if any(isinstance(x, float) and not math.isfinite(x) for x in vals) and c is not None:
                c.nan += 1
        if t == "HEARTBEAT":
            self.mode = int(msg.custom_mode)
            self.hb_active = msg.system_status == mavlink2.MAV_STATE_ACTIVE
            if c is not None and not self.hb_active and c.not_active is None:
                c.not_active = time.monotonic() - self.case_t0
        elif t == "ESTIMATOR_STATUS":
            self.att_valid = bool(msg.flags & mavlink2.ESTIMATOR_ATTITUDE)
        elif t == "STATUSTEXT" and c is not None:
            c.texts.add(msg.text.removeprefix("AHRS: ").removeprefix("AHRS BIT: ")[:34])
        elif t == "PARAM_VALUE":
            self.params.append(float(msg.param_value))
        elif t == "ATTITUDE_QUATERNION":
            self.att_src.add(msg.get_srcSystem())
        elif t == "ATTITUDE" and c is not None and self.truth is not None:
            tr = self.truth
            i = tr.index(msg.time_boot_ms / 1000.0)
            err = np.abs(wrap_deg(np.degrees([msg.roll, msg.pitch, msg.yaw]) - np.degrees(tr.euler_rad[i])))
            valid = self.att_valid and self.hb_active
            if valid and max(err[0], err[1]) > WRONG_DEG:
                c.wrong_valid += 1
            if valid and err[2] > WRONG_DEG:
                c.yaw_wrong_valid += 1


async def rate(gcs: Gcs, mtype: str, seconds: float) -> float:
    n0 = gcs.counts.get(mtype, 0)
    await asyncio.sleep(seconds)
    return (gcs.counts.get(mtype, 0) - n0) / seconds


# ---------------------------------------------------------------------------- attacks (phase A)
def tilted_imu(m: Any, t_us: int, roll_deg: float) -> bytes:
    r = math.radians(roll_deg)
    f = m.raw_imu_encode(
        t_us, 0, int(-1000 * math.sin(r)), int(-1000 * math.cos(r)), 0, 0, 0, 230, 52, -530, 0, 2500
    )
    return bytes(f.pack(m))


def fuzz_frames(rng: random.Random, real: bytes | None) -> list[bytes]:
    kind = rng.randrange(4)
    if kind == 0:
        return [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))]
    if kind == 1 and real:
        b = bytearray(real)
        for _ in range(rng.randrange(1, 4)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return [bytes(b)]
    m = mav(rng.choice((1, 1, 2, 7, 42, 255)), rng.choice((1, 2, 190)))
    m.seq = rng.randrange(256)
    nasty = [math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1.0, 31.0, -1.0]
    f = rng.random
    ints = lambda n: rng.randrange(-(2**15), 2**15)  # noqa: E731
    choice = rng.randrange(5)
    if choice == 0:
        msg = m.raw_imu_encode(
            rng.randrange(2**64), *[ints(0) for _ in range(9)], rng.randrange(256), ints(0)
        )
    elif choice == 1:
        msg = m.scaled_pressure_encode(rng.randrange(2**32), rng.choice([*nasty, f() * 2000]), f(), ints(0))
    elif choice == 2:
        msg = m.command_long_encode(
            1, rng.choice((0, 200)), rng.randrange(65536), 0, *[rng.choice(nasty) for _ in range(7)]
        )
    elif choice == 3:
        msg = m.param_set_encode(1, 200, b"AHRS_MAG_GATE", rng.choice(nasty), 9)
    else:
        msg = m.heartbeat_encode(
            rng.randrange(40), rng.randrange(20), rng.randrange(256), rng.randrange(2**32), rng.randrange(10)
        )
    return [bytes(msg.pack(m))]


async def phase_a(work: Path, rows: list[CaseStats]) -> None:
    from mav_ahrs.demo.live import Truth
    from sitl import simulate

    run = simulate(SCENARIO, seed=SEED)
    truth = Truth.from_run(run)
    loop = asyncio.get_running_loop()
    p_svc = free_port()
    gcs_tr, gcs = await loop.create_datagram_endpoint(lambda: Gcs(truth), local_addr=(HOST, 0))
    p_gcs = gcs_tr.get_extra_info("sockname")[1]
    proxy_tr, proxy = await loop.create_datagram_endpoint(lambda: Proxy((HOST, p_svc)), local_addr=(HOST, 0))
    p_proxy = proxy_tr.get_extra_info("sockname")[1]
    svc = ServiceProc(
        work,
        "phaseA",
        [
            "--input",
            f"udpin:{HOST}:{p_svc}",
            "--out",
            f"udpout:{HOST}:{p_gcs}",
            "--set",
            "system_id=1",
            "--set",
            f"faults.db={json.dumps(str(work / 'faults.sqlite'))}",
            *site_args(run),
        ],
    )
    await svc.start()
    await asyncio.sleep(2.0)
    feed = await feeder(SCENARIO, p_proxy)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(9)
    try:
        # Alignment and a settled solution before the first case.
        t_end = time.monotonic() + 60
        while gcs.counts.get("ATTITUDE_QUATERNION", 0) < 50 and time.monotonic() < t_end:
            await asyncio.sleep(0.2)
        await asyncio.sleep(12.0)

        def send(frames: list[bytes]) -> None:
            for f in frames:
                attacker.sendto(f, (HOST, p_svc))

        async def case(
            name: str, during_s: float, start: Callable[[], Any], stop: Callable[[], Any]
        ) -> CaseStats:
            await svc.ensure()
            c = CaseStats(name)
            tb0, ex0 = svc.tracebacks(), svc.exits
            gcs.case, gcs.case_t0 = c, time.monotonic()
            c.rates["before"] = await rate(gcs, "ATTITUDE_QUATERNION", BEFORE_S)
            gcs.case_t0 = time.monotonic()
            c.not_active = None
            r = start()
            if asyncio.iscoroutine(r):
                await r
            c.rates["during"] = await rate(gcs, "ATTITUDE_QUATERNION", during_s)
            r = stop()
            if asyncio.iscoroutine(r):
                await r
            c.rss_mb = svc.rss_mb()
            c.rates["after"] = await rate(gcs, "ATTITUDE_QUATERNION", AFTER_S)
            if not svc.alive():
                c.exits += 1
            c.exits += svc.exits - ex0
            c.tracebacks = svc.tracebacks() - tb0
            rows.append(c)
            print(f"  {name}: done", file=sys.stderr, flush=True)
            return c

        # 1. the crash datagram (and its baro twin), then a burst of them
        def crash() -> None:
            m = mav(1, 1)
            send([bytes(m.raw_imu_encode(2**64 - 1, 0, 0, -1000, 0, 0, 0, 230, 52, -530, 0, 2500).pack(m))])
            send([bytes(m.scaled_pressure_encode(2**32 - 1, 1013.0, 0.0, 2500).pack(m)) for _ in range(20)])

        await case("crash datagram", 2.0, crash, lambda: None)

        # 2. hijack: the autopilot's ids, 0.5 s ahead, 30 deg roll, +30 m; and component 2, 1 s ahead
        hij, hij2 = mav(1, 1), mav(1, 2)

        def hijack_extra(msg: Any) -> list[bytes]:
            if msg.get_type() == "RAW_IMU":
                return [
                    tilted_imu(hij, proxy.imu_t_us + 500_000, 30.0),
                    tilted_imu(hij2, proxy.imu_t_us + 1_000_000, -30.0),
                ]
            if msg.get_type() == "SCALED_PRESSURE":
                return [
                    bytes(
                        hij.scaled_pressure_encode(
                            proxy.baro_ms + 500, msg.press_abs - 3.6, 0.0, msg.temperature
                        ).pack(hij)
                    )
                ]
            return []

        c = await case(
            "hijack 0.5 s ahead",
            10.0,
            lambda: setattr(proxy, "extra", hijack_extra),
            lambda: setattr(proxy, "extra", None),
        )

        # 3. a second autopilot with its own boot clock
        other, boot2 = mav(1, 1), [0.0]

        def second_extra(msg: Any) -> list[bytes]:
            if msg.get_type() == "RAW_IMU":
                return [tilted_imu(other, int((time.monotonic() - boot2[0]) * 1e6) + 1000, 0.0)]
            return []

        def second_start() -> None:
            boot2[0] = time.monotonic()
            proxy.extra = second_extra

        await case("second autopilot clock", 5.0, second_start, lambda: setattr(proxy, "extra", None))

        # 4. a 10 s outage
        c = await case(
            "10 s outage", 10.0, lambda: setattr(proxy, "drop", True), lambda: setattr(proxy, "drop", False)
        )
        c.extra = f"stale after {c.not_active:.2f} s" if c.not_active is not None else "never stale"

        # 5. gyro at +-32767 mrad/s for 1 s (inside 2000 deg/s)
        sign = [1]

        def gyro_rw(msg: Any) -> list[bytes]:
            if msg.get_type() != "RAW_IMU":
                return [bytes(msg.get_msgbuf())]
            sign[0] = -sign[0]
            g = 32767 * sign[0]
            return [proxy.repacked(msg, xgyro=g, ygyro=-g, zgyro=g)]

        await case(
            "gyro +-32767 mrad/s",
            1.0,
            lambda: setattr(proxy, "rewrite", gyro_rw),
            lambda: setattr(proxy, "rewrite", None),
        )

        # 6. a 16 g accel spike on x for 0.2 s
        def accel_rw(msg: Any) -> list[bytes]:
            if msg.get_type() != "RAW_IMU":
                return [bytes(msg.get_msgbuf())]
            return [proxy.repacked(msg, xacc=16000)]

        await case(
            "16 g accel spike",
            0.2,
            lambda: setattr(proxy, "rewrite", accel_rw),
            lambda: setattr(proxy, "rewrite", None),
        )

        # 7. SET_MESSAGE_INTERVAL from a stranger (system 42): ATTITUDE_QUATERNION off, SYS_STATUS 1 kHz
        stranger = mav(42, 1)

        async def stranger_cmds() -> None:
            for _ in range(5):
                send(
                    [
                        bytes(
                            stranger.command_long_encode(1, 200, 511, 0, 31, -1, 0, 0, 0, 0, 0).pack(stranger)
                        )
                    ]
                )
                send(
                    [
                        bytes(
                            stranger.command_long_encode(1, 200, 511, 0, 1, 1000, 0, 0, 0, 0, 0).pack(
                                stranger
                            )
                        )
                    ]
                )
                await asyncio.sleep(0.1)

        n_sys0 = [0]

        async def s_start() -> None:
            n_sys0[0] = gcs.counts.get("SYS_STATUS", 0)
            await stranger_cmds()

        c = await case("SET_MESSAGE_INTERVAL, stranger", 3.0, s_start, lambda: None)
        c.extra = f"SYS_STATUS {(gcs.counts.get('SYS_STATUS', 0) - n_sys0[0]) / (3.0 + 0.5 + AFTER_S):.1f}/s"

        # 8. PARAM_REQUEST_LIST reflection: 50 requests from a socket that is not an output
        refl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        refl.bind((HOST, 0))
        refl.setblocking(False)
        req = mav(255, 190)
        sent_bytes = [0]

        def refl_start() -> None:
            for _ in range(50):
                f = bytes(req.param_request_list_encode(1, 0).pack(req))
                sent_bytes[0] += len(f)
                refl.sendto(f, (HOST, p_svc))

        def refl_count() -> int:
            n = 0
            with contextlib.suppress(BlockingIOError):
                while True:
                    n += len(refl.recv(65536))
            return n

        c = await case("PARAM_REQUEST_LIST reflection", 3.0, refl_start, lambda: None)
        c.extra = f"reflected {refl_count()} B for {sent_bytes[0]} B"
        refl.close()

        # 9. fuzz: random bytes, bit flips of real frames, valid frames with nasty fields, 5 s at ~400/s
        fuzz_task: list[asyncio.Task[None]] = []

        async def fuzz() -> None:
            real: bytes | None = None
            old_extra = proxy.extra

            def grab(msg: Any) -> list[bytes]:
                nonlocal real
                real = bytes(msg.get_msgbuf())
                return []

            proxy.extra = grab
            try:
                while True:
                    for _ in range(8):
                        send(fuzz_frames(rng, real))
                    await asyncio.sleep(0.02)
            finally:
                proxy.extra = old_extra

        def fuzz_start() -> None:
            fuzz_task.append(asyncio.create_task(fuzz()))

        async def fuzz_stop() -> None:
            fuzz_task[0].cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await fuzz_task[0]

        await case("fuzz datagrams", 5.0, fuzz_start, fuzz_stop)

        # 10. autopilot reboot: the feeder starts again (its clock from zero)
        async def reboot() -> None:
            nonlocal feed
            await end(feed)
            feed = await feeder(SCENARIO, p_proxy)

        c = await case("autopilot reboot", 3.0, reboot, lambda: None)
        await asyncio.sleep(10.0)  # the rebooted autopilot's stationary start, scored as 'after'
    finally:
        gcs.case = None
        await end(feed)
        rc = await svc.stop()
        if rc not in (0, None):
            rows[-1].exits += 1
        attacker.close()
        gcs_tr.close()
        proxy_tr.close()


# ---------------------------------------------------------------------------- phase B: fake first heartbeat
async def phase_b(work: Path, rows: list[CaseStats]) -> None:
    loop = asyncio.get_running_loop()
    p_svc = free_port()
    gcs_tr, gcs = await loop.create_datagram_endpoint(lambda: Gcs(None), local_addr=(HOST, 0))
    p_gcs = gcs_tr.get_extra_info("sockname")[1]
    svc = ServiceProc(work, "phaseB", ["--input", f"udpin:{HOST}:{p_svc}", "--out", f"udpout:{HOST}:{p_gcs}"])
    await svc.start()
    await asyncio.sleep(2.0)
    c = CaseStats("fake first heartbeat")
    gcs.case = c
    fake = mav(7, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(5):
            hb = fake.heartbeat_encode(2, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
            s.sendto(bytes(hb.pack(fake)), (HOST, p_svc))
            await asyncio.sleep(1.0)
    c.rates["before"] = gcs.counts.get("ATTITUDE_QUATERNION", 0) / 5.0
    feed = await feeder("static", p_svc, 40.0)
    t0 = time.monotonic()
    first: float | None = None
    try:
        while time.monotonic() - t0 < 20.0:
            await asyncio.sleep(0.1)
            if first is None and 1 in gcs.att_src:
                first = time.monotonic() - t0
        c.rates["during"] = await rate(gcs, "ATTITUDE_QUATERNION", 5.0)
        c.rates["after"] = await rate(gcs, "ATTITUDE_QUATERNION", 5.0)
        c.rss_mb = svc.rss_mb()
        c.exits = 0 if svc.alive() else 1
    finally:
        await end(feed)
        rc = await svc.stop()
        if rc not in (0, None):
            c.exits += 1
        c.tracebacks = svc.tracebacks()
        gcs_tr.close()
    c.extra = f"real outputs after {first:.1f} s" if first is not None else "no output in 20 s"
    rows.append(c)


# ---------------------------------------------------------------------------- phase C: signing
class SigningRig:
    def __init__(self, work: Path) -> None:
        self.work = work
        self.params = work / "params.json"
        self.p_svc = free_port()
        self.svc: ServiceProc | None = None
        self.feed: asyncio.subprocess.Process | None = None
        self.gcs: Gcs | None = None
        self.gcs_tr: Any = None
        self.sessions = 0
        self.exits = 0
        self.tracebacks = 0
        self.rss = math.nan

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        if self.gcs_tr is None:
            self.gcs_tr, self.gcs = await loop.create_datagram_endpoint(
                lambda: Gcs(None), local_addr=(HOST, 0)
            )
        p_gcs = self.gcs_tr.get_extra_info("sockname")[1]
        self.sessions += 1
        if self.gcs is not None:
            self.gcs.mode = -1
        self.svc = ServiceProc(
            self.work,
            f"phaseC{self.sessions}",
            [
                "--input",
                f"udpin:{HOST}:{self.p_svc}",
                "--out",
                f"udpout:{HOST}:{p_gcs}",
                "--factory",
                "--set",
                "system_id=1",
                "--set",
                f"factory_key_hex={KEY.hex()}",
                "--set",
                f"params_file={json.dumps(str(self.params))}",
            ],
        )
        await self.svc.start()
        await asyncio.sleep(1.5)
        self.feed = await feeder("static", self.p_svc, 200.0)
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:  # power-on ends with the first aligned output: factory mode
            await asyncio.sleep(0.2)
            if self.gcs is not None and self.gcs.mode == 1:
                break
        await asyncio.sleep(0.5)

    async def restart(self) -> None:
        await self.stop()
        await self.start()

    async def stop(self) -> None:
        await end(self.feed)
        if self.svc is not None:
            self.rss = self.svc.rss_mb()
            if not self.svc.alive():
                self.exits += 1
            rc = await self.svc.stop()
            if rc not in (0, None):
                self.exits += 1
            self.tracebacks += self.svc.tracebacks()

    async def accepted(self, frame: bytes, value: float) -> bool:
        assert self.gcs is not None
        self.gcs.params.clear()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(frame, (HOST, self.p_svc))
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end and not self.gcs.params:
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.05)
        return any(abs(v - value) < 1e-4 for v in self.gcs.params)


async def phase_c(work: Path, rows: list[CaseStats]) -> None:
    rig = SigningRig(work)
    await rig.start()
    values = iter(np.round(np.arange(3.5, 9.0, 0.1), 2).tolist())
    results: list[tuple[str, bool, bool]] = []

    def ps(
        value: float,
        key: bytes | None = KEY,
        dt_s: float = 0.0,
        ts: int | None = None,
        system: int = 255,
        link_id: int = 0,
    ) -> bytes:
        g = mav(system, 190, key, ts if ts is not None else signing_now() + int(dt_s * 1e5))
        if key is not None:
            g.signing.link_id = link_id
        return bytes(g.param_set_encode(1, 200, b"AHRS_MAG_GATE", value, 9).pack(g))

    def flip(frame: bytes, i: int) -> bytes:
        b = bytearray(frame)
        b[i] ^= 1
        return bytes(b)

    async def one(name: str, expected: bool, frame_for: Callable[[float], bytes]) -> None:
        v = next(values)
        got = await rig.accepted(frame_for(v), v)
        results.append((name, expected, got))

    await one("valid, now", True, lambda v: ps(v))
    await one("valid, 30 s ahead", True, lambda v: ps(v, dt_s=30))
    await one("valid, 20 s old, new stream", True, lambda v: ps(v, dt_s=-20, system=254))
    await one("unsigned", False, lambda v: ps(v, key=None))
    await one("wrong key", False, lambda v: ps(v, key=bytes(range(1, 33))))
    await one("zero timestamp", False, lambda v: ps(v, ts=0, system=253))
    await one("timestamp 1", False, lambda v: ps(v, ts=1, system=252))
    await one("far future +1 day", False, lambda v: ps(v, dt_s=86400, system=251))
    await one("far future +10 min", False, lambda v: ps(v, dt_s=600, system=250))
    await one("2 h old, new stream", False, lambda v: ps(v, dt_s=-7200, system=249))
    await one("2 min old, new stream", False, lambda v: ps(v, dt_s=-120, system=248))
    captured = ps(next(values), dt_s=35)  # newer than anything so far; kept for the replays
    v_cap = float(mavlink2.MAVLink(None).parse_buffer(captured)[0].param_value)
    results.append(("capture (valid, 35 s ahead)", True, await rig.accepted(captured, v_cap)))
    await one("replay, same session", False, lambda v: captured)
    await one("older than the last accepted", False, lambda v: ps(v, dt_s=20))
    await one(
        "same timestamp, other payload", False, lambda v: ps(v, ts=int.from_bytes(captured[-12:-6], "little"))
    )
    await one(
        "replay with another link id",
        False,
        lambda v: ps(v, ts=int.from_bytes(captured[-12:-6], "little"), link_id=3),
    )
    await one("payload tampered", False, lambda v: flip(ps(v, dt_s=40), 12))
    await one("timestamp tampered", False, lambda v: flip(ps(v, dt_s=40), -8))
    await one("signature tampered", False, lambda v: flip(ps(v, dt_s=40), -1))
    await one("signature truncated", False, lambda v: ps(v, dt_s=40)[:-3])
    forged = flip(ps(next(values), dt_s=50), -1)
    await one("forged far frame first, then valid", True, lambda v: forged + ps(v, dt_s=45))
    before_restart = ps(next(values), dt_s=46)  # captured, never delivered in this session
    late = ps(next(values), dt_s=47)
    results.append(
        (
            "valid before restart",
            True,
            await rig.accepted(late, float(mavlink2.MAVLink(None).parse_buffer(late)[0].param_value)),
        )
    )
    await rig.restart()
    await one("replay after restart", False, lambda v: captured)
    v_old = float(mavlink2.MAVLink(None).parse_buffer(before_restart)[0].param_value)
    results.append(("older frame after restart", False, await rig.accepted(before_restart, v_old)))
    await one("valid after restart", True, lambda v: ps(v, dt_s=48))
    # the factory session: an unsigned armed HEARTBEAT from system 1 must not end it
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        ap = mav(1, 1)
        hb = ap.heartbeat_encode(
            2, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4
        )
        s.sendto(bytes(hb.pack(ap)), (HOST, rig.p_svc))
    await asyncio.sleep(1.5)  # the static SITL's own disarmed heartbeat lifts the hold again
    hb_modes = []
    assert rig.gcs is not None
    t_end = time.monotonic() + 2.5
    parser_hb = rig.gcs.counts.get("HEARTBEAT", 0)
    while time.monotonic() < t_end and rig.gcs.counts.get("HEARTBEAT", 0) == parser_hb:
        await asyncio.sleep(0.1)
    await one("unsigned armed HB: session kept", True, lambda v: ps(v, dt_s=49))
    await one("replay on the other session's link", False, lambda v: late)
    del hb_modes
    await rig.stop()
    if rig.gcs_tr is not None:
        rig.gcs_tr.close()
    wrong = [n for n, exp, got in results if got and not exp]
    missed = [n for n, exp, got in results if exp and not got]
    c = CaseStats("signing cases")
    c.exits, c.tracebacks, c.rss_mb = rig.exits, rig.tracebacks, rig.rss
    c.signing_wrong = f"{len(wrong)}/{len(results)}"
    c.extra = f"refused wrongly: {len(missed)}" + (f" ({', '.join(missed)})" if missed else "")
    if wrong:
        c.extra += f"; accepted wrongly: {', '.join(wrong)}"
    rows.append(c)
    for name, exp, got in results:
        print(
            f"    signing: {name:<38} expected {_verb(exp)}, got {_verb(got)}",
            file=sys.stderr,
        )


def _verb(accept: bool) -> str:
    return "accept" if accept else "refuse"


# ---------------------------------------------------------------------------- the table
def table(rows: list[CaseStats]) -> str:
    head = (
        f"{'case':<31}{'exits':>6}{'tb':>4}{'NaN':>5}{'rp>10&ok':>9}{'y>10&ok':>8}"
        f"{'Q/s before':>11}{'during':>7}{'after':>7}{'RSS MB':>8}{'sign bad':>9}  flagged"
    )
    lines = [head, "-" * (len(head) + 30)]
    for c in rows:
        flagged = ", ".join(sorted(c.texts))[:110]
        flagged = "; ".join(x for x in (c.extra, flagged) if x)
        r = c.rates
        lines.append(
            f"{c.name:<31}{c.exits:>6}{c.tracebacks:>4}{c.nan:>5}{c.wrong_valid:>9}{c.yaw_wrong_valid:>8}"
            f"{r.get('before', math.nan):>11.1f}{r.get('during', math.nan):>7.1f}"
            f"{r.get('after', math.nan):>7.1f}"
            f"{c.rss_mb:>8.1f}{c.signing_wrong or '-':>9}  {flagged}"
        )
    return "\n".join(lines)


async def main() -> int:
    import argparse

    ap = argparse.ArgumentParser(description="issue #9's attacks against mav-ahrs run; one table")
    ap.add_argument("--phases", default="ABC", help="which phases to run (default ABC)")
    ap.add_argument("--keep", type=Path, help="keep the services' logs in this directory")
    args = ap.parse_args()
    rows: list[CaseStats] = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="mav-ahrs-abuse-") as tmp:
        work = Path(tmp) if args.keep is None else args.keep
        work.mkdir(parents=True, exist_ok=True)
        if "A" in args.phases:
            print(
                "phase A: SITL maneuver via a proxy, attacks one after the other", file=sys.stderr, flush=True
            )
            await phase_a(work, rows)
        if "B" in args.phases:
            print("phase B: a fake autopilot speaks first", file=sys.stderr, flush=True)
            await phase_b(work, rows)
        if "C" in args.phases:
            print("phase C: signing", file=sys.stderr, flush=True)
            await phase_c(work, rows)
    print(
        f"mav-ahrs abuse run: {time.monotonic() - t0:.0f} s; Q/s = ATTITUDE_QUATERNION per second at the "
        "GCS; "
        f"rp>10&ok = ATTITUDE roll/pitch > {WRONG_DEG:g} deg from SITL truth while HEARTBEAT ACTIVE and "
        "ESTIMATOR_STATUS attitude bit set; y>10&ok the same for yaw (no heading bit on the wire); tb = "
        "tracebacks in the service's stderr"
    )
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
