"""Real MAVLink peers for the abuse tests: a paced autopilot thread and a one-shot attacker socket.

The autopilot sends what ArduPilot sends (HEARTBEAT 1 Hz, RAW_IMU, SCALED_PRESSURE, SYSTEM_TIME) from
its own boot clock (monotonic since its start), at rest and level, with one LSB of noise so nothing
looks stuck or repeated. It can go silent, reboot (its clock restarts), sign, or tilt.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import socket
import threading
import time
from collections.abc import AsyncIterator, Coroutine
from typing import Any, TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing: 10 us units since 2015-01-01


def signing_now() -> int:
    return int((time.time() - SIGNING_EPOCH_S) * 1e5)


def mav(system: int, component: int, key: bytes | None = None, timestamp: int | None = None) -> Any:
    m = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.timestamp = signing_now() if timestamp is None else timestamp
    return m


class Autopilot(threading.Thread):
    """RAW_IMU at ``rate_hz``, SCALED_PRESSURE at 10 Hz, HEARTBEAT and SYSTEM_TIME at 1 Hz, to ``port``."""

    def __init__(
        self,
        port: int,
        system: int = 1,
        component: int = 1,
        rate_hz: float = 100.0,
        key: bytes | None = None,
        clock_offset_s: float = 0.0,
        roll_deg: float = 0.0,
        heartbeat: bool = True,
        sensors: bool = True,
        seed: int = 1,
    ) -> None:
        super().__init__(daemon=True)
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mav(system, component, key)
        self.rate_hz = rate_hz
        self.clock_offset_s = clock_offset_s
        self.roll_deg = roll_deg
        self.heartbeat, self.sensors = heartbeat, sensors
        self.rng = random.Random(seed)
        self.boot = time.monotonic()
        self.paused = threading.Event()
        self.stopped = threading.Event()
        self.armed = False
        self.sent = 0

    def boot_s(self) -> float:
        return time.monotonic() - self.boot + self.clock_offset_s

    def reboot(self) -> None:
        self.boot = time.monotonic()
        self.mav.seq = 0

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.sent += 1

    def run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        next_hb = next_baro = next_t
        while not self.stopped.is_set():
            now = time.monotonic()
            if now < next_t:
                time.sleep(min(next_t - now, 0.01))
                continue
            next_t += period
            if next_t < now - 0.5:  # the machine stalled: no burst to catch up
                next_t = now + period
            if self.paused.is_set():
                continue
            t = self.boot_s()
            if self.heartbeat and now >= next_hb:
                next_hb = now + 1.0
                base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                if self.armed:
                    base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
                self.send(
                    self.mav.heartbeat_encode(
                        mavlink2.MAV_TYPE_QUADROTOR,
                        mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        base,
                        0,
                        mavlink2.MAV_STATE_STANDBY,
                    )
                )
                self.send(self.mav.system_time_encode(int(time.time() * 1e6), int(t * 1000) & 0xFFFFFFFF))
            if not self.sensors:
                continue
            self.send(self.raw_imu(t))
            if now >= next_baro:
                next_baro = now + 0.1
                press = 1013.25 + self.rng.uniform(-0.02, 0.02)
                self.send(self.mav.scaled_pressure_encode(int(t * 1000) & 0xFFFFFFFF, press, 0.0, 2500))

    def raw_imu(self, t: float) -> Any:
        n = self.rng.randint
        r = math.radians(self.roll_deg)
        acc = (0.0, -1000.0 * math.sin(r), -1000.0 * math.cos(r))
        return self.mav.raw_imu_encode(
            int(t * 1e6),
            int(acc[0]) + n(-1, 1),
            int(acc[1]) + n(-1, 1),
            int(acc[2]) + n(-1, 1),
            n(-1, 1),
            n(-1, 1),
            n(-1, 1),
            230 + n(-1, 1),
            52 + n(-1, 1),
            -530 + n(-1, 1),
            0,
            2500,
        )

    def stop(self) -> None:
        self.stopped.set()
        if self.ident is not None:
            self.join(5.0)
        self.sock.close()


def send_once(port: int, frames: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for f in frames:
            s.sendto(f, ("127.0.0.1", port))


def crash_datagram() -> bytes:
    """The issue's single RAW_IMU with time_usec = 2**64 - 1 from system 1."""
    m = mav(1, 1)
    return bytes(m.raw_imu_encode(2**64 - 1, 0, 0, -1000, 0, 0, 0, 230, 52, -530, 0, 2500).pack(m))


T = TypeVar("T")


async def collect(gen: AsyncIterator[T], out: list[tuple[float, T]], stop: asyncio.Event) -> None:
    """Append (arrival time, item) from a MAVSDK subscription until ``stop`` is set."""
    async with contextlib.aclosing(gen) as items:  # type: ignore[type-var]
        async for item in items:
            out.append((time.monotonic(), item))
            if stop.is_set():
                return


def fields(msg: Any) -> dict[str, Any]:
    """The fields of a MAVSDK mavlink_direct message."""
    return dict(json.loads(msg.fields_json))


def run_async(coro: Coroutine[Any, Any, T], timeout_s: float = 60.0) -> T:
    """``asyncio.run`` of ``coro``, cancelled with TimeoutError after ``timeout_s``."""

    async def guarded() -> T:
        async with asyncio.timeout(timeout_s):
            return await coro

    return asyncio.run(guarded())
