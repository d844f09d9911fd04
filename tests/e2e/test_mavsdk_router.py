"""MAVSDK as the ground station behind MAVProxy as the router, beside the (SITL) autopilot (issue #12).

Topology (5 processes on loopback UDP, each endpoint on its own free port), as docs/autopilot.md wires it::

    SITL feeder (1:1)            --> MAVProxy --master=udpin:A
    autopilot EKF stand-in (1:1) --> MAVProxy --master=udpin:E
    service --out udpout:S       --> MAVProxy --master=udpin:S
    MAVProxy --out=udpout:B      --> service --input udpin:B
    MAVProxy --out=udpout:M      --> MAVSDK add_any_connection("udpin://127.0.0.1:M")

A real autopilot sends its own estimate too (ArduPilot's SRn_EXTRA1 ATTITUDE, which the service itself
asks for at 10 Hz, and ATTITUDE_QUATERNION when a ground station asks). The SITL feeder sends only the
sensors, so a stand-in for the autopilot's EKF sends ATTITUDE and ATTITUDE_QUATERNION as 1:1 at 10 Hz,
rolled a constant 45 deg (ATTITUDE) and 30 deg (ATTITUDE_QUATERNION) so that its samples can be told from
ours by value.

What MAVSDK 4.1 does here (asserted below): ``first_autopilot()`` finds the vehicle by the autopilot's
HEARTBEAT, and the system has components 1 and 200. Its Telemetry plugin does not look at the component:
``subscribe_attitude_quaternion`` yields every ATTITUDE_QUATERNION of the system and
``subscribe_attitude_euler`` every ATTITUDE, so behind a router both interleave ours (1:200, 50 Hz of
sample time) with the autopilot's (1:1), and its structs carry no component id to tell them apart. Our
samples in those streams are our messages exactly and follow the SITL truth. ``mavlink_direct``'s
``subscribe_message`` does carry the source: filtering on component 200 gives ours alone.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import HOST, ServiceProcess, free_udp_port, site_overrides, start_feeder, stop_process
from peers import collect, fields, run_async
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.core.rotation import quat_to_euler, wrap_pi
from sitl import simulate

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
except (ImportError, OSError) as exc:  # the wheel's libcmavsdk.so could not load here
    pytest.skip(f"mavsdk 4.x native binding unavailable: {exc!r}", allow_module_level=True)

MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
pytestmark = [
    pytest.mark.timeout(150),
    pytest.mark.skipif(not os.access(MAVPROXY, os.X_OK), reason=f"MAVProxy not installed at {MAVPROXY}"),
]
SEED = 5
SPEED = 2.0
DURATION_S = 40.0
OURS, AUTOPILOT = (1, 200), (1, 1)
EKF_HZ = 10.0
EKF_ROLL_DEG = 45.0  # the stand-in's ATTITUDE
EKF_Q_ROLL_DEG = 30.0  # the stand-in's ATTITUDE_QUATERNION
Stream = list[tuple[float, Any]]


class AutopilotEkf(threading.Thread):
    """The autopilot's own estimate, as a real ArduPilot sends it beside its sensors: ATTITUDE and
    ATTITUDE_QUATERNION from 1:1, here at a fixed, recognisable attitude."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.stop = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink2.MAVLink(None, srcSystem=AUTOPILOT[0], srcComponent=AUTOPILOT[1])

    def run(self) -> None:
        t0 = time.monotonic()
        roll, half = math.radians(EKF_ROLL_DEG), math.radians(EKF_Q_ROLL_DEG) / 2.0
        while not self.stop.wait(1.0 / EKF_HZ):
            ms = int((time.monotonic() - t0) * 1000.0)
            att = self.mav.attitude_encode(ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0)
            aq = self.mav.attitude_quaternion_encode(
                ms, math.cos(half), math.sin(half), 0.0, 0.0, 0.0, 0.0, 0.0
            )
            for msg in (att, aq):
                self.sock.sendto(msg.pack(self.mav), (HOST, self.port))

    def close(self) -> None:
        self.stop.set()
        self.join(2.0)
        self.sock.close()


@dataclass
class Routed:
    service: ServiceProcess
    mavsdk_port: int
    run: Any
    mavproxy_log: Path


