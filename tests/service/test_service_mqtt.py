"""The service's MQTT output against a real mosquitto, with the broker killed and restarted mid-run.

GIVEN the SITL feeder -> ``mav-ahrs run --mqtt mqtt://127.0.0.1:PORT/ahrs`` -> a pymavlink ground station
on UDP and an aiomqtt subscriber on ``ahrs/#``, THEN attitude, altitude, health and the retained status
arrive with the schema of docs/mqtt.md and agree with the MAVLink outputs. WHEN the broker is SIGKILLed
and, seconds later, restarted on the same port, THEN the ATTITUDE_QUATERNION rate at the ground station
holds through the outage (measured), and MQTT resumes: a new connection, telemetry flowing again, in
order, with what was queued during the outage delivered first.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    HOST,
    Broker,
    Gcs,
    MqttSubscriber,
    Received,
    ServiceProcess,
    command_long,
    free_udp_port,
    site_overrides,
    start_feeder,
    stop_process,
    subscribed,
)

from mav_ahrs import HealthFlags
from mav_ahrs.core.estimator import AID_NAMES
from mav_ahrs.core.rotation import quat_to_euler
from sitl import simulate

aiomqtt = pytest.importorskip("aiomqtt")
pytestmark = pytest.mark.timeout(120)
SEED = 5
SPEED = 2.0
DURATION_S = 90.0  # longer than the test: the feeder is stopped at the end
PREFIX = "ahrs"
OUTAGE_S = 4.0
ATTITUDE_KEYS = {"t_s", "q", "roll_deg", "pitch_deg", "yaw_deg", "sigma_deg", "valid", "heading_valid"}
AID_SOURCES = set(AID_NAMES)  # every aid source of the estimator, each documented in docs/mqtt.md
DOCS = Path(__file__).resolve().parents[2] / "docs" / "mqtt.md"


class GcsThread:
    """The UDP ground station pumped on its own thread while the test awaits MQTT."""

    def __init__(self, gcs: Gcs) -> None:
        self.gcs = gcs
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.gcs.pump(0.1)

    def __enter__(self) -> Gcs:
        self._thread.start()
        return self.gcs

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)


def aq_rate(gcs: Gcs, a: float, b: float) -> tuple[float, float]:
    """ATTITUDE_QUATERNION between wall times a and b: (per wall second, per second of sample time)."""
    pairs = list(zip(gcs.received, gcs.arrival, strict=True))
    msgs = [m for m, t in pairs if a <= t <= b and m.get_type() == "ATTITUDE_QUATERNION"]
    assert len(msgs) >= 3, f"{len(msgs)} ATTITUDE_QUATERNION in [{a:.1f}, {b:.1f}]"
    span = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
    return len(msgs) / (b - a), (len(msgs) - 1) / span


def aq_lag(gcs: Gcs, a: float, b: float) -> np.ndarray:
    """ATTITUDE_QUATERNION arriving between wall times a and b: arrival minus sample time / SPEED (s).

    The feeder paces sample time at SPEED x the wall clock, so this is constant (up to an offset) while
    the outputs keep up, rises while they are held back, and falls while a backlog drains."""
    pairs = list(zip(gcs.received, gcs.arrival, strict=True))
    lags = [
        t - m.time_boot_ms / 1000.0 / SPEED
        for m, t in pairs
        if a <= t <= b and m.get_type() == "ATTITUDE_QUATERNION"
    ]
    assert lags, f"no ATTITUDE_QUATERNION in [{a:.1f}, {b:.1f}]"
    return np.array(lags)


def test_docs_name_every_aid_source_of_the_health_message() -> None:
    row = next(line for line in DOCS.read_text().splitlines() if line.startswith("| `aid` |"))
    assert all(f"`{name}`" in row for name in AID_SOURCES), (sorted(AID_SOURCES), row)


def test_mqtt_schema_and_a_broker_outage_never_touches_mavlink(
    make_broker: Callable[..., Broker], start_service: Callable[..., ServiceProcess]
) -> None:
    broker = make_broker()
    run = simulate("maneuver", seed=SEED, duration_s=DURATION_S)
    p_in = free_udp_port()
    gcs = Gcs(free_udp_port())
    service = start_service(
        "--input", f"udpin:{HOST}:{p_in}", "--out", f"udpout:{HOST}:{gcs.port}", "--set", "system_id=1",
        "--mqtt", broker.url(PREFIX), *site_overrides(run),
    )  # fmt: skip
    feeder = start_feeder(p_in, duration_s=DURATION_S, speed=SPEED, seed=SEED)
    marks: dict[str, float] = {}
    retained: list[Received] = []

    async def scenario() -> MqttSubscriber:
        async with subscribed(broker.port, f"{PREFIX}/#") as sub:
            # GIVEN the service publishing, once aligned
            await sub.wait_for(
                lambda: (
                    all(sub.on(t) for t in ("attitude", "altitude", "health", "status"))
                    and sub.on("attitude")[-1].body["t_s"] > 8.0
                ),
                25.0,
                "attitude, altitude, health and status",
            )
            marks["before"] = time.monotonic()
            await asyncio.sleep(OUTAGE_S)
            # WHEN the broker dies without a goodbye, stays away, and comes back on the same port
            marks["kill"] = time.monotonic()
            broker.kill()
            await asyncio.sleep(OUTAGE_S)
            marks["restart"] = time.monotonic()
            broker.start()

            # THEN MQTT resumes by itself (the publisher backs off to at most 10 s between attempts)
            def resumed() -> bool:
                return bool(sub.on("attitude", since=marks["restart"]))

            await sub.wait_for(resumed, 20.0, "MQTT to resume")
            marks["resumed"] = time.monotonic()
            await asyncio.sleep(2.0)
            # AND a subscriber arriving now sees the retained status of the new connection
            async with subscribed(broker.port, f"{PREFIX}/#") as late:
                await late.wait_for(lambda: bool(late.on("status")), 3.0, "the retained status")
                retained.extend(late.on("status"))
            marks["end"] = time.monotonic()
            # AND on a clean exit the retained status says offline/shutdown
            assert service.stop() == 0, service.log_text()[-3000:]
            await sub.wait_for(
                lambda: sub.on("status")[-1].body["state"] == "offline", 5.0, "the offline status on exit"
            )
        return sub

    try:
        with GcsThread(gcs):
            sub = asyncio.run(asyncio.wait_for(scenario(), 90.0))
    finally:
        stop_process(feeder)
        gcs.close()

    # ---- the MAVLink side held its rate through the outage
    before = aq_rate(gcs, marks["before"], marks["kill"])
    outage = aq_rate(gcs, marks["kill"] + 0.2, marks["restart"])
    assert before[1] == pytest.approx(50.0, rel=0.05) and outage[1] == pytest.approx(50.0, rel=0.05)
    assert outage[0] > 0.8 * 50.0 * SPEED, (before, outage)
    # ... and no output was held back by the outage: none came later behind the feeder's pace than
    # those of the last second before the kill (not a wall rate ratio: on a loaded machine the window
    # before may be a backlog draining faster than real time)
    lag_before = float(np.median(aq_lag(gcs, marks["kill"] - 1.0, marks["kill"])))
    lag_outage = float(aq_lag(gcs, marks["kill"], marks["restart"]).max())
    # (held back by the 4 s outage would be seconds; a loaded 2-core machine's scheduling stalls reach 0.64 s)
    assert lag_outage < lag_before + 1.0, (lag_outage - lag_before, before, outage)
    print(f"ATTITUDE_QUATERNION/s (wall, sample): before {before}, broker down {outage}")

    # ---- the schemas of docs/mqtt.md, and the same values as on MAVLink
    aq = {m.time_boot_ms: m for m in gcs.of("ATTITUDE_QUATERNION")}
    alt_by_t = {m.time_usec // 1000: m for m in gcs.of("ALTITUDE")}
    attitude = [m.body for m in sub.on("attitude")]
    assert all(not m.retain for m in sub.on("attitude"))
    matched = 0
    for a in attitude:
        assert set(a) == ATTITUDE_KEYS
        assert len(a["q"]) == 4 and math.fsum(c * c for c in a["q"]) == pytest.approx(1.0, abs=1e-6)
        assert -180.0 <= a["roll_deg"] <= 180.0 and -180.0 <= a["yaw_deg"] <= 180.0
        assert -90.0 <= a["pitch_deg"] <= 90.0
        euler = np.degrees(quat_to_euler(tuple(a["q"])))
        assert a["roll_deg"] == pytest.approx(euler[0], abs=1e-3)
        assert a["pitch_deg"] == pytest.approx(euler[1], abs=1e-3)
        assert set(a["sigma_deg"]) == {"roll", "pitch", "yaw"}
        assert all(isinstance(v, float | int) and v >= 0 for v in a["sigma_deg"].values())
        assert isinstance(a["valid"], bool) and isinstance(a["heading_valid"], bool)
        ms = int(a["t_s"] * 1000.0 + 0.5)
        mav = aq.get(ms) or aq.get(ms - 1)
        if mav is not None:
            assert a["q"] == pytest.approx([mav.q1, mav.q2, mav.q3, mav.q4], abs=1e-6)
            matched += 1
    assert matched > 100 and attitude[-1]["valid"] is True
    # attitude at the MAVLink rate: 50 Hz of sample time (between the burst replays)
    t_att = np.array([a["t_s"] for a in attitude if a["t_s"] < 6.0])
    assert (len(t_att) - 1) / (t_att[-1] - t_att[0]) == pytest.approx(50.0, rel=0.1)

    altitude = [m.body for m in sub.on("altitude")]
    assert len(altitude) > 20
    for h in altitude:
        assert set(h) == {
            "t_s", "amsl_m", "amsl_from_gnss", "pressure_altitude_m", "relative_m", "climb_m_s", "sigma_m",
            "valid",
        }  # fmt: skip
        mav = alt_by_t.get(int(h["t_s"] * 1000.0 + 0.5))
        if mav is not None:
            assert h["amsl_m"] == pytest.approx(mav.altitude_amsl, abs=2e-3)
            assert h["pressure_altitude_m"] == pytest.approx(mav.altitude_monotonic, abs=2e-3)
            assert h["relative_m"] == pytest.approx(mav.altitude_relative, abs=2e-3)
        if h["t_s"] > 5.0:
            truth = float(np.interp(h["t_s"], run.truth.t_s, run.truth.alt_m))
            assert abs(h["amsl_m"] - truth) < 3.0, (h, truth)
            assert h["valid"] is True and h["sigma_m"] > 0

    health = [m.body for m in sub.on("health")]
    assert len(health) >= 3
    for h in health:
        assert set(h) == {"t_s", "mode", "flags", "counters", "aid", "faults", "calibration", "selftest"}
        assert h["calibration"]["ok"] is False and h["calibration"]["reason"] == "not_configured"
        assert h["faults"] == [] or all(isinstance(f["name"], str) for f in h["faults"])
        assert isinstance(h["mode"], str) and h["mode"]
        for name in h["flags"]:
            assert isinstance(HealthFlags[name], HealthFlags)
        assert h["counters"] and all(isinstance(v, int) for v in h["counters"].values())
        assert set(h["aid"]) == AID_SOURCES
        for entry in h["aid"].values():
            assert set(entry) == {"test_ratio", "fused", "rejected", "reason"}
            assert isinstance(entry["fused"], bool) and isinstance(entry["rejected"], bool)
            assert entry["reason"] is None or isinstance(entry["reason"], str)
    assert "ATTITUDE_VALID" in health[-1]["flags"]
    assert health[-1]["counters"]["rx_messages"] > health[0]["counters"]["rx_messages"]

    # ---- status: online (retained) on each connection, counted; offline on the clean exit
    status = sub.on("status")
    online = [m.body for m in status if m.body["state"] == "online"]
    assert status[0].body["state"] == "online"
    assert len(retained) == 1 and retained[0].retain, retained
    assert retained[0].body["state"] == "online" and retained[0].body["connects"] == 2
    assert set(online[0]) == {"state", "client_id", "t_unix_s", "connects"}
    assert [o["connects"] for o in online] == [1, 2], online
    assert len({o["client_id"] for o in online}) == 1  # the same client id across reconnections
    assert status[-1].body["state"] == "offline" and status[-1].body["reason"] == "shutdown"

    # ---- MQTT resumed: telemetry after the restart, in order, starting with what was queued
    after = [m.body["t_s"] for m in sub.on("attitude", since=marks["restart"])]
    assert len(after) > 50
    assert np.all(np.diff(after) > 0), "telemetry after reconnection out of order"
    last_before_kill = max(m.body["t_s"] for m in sub.on("attitude") if m.t_mono < marks["kill"])
    outage_sample_s = SPEED * (marks["restart"] - marks["kill"])
    assert after[0] < last_before_kill + outage_sample_s, "nothing queued during the outage was delivered"
    assert after[-1] > last_before_kill + outage_sample_s  # and live telemetry after it
    print(
        f"MQTT resumed {marks['resumed'] - marks['restart']:.1f} s after the restart; "
        f"first t_s after it {after[0]:.2f} (last before the kill {last_before_kill:.2f})"
    )


def test_a_ground_station_switching_mavlink_outputs_off_leaves_mqtt_alone(
    make_broker: Callable[..., Broker], start_service: Callable[..., ServiceProcess]
) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    broker = make_broker()
    run = simulate("maneuver", seed=SEED, duration_s=DURATION_S)
    p_in = free_udp_port()
    gcs = Gcs(free_udp_port())
    start_service(
        "--input", f"udpin:{HOST}:{p_in}", "--out", f"udpout:{HOST}:{gcs.port}", "--set", "system_id=1",
        "--mqtt", broker.url(PREFIX), *site_overrides(run),
    )  # fmt: skip
    feeder = start_feeder(p_in, duration_s=DURATION_S, speed=SPEED, seed=SEED)
    marks: dict[str, float] = {}
    off = (mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink2.MAVLINK_MSG_ID_ALTITUDE)

    async def scenario() -> MqttSubscriber:
        async with subscribed(broker.port, f"{PREFIX}/#") as sub:
            await sub.wait_for(
                lambda: len(sub.on("altitude")) > 5 and gcs.peer is not None, 25.0, "altitude and MAVLink"
            )
            # WHEN a ground station turns ATTITUDE_QUATERNION and ALTITUDE off (interval -1)
            for msg_id in off:
                gcs.send(command_long(gcs, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1))
            marks["sent"] = time.monotonic()
            await asyncio.sleep(1.0)
            marks["from"] = time.monotonic()
            await asyncio.sleep(3.0)
            marks["to"] = time.monotonic()
        return sub

    try:
        with GcsThread(gcs):
            sub = asyncio.run(asyncio.wait_for(scenario(), 60.0))
    finally:
        stop_process(feeder)
        gcs.close()

    # THEN both commands were accepted and MAVLink stopped sending them
    set_interval = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    acks = [a for a in gcs.of("COMMAND_ACK", since=marks["sent"]) if a.command == set_interval]
    assert [a.result for a in acks] == [mavlink2.MAV_RESULT_ACCEPTED] * 2, acks
    assert gcs.of("ATTITUDE_QUATERNION", since=marks["from"]) == []
    assert gcs.of("ALTITUDE", since=marks["from"]) == []
    assert gcs.of("ATTITUDE", since=marks["from"]), "the other outputs go on"
    # AND MQTT attitude and altitude go on at their configured rates (50 and 10 Hz of sample time)
    for topic, rate_hz in (("attitude", 50.0), ("altitude", 10.0)):
        t = np.array([m.body["t_s"] for m in sub.on(topic) if marks["from"] <= m.t_mono <= marks["to"]])
        assert len(t) > 10, (topic, len(t))
        assert (len(t) - 1) / (t[-1] - t[0]) == pytest.approx(rate_hz, rel=0.1), topic
