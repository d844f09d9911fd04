"""MAVSDK (the native 4.x binding, ``mavsdk.asyncio``) as the ground station of a running service.

GIVEN the SITL feeder -> ``mav-ahrs run`` -> MAVSDK listening on ``udpin://127.0.0.1:PORT`` (3 processes,
real loopback UDP), WHEN MAVSDK's Telemetry and mavlink_direct plugins subscribe and a
MAV_CMD_SET_MESSAGE_INTERVAL goes to our component through mavlink_direct, THEN Telemetry receives our
attitude quaternion, Euler angles and altitude (matching the SITL truth), every message comes from
(system 1, component 200), and the ATTITUDE_QUATERNION rate changes as commanded, measured.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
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
    from mavsdk.plugins.mavlink_direct import MavlinkMessage
except (ImportError, OSError) as exc:  # the wheel's libcmavsdk.so could not load here
    pytest.skip(f"mavsdk 4.x native binding unavailable: {exc!r}", allow_module_level=True)

pytestmark = pytest.mark.timeout(120)
SEED = 3
SPEED = 2.0  # x real time: 50 Hz of sample time arrives at 100 Hz of wall time
OUR_ID = (1, 200)
AQ = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION


@dataclass
class Running:
    service: ServiceProcess
    gcs_port: int
    run: Any


@pytest.fixture
def link(start_service: Callable[..., ServiceProcess]) -> Iterator[Running]:
    run = simulate("maneuver", seed=SEED, duration_s=40.0)
    p_in, p_gcs = free_udp_port(), free_udp_port()
    service = start_service(
        "--input",
        f"udpin:{HOST}:{p_in}",
        "--out",
        f"udpout:{HOST}:{p_gcs}",
        "--set",
        "system_id=1",
        *site_overrides(run),
    )
    feeder = start_feeder(p_in, duration_s=40.0, speed=SPEED, seed=SEED)
    try:
        yield Running(service, p_gcs, run)
    finally:
        stop_process(feeder)


@contextlib.asynccontextmanager
async def mavsdk_ground_station(port: int) -> AsyncIterator[System]:
    """MAVSDK as a ground station on udpin://127.0.0.1:port, connected to our system (needs a HEARTBEAT)."""
    try:
        drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    except OSError as exc:
        pytest.skip(f"MAVSDK could not start: {exc!r}")
    async with drone:
        await drone.add_any_connection(f"udpin://{HOST}:{port}")
        deadline = time.monotonic() + 15.0
        while True:
            # Poll get_systems() rather than waiting on on_new_system (DESIGN.md section 5).
            systems = await drone.get_systems()
            if systems and await systems[0].is_connected():
                break
            assert time.monotonic() < deadline, "MAVSDK never connected to the service (no HEARTBEAT?)"
            await asyncio.sleep(0.1)
        yield systems[0]




def sample_rate_hz(stamps_ms: list[int]) -> float:
    """Messages per second of *sample* time (the autopilot clock in time_boot_ms), load-independent."""
    assert len(stamps_ms) >= 3, f"too few messages to measure a rate: {stamps_ms}"
    return (len(stamps_ms) - 1) / ((stamps_ms[-1] - stamps_ms[0]) / 1000.0)


def truth_at(run: Any, t_s: float) -> int:
    return int(np.clip(np.searchsorted(run.truth.t_s, t_s - 1e-4), 0, len(run.truth.t_s) - 1))


Stream = list[tuple[float, Any]]