@pytest.fixture
def routed(start_service: Callable[..., ServiceProcess], tmp_path: Path) -> Iterator[Routed]:
    run = simulate("maneuver", seed=SEED, duration_s=DURATION_S)
    p_sitl, p_ekf, p_svc_out, p_svc_in, p_mavsdk = (free_udp_port() for _ in range(5))
    service = start_service(
        "--input", f"udpin:{HOST}:{p_svc_in}", "--out", f"udpout:{HOST}:{p_svc_out}",
        "--set", "system_id=1", *site_overrides(run),
    )  # fmt: skip
    mp_log_path = tmp_path / "mavproxy.log"
    mp_log = open(mp_log_path, "wb")  # noqa: SIM115 - handed to the child
    # docs/autopilot.md's router command; the test adds --no-state and only the modules a router needs.
    mavproxy = subprocess.Popen(
        [
            MAVPROXY, f"--master=udpin:{HOST}:{p_sitl}", f"--master=udpin:{HOST}:{p_ekf}",
            f"--master=udpin:{HOST}:{p_svc_out}",
            f"--out=udpout:{HOST}:{p_svc_in}", f"--out=udpout:{HOST}:{p_mavsdk}",
            "--streamrate=-1", "--non-interactive", "--no-state", "--default-modules=link,cmdlong",
        ],
        stdout=mp_log, stderr=subprocess.STDOUT, cwd=tmp_path,
    )  # fmt: skip
    feeder = start_feeder(p_sitl, duration_s=DURATION_S, speed=SPEED, seed=SEED)
    ekf = AutopilotEkf(p_ekf)
    ekf.start()
    try:
        yield Routed(service, p_mavsdk, run, mp_log_path)
    finally:
        ekf.close()
        stop_process(feeder)
        stop_process(mavproxy)
        mp_log.close()


@contextlib.asynccontextmanager
async def mavsdk_behind_router(port: int) -> AsyncIterator[tuple[Mavsdk, System]]:
    try:
        drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    except OSError as exc:
        pytest.skip(f"MAVSDK could not start: {exc!r}")
    async with drone:
        await drone.add_any_connection(f"udpin://{HOST}:{port}")
        deadline = time.monotonic() + 30.0
        while True:  # both components: the autopilot's HEARTBEAT and ours, through MAVProxy
            systems = await drone.get_systems()
            if systems and await systems[0].is_connected() and len(await systems[0].component_ids()) >= 2:
                break
            assert time.monotonic() < deadline, "MAVSDK did not see the autopilot and the service"
            await asyncio.sleep(0.1)
        yield drone, systems[0]




def truth_index(run: Any, t_s: float) -> int:
    return int(np.clip(np.searchsorted(run.truth.t_s, t_s - 1e-4), 0, len(run.truth.t_s) - 1))


def test_mavsdk_behind_mavproxy_gets_our_attitude_beside_the_autopilots(routed: Routed) -> None:
    async def scenario() -> dict[str, Any]:
        async with mavsdk_behind_router(routed.mavsdk_port) as (drone, system):
            out: dict[str, Any] = {
                "autopilot_found": await drone.first_autopilot(5.0) is not None,
                "components": sorted(await system.component_ids()),
            }
            telemetry, direct = TelemetryAsync(system), MavlinkDirectAsync(system)
            try:
                quats: Stream = []
                eulers: Stream = []
                raw_q: Stream = []
                raw_att: Stream = []
                stop = asyncio.Event()
                tasks = [
                    asyncio.create_task(collect(telemetry.subscribe_attitude_quaternion(), quats, stop)),
                    asyncio.create_task(collect(telemetry.subscribe_attitude_euler(), eulers, stop)),
                    asyncio.create_task(
                        collect(direct.subscribe_message("ATTITUDE_QUATERNION"), raw_q, stop)
                    ),
                    asyncio.create_task(collect(direct.subscribe_message("ATTITUDE"), raw_att, stop)),
                ]
                await asyncio.sleep(6.0)  # 12 s of flight at 2x: past the alignment, into the manoeuvre
                stop.set()
                await asyncio.wait_for(asyncio.gather(*tasks), 10.0)
            finally:
                telemetry.destroy()
                direct.destroy()
            out.update(quats=quats, eulers=eulers, raw_q=raw_q, raw_att=raw_att)
            return out

    got = run_async(scenario(), timeout_s=90.0)
    run = routed.run
    # GIVEN the vehicle as MAVSDK sees it behind the router: found by the autopilot's HEARTBEAT, with us
    # as a second component
    assert got["autopilot_found"]
    assert got["components"] == [1, 200]

    # THEN mavlink_direct's ATTITUDE_QUATERNION, by source: ours at 50 Hz of sample time, the autopilot's
    raw_q = [m for _, m in got["raw_q"]]
    ours_q = [fields(m) for m in raw_q if (m.system_id, m.component_id) == OURS]
    ap_q = [fields(m) for m in raw_q if (m.system_id, m.component_id) == AUTOPILOT]
    assert {(m.system_id, m.component_id) for m in raw_q} == {OURS, AUTOPILOT}
    stamps = np.array([q["time_boot_ms"] for q in ours_q])
    assert len(stamps) > 0.6 * 50 * SPEED * 6.0, len(stamps)
    assert np.all(np.diff(stamps) > 0)
    assert (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0) == pytest.approx(50.0, rel=0.1)

    # AND Telemetry's attitude_quaternion is every ATTITUDE_QUATERNION of the system, ours and the
    # autopilot's interleaved: each sample is one of the two sources' messages, value for value. The four
    # subscriptions open and close a few messages apart, so a sample stamped outside the span the other
    # stream saw cannot be matched; inside it, every one must be.
    def key(t_ms: int, q: tuple[float, ...]) -> tuple[int, tuple[float, ...]]:
        return t_ms, tuple(round(c, 5) for c in q)

    def seen_by_direct(t_ms: int, stamps_ms: Any) -> bool:
        return len(stamps_ms) > 0 and int(np.min(stamps_ms)) <= t_ms <= int(np.max(stamps_ms))

    ours_by_key = {key(q["time_boot_ms"], (q["q1"], q["q2"], q["q3"], q["q4"])) for q in ours_q}
    ap_by_key = {key(q["time_boot_ms"], (q["q1"], q["q2"], q["q3"], q["q4"])) for q in ap_q}
    ap_stamps = np.array([q["time_boot_ms"] for q in ap_q])
    half_roll = math.radians(EKF_Q_ROLL_DEG) / 2.0
    ap_value = key(0, (math.cos(half_roll), math.sin(half_roll), 0.0, 0.0))[1]
    tel_ours: list[tuple[int, tuple[float, float, float, float]]] = []
    tel_ap = 0
    for _, q in got["quats"]:
        t_ms = q.timestamp_us // 1000
        k = key(t_ms, (q.w, q.x, q.y, q.z))
        if k[1] == ap_value:  # the stand-in's constant 30 deg roll: the autopilot's
            assert k in ap_by_key or not seen_by_direct(t_ms, ap_stamps), k
            tel_ap += 1
        elif k in ours_by_key:
            tel_ours.append((t_ms, (q.w, q.x, q.y, q.z)))
        elif seen_by_direct(t_ms, stamps):
            raise AssertionError(f"Telemetry quaternion {k} is neither ours nor the autopilot's")
    assert len(tel_ours) > 0.9 * len(ours_q), (len(tel_ours), len(ours_q))
    assert tel_ap > 0.5 * EKF_HZ * 6.0, tel_ap  # mixed in: the autopilot's own ATTITUDE_QUATERNION

    # AND ours among them is our attitude: unit-norm, and roll/pitch within 3 deg of the SITL truth, yaw
    # within 10 deg, once aligned
    checked = 0
    for t_ms, q in tel_ours:
        assert math.fsum(c * c for c in q) == pytest.approx(1.0, abs=1e-5)
        t = t_ms / 1000.0
        if t > 5.0:
            i = truth_index(run, t)
            err = np.degrees(
                [wrap_pi(a - b) for a, b in zip(quat_to_euler(q), run.truth.euler_rad[i], strict=True)]
            )
            assert abs(err[0]) < 3.0 and abs(err[1]) < 3.0, f"roll/pitch error {err} deg at t={t:.2f}"
            assert abs(err[2]) < 10.0, f"yaw error {err[2]:.1f} deg at t={t:.2f}"
            checked += 1
    assert checked > 100, checked

    # AND Telemetry's attitude_euler is every ATTITUDE of the system: ours (our quaternion's angles)
    # interleaved with the autopilot's (the stand-in's 45 deg roll); MAVSDK does not derive it from
    # ATTITUDE_QUATERNION here (no 30 deg roll)
    raw_att = [m for _, m in got["raw_att"]]
    ours_att = {
        fields(m)["time_boot_ms"]: fields(m) for m in raw_att if (m.system_id, m.component_id) == OURS
    }
    ekf_rolls = ours = 0
    for _, e in got["eulers"]:
        if abs(e.roll_deg - EKF_ROLL_DEG) < 0.01 and abs(e.pitch_deg) < 0.01:
            ekf_rolls += 1
            continue
        assert abs(e.roll_deg - EKF_Q_ROLL_DEG) > 0.01 or abs(e.pitch_deg) > 0.01
        src = ours_att.get(e.timestamp_us // 1000)
        if src is None and not seen_by_direct(e.timestamp_us // 1000, np.array(list(ours_att))):
            continue  # before or after the span mavlink_direct's ATTITUDE subscription was open
        assert src is not None, (
            f"Telemetry Euler {e.roll_deg, e.pitch_deg, e.yaw_deg} not from a known ATTITUDE"
        )
        diff = [
            (math.degrees(src[name]) - got_deg + 180.0) % 360.0 - 180.0
            for name, got_deg in (("roll", e.roll_deg), ("pitch", e.pitch_deg), ("yaw", e.yaw_deg))
        ]
        assert max(abs(d) for d in diff) < 0.01, (diff, src)
        ours += 1
    assert ours > 0.9 * len(ours_att) and ekf_rolls > 0.5 * EKF_HZ * 6.0, (ours, len(ours_att), ekf_rolls)

    # AND the service was not disturbed by MAVSDK's and MAVProxy's traffic, and got its streams from the
    # autopilot through the router (its requests go out on its input link, to MAVProxy, to the SITL)
    assert routed.service.alive(), routed.service.log_text()[-3000:]
    assert routed.service.stop() == 0
    final = routed.service.final_counters()
    c, est = final["counters"], final["estimator"]
    assert c.get("internal_errors", 0) == 0 and c["rx_bad_data"] == 0, c
    assert c["stream_requests"] > 0, c
    assert est["imu_accepted"] > 0.9 * 200 * SPEED * 6.0, est
    assert "Detected vehicle 1:200" in routed.mavproxy_log.read_text()