def test_telemetry_receives_our_attitude_euler_and_altitude_from_component_200(link: Running) -> None:
    async def scenario() -> tuple[Stream, Stream, Stream, Stream]:
        async with mavsdk_ground_station(link.gcs_port) as system:
            assert await system.get_system_id() == 1
            assert await system.component_ids() == [200]
            telemetry, direct = TelemetryAsync(system), MavlinkDirectAsync(system)
            try:
                quats: Stream = []
                eulers: Stream = []
                alts: Stream = []
                raw: Stream = []
                stop = asyncio.Event()
                tasks = [
                    asyncio.create_task(collect(telemetry.subscribe_attitude_quaternion(), quats, stop)),
                    asyncio.create_task(collect(telemetry.subscribe_attitude_euler(), eulers, stop)),
                    asyncio.create_task(collect(telemetry.subscribe_altitude(), alts, stop)),
                    asyncio.create_task(collect(direct.subscribe_message(""), raw, stop)),  # every message
                ]
                # 5 s of wall time = 10 s of flight: alignment is over, the manoeuvre has started.
                await asyncio.sleep(5.0)
                stop.set()
                await asyncio.wait_for(asyncio.gather(*tasks), 5.0)
            finally:
                telemetry.destroy()
                direct.destroy()
        return quats, eulers, alts, raw

    quats, eulers, alts, raw = run_async(scenario())
    run = link.run
    # THEN every message MAVSDK saw came from our system and component, and all our outputs are among them
    sources = {(m.system_id, m.component_id) for _, m in raw}
    assert sources == {OUR_ID}
    names = {m.message_name for _, m in raw}
    assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "ATTITUDE", "ALTITUDE", "SYS_STATUS"} <= names
    raw_q = {fields(m)["time_boot_ms"]: fields(m) for _, m in raw if m.message_name == "ATTITUDE_QUATERNION"}
    raw_alt = {fields(m)["time_usec"]: fields(m) for _, m in raw if m.message_name == "ALTITUDE"}

    # AND Telemetry's quaternion is ours, unit-norm, and close to the truth once aligned
    assert len(quats) > 100, f"only {len(quats)} quaternions in 5 s (expected ~500)"
    checked = 0
    for _, q in quats:
        wxyz = (q.w, q.x, q.y, q.z)
        assert all(math.isfinite(c) for c in wxyz)
        assert math.fsum(c * c for c in wxyz) == pytest.approx(1.0, abs=1e-5)
        src = raw_q.get(q.timestamp_us // 1000)
        if src is not None:  # the same ATTITUDE_QUATERNION seen through mavlink_direct (from 1:200)
            assert (src["q1"], src["q2"], src["q3"], src["q4"]) == pytest.approx(wxyz, abs=1e-7)
            checked += 1
        t = q.timestamp_us / 1e6
        if t > 5.0:
            k = truth_at(run, t)
            err = np.degrees(
                [wrap_pi(a - b) for a, b in zip(quat_to_euler(wxyz), run.truth.euler_rad[k], strict=True)]
            )
            assert abs(err[0]) < 3.0 and abs(err[1]) < 3.0, f"roll/pitch error {err} deg at t={t:.2f}"
            assert abs(err[2]) < 10.0, f"yaw error {err[2]:.1f} deg at t={t:.2f}"
    assert checked > 50 and max(q.timestamp_us for _, q in quats) > 6e6

    # AND its Euler angles are those of our attitude
    by_time = {q.timestamp_us: (q.w, q.x, q.y, q.z) for _, q in quats}
    matched = 0
    for _, e in eulers:
        assert all(math.isfinite(v) for v in (e.roll_deg, e.pitch_deg, e.yaw_deg))
        if e.timestamp_us in by_time:
            expect = np.degrees(quat_to_euler(by_time[e.timestamp_us]))
            got = (e.roll_deg, e.pitch_deg, e.yaw_deg)
            diff = [(g - x + 180.0) % 360.0 - 180.0 for g, x in zip(got, expect, strict=True)]
            assert np.abs(diff).max() < 0.05, f"Euler {got} vs quaternion {expect}"
            matched += 1
    assert matched > 50

    # AND its altitude is our ALTITUDE (AMSL from the baro-inertial channel), close to the truth
    assert len(alts) > 20
    late = [a for _, a in alts if a.timestamp_us > 5e6]
    assert late
    for a in late:
        k = truth_at(run, a.timestamp_us / 1e6)
        assert abs(a.altitude_amsl_m - run.truth.alt_m[k]) < 3.0, (a.altitude_amsl_m, run.truth.alt_m[k])
        assert math.isfinite(a.altitude_relative_m) and math.isfinite(a.altitude_local_m)
        src = raw_alt.get(a.timestamp_us)
        if src is not None:
            assert src["altitude_amsl"] == pytest.approx(a.altitude_amsl_m, abs=1e-4)

    # AND MAVSDK's own traffic did not disturb us: its Telemetry plugin asks the *autopilot* (component 1)
    # for attitude at its own rate; we ignore that (counted) and keep our 50 Hz of sample time.
    all_q = [fields(m)["time_boot_ms"] for _, m in raw if m.message_name == "ATTITUDE_QUATERNION"]
    assert sample_rate_hz(all_q[len(all_q) // 2 :]) == pytest.approx(50.0, rel=0.1)
    assert link.service.stop() == 0, link.service.log_text()[-2000:]
    final = link.service.final_counters()
    assert final["counters"]["commands_not_for_us"] > 0, final["counters"]
    assert final["counters"]["commands_for_us"] == 0
    assert final["counters"].get("internal_errors", 0) == 0


def test_set_message_interval_through_mavsdk_changes_our_attitude_rate(link: Running) -> None:
    def interval_command(msg_id: int, interval_us: float) -> MavlinkMessage:
        body = {
            "target_system": OUR_ID[0],
            "target_component": OUR_ID[1],
            "command": mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
            "confirmation": 0,
            "param1": msg_id,
            "param2": interval_us,
            **{f"param{i}": 0 for i in range(3, 8)},
        }
        return MavlinkMessage("COMMAND_LONG", 0, 0, OUR_ID[0], OUR_ID[1], json.dumps(body))

    async def scenario() -> dict[str, Any]:
        async with mavsdk_ground_station(link.gcs_port) as system:
            direct = MavlinkDirectAsync(system)
            try:
                quats: list[tuple[float, Any]] = []
                atts: list[tuple[float, Any]] = []
                stop = asyncio.Event()
                tasks = [
                    asyncio.create_task(collect(direct.subscribe_message(name), out, stop))
                    for name, out in (("ATTITUDE_QUATERNION", quats), ("ATTITUDE", atts))
                ]
                marks: dict[str, Any] = {}

                async def window(name: str, seconds: float) -> None:
                    await asyncio.sleep(0.3)  # let the command's effect (and in-flight datagrams) settle
                    marks[name] = (time.monotonic(), time.monotonic() + seconds)
                    await asyncio.sleep(seconds)

                await window("default", 2.5)
                # WHEN MAVSDK sends SET_MESSAGE_INTERVAL(ATTITUDE_QUATERNION, 100 ms) to component 200
                marks["ack_slow"] = await direct.send_command(interval_command(AQ, 1e5))
                await window("slow", 3.0)
                # AND then interval 0 (= back to our default)
                marks["ack_default"] = await direct.send_command(interval_command(AQ, 0))
                await window("restored", 2.5)
                stop.set()
                await asyncio.wait_for(asyncio.gather(*tasks), 5.0)
            finally:
                direct.destroy()
        marks["quats"], marks["atts"] = quats, atts
        return marks

    marks = run_async(scenario())
    # THEN each command got an ACCEPTED COMMAND_ACK from our component, addressed to MAVSDK
    for key in ("ack_slow", "ack_default"):
        ack = marks[key]
        assert (ack.system_id, ack.component_id) == OUR_ID, vars(ack)
        body = fields(ack)
        assert body["command"] == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
        assert body["result"] == mavlink2.MAV_RESULT_ACCEPTED, body
        assert ack.target_system_id != 0 and ack.target_system_id != OUR_ID[0]  # MAVSDK's own id

    def in_window(items: list[tuple[float, Any]], name: str) -> list[Any]:
        a, b = marks[name]
        return [m for t, m in items if a <= t <= b]

    rates: dict[str, float] = {}
    wall: dict[str, float] = {}
    for name in ("default", "slow", "restored"):
        msgs = in_window(marks["quats"], name)
        assert {(m.system_id, m.component_id) for m in msgs} <= {OUR_ID}
        rates[name] = sample_rate_hz([fields(m)["time_boot_ms"] for m in msgs])
        a, b = marks[name]
        wall[name] = len(msgs) / (b - a)
    # AND the ATTITUDE_QUATERNION rate, measured on the autopilot clock, went 50 Hz -> 10 Hz -> 50 Hz
    assert rates["default"] == pytest.approx(50.0, rel=0.1), rates
    assert rates["slow"] == pytest.approx(10.0, rel=0.1), rates
    assert rates["restored"] == pytest.approx(50.0, rel=0.1), rates
    # AND on the wall clock by the same factor (generous: the feeder runs at SPEED x real time)
    assert 3.0 < wall["default"] / wall["slow"] < 8.0, wall
    assert wall["slow"] > 0.5 * 10.0 * SPEED, wall
    # AND ATTITUDE, a separate message with its own interval, kept its 50 Hz throughout
    att_slow = [fields(m)["time_boot_ms"] for m in in_window(marks["atts"], "slow")]
    assert sample_rate_hz(att_slow) == pytest.approx(50.0, rel=0.1)

    # AND the service counted both commands as its own
    assert link.service.stop() == 0
    counters = link.service.final_counters()["counters"]
    assert counters["commands_for_us"] >= 2, counters
    assert counters.get("internal_errors", 0) == 0
