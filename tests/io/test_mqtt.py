"""MQTT publisher specs against a real mosquitto on loopback (each test its own broker and port).

GIVEN a real broker and a real aiomqtt subscriber, WHEN the publisher runs (and the broker dies,
stalls, restarts, refuses credentials, or the publisher process is SIGKILLed), THEN the documented
JSON arrives, the retained status tells online/offline, the caller never stalls, and every drop,
attempt and error is counted.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import math
import os
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any, TypeVar

import pytest

# The broker fixtures (make_broker, broker) live in conftest.py, shared with test_service_mqtt.py.
from conftest import (
    HOST,
    MOSQUITTO,
    Broker,
    Received,
    free_port,
    strict_json,
    subscribed,
)
from still_vehicle import still_estimator

from mav_ahrs import EstimatorOutput, HealthFlags
from mav_ahrs.config import load_config
from mav_ahrs.io.mqtt import (
    MqttPublisher,
    altitude_payload,
    attitude_payload,
    encode_json,
    flag_names,
    health_payload,
    parse_mqtt_url,
)

MOSQUITTO_PASSWD = "/usr/bin/mosquitto_passwd"
T = TypeVar("T")

needs_mosquitto = pytest.mark.skipif(
    not os.access(MOSQUITTO, os.X_OK),
    reason=f"mosquitto broker not installed at {MOSQUITTO} (Debian package 'mosquitto'; scripts/setup)",
)


# --------------------------------------------------------------------------------------------------
# Helpers: broker process, subscriber, estimator output


async def retained_status(port: int, prefix: str, **client_kwargs: Any) -> Received:
    """What a subscriber arriving now sees on ``prefix/status`` (the retained message)."""
    async with subscribed(port, f"{prefix}/status", **client_kwargs) as sub:
        await sub.wait_for(lambda: bool(sub.messages), 3.0, "the retained status")
        return sub.messages[0]


def run(coro: Coroutine[Any, Any, T], timeout_s: float = 20.0) -> T:
    async def guarded() -> T:
        async with asyncio.timeout(timeout_s):
            return await coro

    return asyncio.run(guarded())


@functools.cache
def aligned_output() -> EstimatorOutput:
    """A real solution: an estimator aligned on 3 s of constant (still, level-ish) samples."""
    est = still_estimator(3.0)
    assert est.aligned
    return est.output()


async def until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.01)


# --------------------------------------------------------------------------------------------------
# Pure parts: URL and payloads


def test_url_parsing_defaults_and_errors() -> None:
    u = parse_mqtt_url("mqtt://broker.local/uav1/ahrs/")
    assert (u.host, u.port, u.prefix, u.tls) == ("broker.local", 1883, "uav1/ahrs", False)
    u = parse_mqtt_url("mqtts://pilot:s%40cret@10.0.0.2:9883/ahrs")
    assert (u.host, u.port, u.prefix, u.tls, u.username, u.password) == (
        "10.0.0.2",
        9883,
        "ahrs",
        True,
        "pilot",
        "s@cret",
    )
    assert parse_mqtt_url("mqtts://[::1]").port == 8883
    # one prefix rule for the config and the publisher: no path publishes under mav-ahrs/, not the root
    assert MqttPublisher("mqtt://h").topic("attitude") == "mav-ahrs/attitude"
    assert MqttPublisher("mqtt://h/").topic("attitude") == "mav-ahrs/attitude"
    for url in ("mqtt://user:pass@h", "mqtt://user:pass@h/", "mqtt://user:pass@h:1884/x/y"):
        endpoint = load_config(None, [f"mqtt.url={url}"]).mqtt.endpoint
        assert endpoint is not None and (endpoint.username, endpoint.password) == ("user", "pass")
        assert endpoint.prefix == MqttPublisher(url).prefix, url
    for bad in (
        "tcp://h:1883/x",
        "mqtt:///x",
        "mqtt://h:99999/x",
        "mqtt://h/a/#",
        "mqtt://h/a//b",
        "mqtt://h:0/x",
    ):
        with pytest.raises(ValueError, match="MQTT URL"):
            parse_mqtt_url(bad)
    with pytest.raises(ValueError, match="mqtts"):
        MqttPublisher("mqtt://h/x", ca_file="/etc/ssl/certs/ca-certificates.crt")


def test_nan_and_inf_become_null_never_nan() -> None:
    # GIVEN a real output with non-finite values injected in every kind of field
    good = aligned_output()
    name = next(iter(good.aid_status))
    aid = dict(good.aid_status)
    aid[name] = dataclasses.replace(good.aid_status[name], test_ratio=math.nan)
    bad = dataclasses.replace(
        good,
        quaternion_wxyz=(math.nan, 0.0, 0.0, 0.0),
        euler_rad=(math.inf, 0.1, -math.inf),
        altitude_amsl_m=math.nan,
        climb_rate_m_s=math.inf,
        sigma_yaw_rad=math.nan,
        aid_status=aid,
    )
    # WHEN encoded
    att, alt, hea = attitude_payload(bad), altitude_payload(bad), health_payload(bad, {"x": 1}, "run")
    # THEN each becomes null and the JSON is strictly standard
    assert att["q"][0] is None and att["q"][1:] == [0.0, 0.0, 0.0]
    assert att["roll_deg"] is None and att["yaw_deg"] is None
    assert att["pitch_deg"] == pytest.approx(math.degrees(0.1), abs=1e-4)
    assert att["sigma_deg"]["yaw"] is None
    assert alt["amsl_m"] is None and alt["climb_m_s"] is None and alt["relative_m"] is not None
    assert hea["aid"][name]["test_ratio"] is None
    for payload in (att, alt, hea, {"nested": [1.0, math.inf, {"y": -math.inf, "z": (math.nan,)}]}):
        text = encode_json(payload).decode()
        assert "NaN" not in text and "Infinity" not in text
        strict_json(text.encode())
    assert strict_json(encode_json({"nested": [1.0, math.inf, {"y": -math.inf}]})) == {
        "nested": [1.0, None, {"y": None}]
    }


@needs_mosquitto
def test_nan_arrives_as_null_through_the_broker(broker: Broker) -> None:
    async def scenario() -> None:
        async with subscribed(broker.port, "nan/#") as sub:
            async with MqttPublisher(broker.url("nan"), reconnect_min_s=0.05) as pub:
                bad = dataclasses.replace(aligned_output(), altitude_amsl_m=math.nan, sigma_roll_rad=math.inf)
                pub.publish_nowait("altitude", altitude_payload(bad))
                pub.publish_nowait("attitude", attitude_payload(bad))
                # Unencodable payloads and bad topics are dropped and counted, never raised
                pub.publish_nowait("attitude", {"x": object()})
                pub.publish_nowait("a/#", {"x": 1})
                await sub.wait_for(
                    lambda: bool(sub.on("altitude")) and bool(sub.on("attitude")), 5, "payloads"
                )
                assert pub.counters["dropped_invalid"] == 2
        assert sub.on("altitude")[0].body["amsl_m"] is None  # strict_json already refused any NaN
        assert sub.on("attitude")[0].body["sigma_deg"]["roll"] is None

    run(scenario())


# --------------------------------------------------------------------------------------------------
# Against the broker


@needs_mosquitto
def test_messages_arrive_with_the_documented_schema(broker: Broker) -> None:
    out = aligned_output()
    counters = {"imu_rx": 600, "mag_rx": 150}

    async def scenario() -> None:
        async with subscribed(broker.port, "uav1/ahrs/#") as sub:
            async with MqttPublisher(broker.url("uav1/ahrs"), reconnect_min_s=0.05) as pub:
                pub.publish_nowait("attitude", attitude_payload(out))
                pub.publish_nowait("altitude", altitude_payload(out))
                pub.publish_nowait("health", health_payload(out, counters, "running"))
                await sub.wait_for(
                    lambda: all(sub.on(t) for t in ("attitude", "altitude", "health", "status")),
                    5,
                    "all topics",
                )
                assert pub.connected
                # A subscriber arriving later still sees the retained online status
                late = await retained_status(broker.port, "uav1/ahrs")
                assert late.retain and late.body["state"] == "online"
                assert late.body["client_id"] == pub.client_id
                assert pub.counters["published"] == 3 and pub.counters["connects"] == 1
            await sub.wait_for(lambda: sub.on("status")[-1].body["state"] == "offline", 3, "offline on exit")

        assert {m.topic for m in sub.messages} == {
            f"uav1/ahrs/{t}" for t in ("attitude", "altitude", "health", "status")
        }
        att = sub.on("attitude")[0].body
        assert set(att) == {
            "t_s",
            "q",
            "roll_deg",
            "pitch_deg",
            "yaw_deg",
            "sigma_deg",
            "valid",
            "heading_valid",
        }
        assert att["t_s"] == pytest.approx(out.time_s)
        assert len(att["q"]) == 4 and math.fsum(c * c for c in att["q"]) == pytest.approx(1.0, abs=1e-6)
        assert att["q"] == pytest.approx(list(out.quaternion_wxyz), abs=1e-7)
        for key, rad in zip(("roll_deg", "pitch_deg", "yaw_deg"), out.euler_rad, strict=True):
            assert att[key] == pytest.approx(math.degrees(rad), abs=1e-3)
        assert set(att["sigma_deg"]) == {"roll", "pitch", "yaw"}
        assert att["sigma_deg"]["yaw"] == pytest.approx(math.degrees(out.sigma_yaw_rad), abs=1e-3)
        assert att["valid"] is out.attitude_valid and att["heading_valid"] is out.heading_valid

        alt = sub.on("altitude")[0].body
        assert set(alt) == {
            "t_s", "amsl_m", "amsl_from_gnss", "pressure_altitude_m", "relative_m", "climb_m_s", "sigma_m",
            "valid",
        }  # fmt: skip
        assert alt["amsl_m"] == pytest.approx(out.altitude_amsl_m, abs=1e-3)
        assert alt["pressure_altitude_m"] == pytest.approx(out.pressure_altitude_m, abs=1e-3)
        assert alt["amsl_from_gnss"] is bool(out.flags & HealthFlags.AMSL_FROM_GNSS)
        assert alt["relative_m"] == pytest.approx(out.altitude_relative_m, abs=1e-3)
        assert alt["climb_m_s"] == pytest.approx(out.climb_rate_m_s, abs=1e-3)
        assert alt["sigma_m"] == pytest.approx(out.sigma_altitude_m, abs=1e-3)
        assert alt["valid"] is out.altitude_valid

        hea = sub.on("health")[0].body
        assert set(hea) == {"t_s", "mode", "flags", "counters", "aid", "faults"}
        assert hea["mode"] == "running" and hea["counters"] == counters
        assert hea["flags"] == flag_names(out.flags) and hea["flags"]
        rebuilt = HealthFlags.NONE
        for flag in hea["flags"]:
            rebuilt |= HealthFlags[flag]
        assert rebuilt == out.flags
        assert set(hea["aid"]) == set(out.aid_status) and hea["aid"]
        for name, entry in hea["aid"].items():
            assert set(entry) == {"test_ratio", "fused", "rejected", "reason"}
            assert entry["fused"] is out.aid_status[name].fused
            assert entry["reason"] == (out.aid_status[name].reject_reason or None)

        status = sub.on("status")
        assert status[0].body["state"] == "online"
        assert status[-1].body["state"] == "offline"  # the clean exit, seen live

    run(scenario())


@needs_mosquitto
def test_queue_before_connect_keeps_the_newest_and_counts_the_oldest(broker: Broker) -> None:
    async def scenario() -> None:
        async with subscribed(broker.port, "q/attitude") as sub:
            pub = MqttPublisher(broker.url("q"), queue_size=10, reconnect_min_s=0.05)
            for seq in range(30):  # not entered yet: nothing is sent
                pub.publish_nowait("attitude", {"seq": seq})
            assert pub.counters["dropped_queue_full"] == 20 and pub.queued == 10
            async with pub:
                await sub.wait_for(lambda: len(sub.messages) >= 10, 5, "the queued messages")
                await asyncio.sleep(0.1)
        assert [m.body["seq"] for m in sub.messages] == list(range(20, 30))
        assert pub.counters["published"] == 10 and pub.queued == 0

    run(scenario())


@needs_mosquitto
def test_broker_killed_and_restarted_caller_never_stalls_and_mqtt_resumes(broker: Broker) -> None:
    queue_size = 20
    period_s = 0.02  # 50 Hz, as the estimator's attitude output

    async def scenario() -> None:
        pub = MqttPublisher(broker.url("k"), queue_size=queue_size, reconnect_min_s=0.05, reconnect_max_s=0.4)
        call_s: list[float] = []
        late_s: list[float] = []
        seq = 0
        phase = {"name": "up"}
        sent_during_outage = 0

        async with subscribed(broker.port, "k/#") as sub, pub:
            next_t = time.monotonic()
            stop = asyncio.Event()

            async def producer() -> None:
                nonlocal seq, next_t, sent_during_outage
                while not stop.is_set():
                    now = time.monotonic()
                    late_s.append(now - next_t)
                    t0 = time.perf_counter()
                    pub.publish_nowait("attitude", {"seq": seq, "phase": phase["name"]})
                    call_s.append(time.perf_counter() - t0)
                    if phase["name"] == "down":
                        sent_during_outage += 1
                    seq += 1
                    next_t += period_s
                    await asyncio.sleep(max(0.0, next_t - time.monotonic()))

            producing = asyncio.create_task(producer())
            await sub.wait_for(lambda: len(sub.on("attitude")) >= 10, 5, "messages before the kill")

            # WHEN the broker is SIGKILLed (from a thread, so this loop only measures)
            phase["name"] = "down"
            await asyncio.to_thread(broker.kill)
            await until(lambda: not pub.connected, 2, "the publisher to notice")
            await asyncio.sleep(1.5)
            dropped_while_down = pub.counters["dropped_queue_full"]
            refused_attempts = pub.counters["connect_attempts"]
            # ... and restarted on the same port
            seq_at_restart = seq
            phase["name"] = "restarted"
            await asyncio.to_thread(broker.start)
            t_restart = time.monotonic()
            await sub.wait_for(
                lambda: any(m.body["seq"] > seq_at_restart for m in sub.on("attitude")),
                5,
                "messages after restart",
            )
            resume_s = time.monotonic() - t_restart
            await sub.wait_for(
                lambda: any(m.t_mono > t_restart and m.body["state"] == "online" for m in sub.on("status")),
                2,
                "the online status again",
            )
            stop.set()
            await producing

        # THEN the caller never stalled: each publish_nowait took microseconds, the 50 Hz loop kept time
        print(
            f"\npublish_nowait max {max(call_s) * 1e6:.0f} us, loop lateness max {max(late_s) * 1e3:.1f} ms,"
            f" {len(call_s)} iterations; resumed {resume_s:.2f} s after restart; counters {pub.counters}"
        )
        assert max(call_s) < 0.05  # generous: a blocking publish would take the connect timeout
        # Generous: a stall on the broker (connect timeout 5 s, back-off) would be seconds; a loaded
        # 2-core CI box can delay a 50 Hz tick by ~0.1 s on its own.
        assert max(late_s) < 0.5
        # ... the overflow of the small queue was counted (all but the newest queue_size of the outage)
        assert sent_during_outage >= 60
        assert dropped_while_down >= 1
        assert pub.counters["dropped_queue_full"] >= sent_during_outage - queue_size - 2
        assert pub.counters["dropped_queue_full"] <= seq
        # ... the reconnection is counted, with back-off attempts refused in between
        assert pub.counters["connects"] == 2 and pub.counters["disconnects"] == 1
        assert refused_attempts >= 3 and pub.counters["errors"] >= refused_attempts - 1
        # ... and no message from before the kill arrived twice or out of order
        seqs = [m.body["seq"] for m in sub.on("attitude")]
        assert seqs == sorted(set(seqs))

    run(scenario(), timeout_s=30)


@needs_mosquitto
def test_stalled_broker_never_stalls_the_caller(broker: Broker) -> None:
    """A SIGSTOPped broker stops reading: the sender blocks on a full socket, the caller does not."""
    queue_size, n = 10, 60

    async def scenario() -> None:
        async with subscribed(broker.port, "s/#") as sub:
            async with MqttPublisher(broker.url("s"), queue_size=queue_size, reconnect_min_s=0.05) as pub:
                await until(lambda: pub.connected, 5, "connection")
                broker.signal(signal.SIGSTOP)
                blob = "x" * 500_000  # fills the loopback socket buffers within a few messages
                worst_call = worst_late = 0.0
                for seq in range(n):  # 1.2 s at 50 Hz
                    t0 = time.perf_counter()
                    pub.publish_nowait("blob", {"seq": seq, "blob": blob})
                    worst_call = max(worst_call, time.perf_counter() - t0)
                    # Each sleep's overshoot, not lateness against a fixed schedule: on a loaded machine
                    # a 500 kB JSON encoding alone can take longer than the 20 ms period, and that sums.
                    wake = time.monotonic() + 0.02
                    await asyncio.sleep(0.02)
                    worst_late = max(worst_late, time.monotonic() - wake)
                dropped = pub.counters["dropped_queue_full"]
                broker.signal(signal.SIGCONT)
                await sub.wait_for(
                    lambda: any(m.body["seq"] == n - 1 for m in sub.on("blob")), 10, "the last"
                )
                received = {m.body["seq"] for m in sub.on("blob")}
                counters = dict(pub.counters)
        print(
            f"\nstalled broker: publish_nowait (500 kB JSON) max {worst_call * 1e3:.2f} ms,"
            f" sleep overshoot max {worst_late * 1e3:.1f} ms, dropped {dropped} of {n} while stopped;"
            f" counters {counters}"
        )
        # A sender that blocked the loop would hold it until SIGCONT, after this loop: never. CI (two
        # loaded cores) saw one call take 89 ms, so the bounds are generous and still catch that.
        assert worst_call < 0.25 and worst_late < 0.5
        # THEN the sender was stuck (a free sender at 50 Hz never fills a queue) and the queue shed the oldest
        assert dropped >= 10
        assert set(range(n - queue_size, n)) <= received  # the newest queue_size all got through
        assert counters["published"] + counters["dropped_queue_full"] == n  # every message accounted for
        assert counters["disconnects"] == 0 and counters["errors"] == 0

    run(scenario())


LAST_WILL_CHILD = """
import asyncio, sys
from mav_ahrs.io.mqtt import MqttPublisher

async def main() -> None:
    async with MqttPublisher(sys.argv[1], reconnect_min_s=0.05) as pub:
        while not pub.connected:
            await asyncio.sleep(0.01)
        print("connected", flush=True)
        await asyncio.sleep(60)

asyncio.run(main())
"""


@needs_mosquitto
def test_last_will_offline_when_killed_and_offline_on_clean_exit(broker: Broker) -> None:
    async def scenario() -> None:
        # GIVEN a publisher in its own process, online
        child = await asyncio.create_subprocess_exec(
            sys.executable, "-c", LAST_WILL_CHILD, broker.url("w"), stdout=asyncio.subprocess.PIPE
        )
        try:
            assert child.stdout is not None
            line = await asyncio.wait_for(child.stdout.readline(), 10)
            assert line.strip() == b"connected"
            online = await retained_status(broker.port, "w")
            assert online.retain and online.body["state"] == "online"
            # WHEN it is SIGKILLed (no DISCONNECT is ever sent)
            async with subscribed(broker.port, "w/status") as sub:
                child.kill()
                await child.wait()
                await sub.wait_for(
                    lambda: any(m.body["state"] == "offline" for m in sub.messages), 5, "the will"
                )
        finally:
            if child.returncode is None:
                child.kill()
                await child.wait()
        # THEN the broker's last will left a retained offline
        will = await retained_status(broker.port, "w")
        assert will.retain and will.body == {"state": "offline", "reason": "connection_lost"}

        # GIVEN an in-process publisher online; WHEN it exits cleanly; THEN it leaves offline itself
        async with MqttPublisher(broker.url("w"), reconnect_min_s=0.05) as pub:
            await until(lambda: pub.connected, 5, "connection")
            assert (await retained_status(broker.port, "w")).body["state"] == "online"
        t0 = time.monotonic()
        clean = await retained_status(broker.port, "w")
        assert clean.retain and clean.body["state"] == "offline" and clean.body["reason"] == "shutdown"
        assert time.monotonic() - t0 < 2
        assert pub.counters["errors"] == 0 and not pub.connected

    run(scenario())


@needs_mosquitto
def test_username_password(make_broker: Callable[..., Broker], tmp_path: Path) -> None:
    if not os.access(MOSQUITTO_PASSWD, os.X_OK):
        pytest.skip(f"{MOSQUITTO_PASSWD} not installed")
    pwfile = tmp_path / "passwd"
    subprocess.run(
        [MOSQUITTO_PASSWD, "-b", "-c", str(pwfile), "pilot", "s3cret"], check=True, capture_output=True
    )
    broker = make_broker(f"allow_anonymous false\npassword_file {pwfile}\n")
    creds = {"username": "pilot", "password": "s3cret"}

    async def scenario() -> None:
        async with subscribed(broker.port, "auth/#", **creds) as sub:
            # Right credentials: connects and publishes
            async with MqttPublisher(
                broker.url("auth"), username="pilot", password="s3cret", reconnect_min_s=0.05
            ) as good:
                good.publish_nowait("health", {"ok": True})
                await sub.wait_for(lambda: bool(sub.on("health")), 5, "an authenticated message")
            assert good.counters["connects"] == 1 and good.counters["errors"] == 0

            # The same credentials in the URL only (mqtt://user:pass@host/x, as docs/mqtt.md has it)
            in_url = broker.url("auth").replace("mqtt://", "mqtt://pilot:s3cret@", 1)
            async with MqttPublisher(in_url, reconnect_min_s=0.05) as from_url:
                from_url.publish_nowait("altitude", {"ok": True})
                await sub.wait_for(lambda: bool(sub.on("altitude")), 5, "a message authenticated by the URL")
            assert from_url.counters["connects"] == 1 and from_url.counters["errors"] == 0

            # Wrong credentials (and none at all): refused, counted, retried with back-off, no crash
            for user, password in (("pilot", "wrong"), (None, None)):
                t0 = time.monotonic()
                async with MqttPublisher(
                    broker.url("auth"),
                    username=user,
                    password=password,
                    reconnect_min_s=0.05,
                    reconnect_max_s=0.2,
                ) as bad:
                    await asyncio.sleep(1.0)
                    bad.publish_nowait("health", {"ok": False})
                    assert not bad.connected
                exit_s = time.monotonic() - t0 - 1.0
                c = bad.counters
                print(f"\nrefused {user or 'anonymous'}/{password}: {c}, exit {exit_s * 1e3:.0f} ms")
                assert c["connects"] == 0 and c["published"] == 0 and bad.queued == 1
                assert (
                    c["connect_attempts"] >= 4
                )  # 0, 0.05, 0.15, 0.35, 0.55, 0.75, ...: retried, not given up
                assert c["connect_attempts"] <= 12  # ... but backed off (no busy loop)
                assert c["errors"] >= c["connect_attempts"] - 1
                assert exit_s < 1.0
            await asyncio.sleep(0.2)
            assert all(m.body.get("ok", True) for m in sub.on("health"))

    run(scenario())


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@needs_mosquitto
@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl CLI not installed (to make test certificates)"
)
def test_tls_with_ca_file_and_insecure(make_broker: Callable[..., Broker], tmp_path: Path) -> None:
    # A private CA and a server certificate that does NOT name 127.0.0.1 (so hostname checks fail)
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl(
        "req",
        "-x509",
        *ec,
        "-keyout",
        "ca.key",
        "-out",
        "ca.crt",
        "-days",
        "2",
        "-subj",
        "/CN=test CA",
        cwd=tmp_path,
    )
    _openssl("req", *ec, "-keyout", "srv.key", "-out", "srv.csr", "-subj", "/CN=mqtt.invalid", cwd=tmp_path)
    (tmp_path / "ext").write_text("subjectAltName=DNS:mqtt.invalid\n")
    _openssl(
        "x509", "-req", "-in", "srv.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "srv.crt", "-days", "2", "-extfile", "ext", cwd=tmp_path,
    )  # fmt: skip
    ca = str(tmp_path / "ca.crt")
    broker = make_broker(
        f"allow_anonymous true\ncafile {ca}\n"
        f"certfile {tmp_path / 'srv.crt'}\nkeyfile {tmp_path / 'srv.key'}\n"
    )
    sub_ctx = ssl.create_default_context(cafile=ca)
    sub_ctx.check_hostname = False

    async def scenario() -> None:
        async with subscribed(broker.port, "tls/#", tls_context=sub_ctx) as sub:
            url = broker.url("tls", scheme="mqtts")
            # The CA verifies the chain but the name does not match: refused unless insecure
            for ca_file, insecure in ((ca, False), (None, True)):  # second: system CAs do not know ours
                async with MqttPublisher(
                    url, ca_file=ca_file, insecure=insecure, reconnect_min_s=0.05, reconnect_max_s=0.1
                ) as bad:
                    await asyncio.sleep(0.4)
                assert bad.counters["connects"] == 0 and bad.counters["errors"] >= 2, (ca_file, insecure)
            async with MqttPublisher(url, ca_file=ca, insecure=True, reconnect_min_s=0.05) as good:
                good.publish_nowait("attitude", {"tls": True})
                await sub.wait_for(lambda: bool(sub.on("attitude")), 5, "a message over TLS")
            assert good.counters["connects"] == 1 and good.counters["errors"] == 0
        assert sub.on("attitude")[0].body == {"tls": True}

    run(scenario())


def test_never_raises_without_a_running_broker() -> None:
    """No broker at all (a closed port): enter, publish, exit; nothing raises and exit is prompt."""

    async def scenario() -> None:
        pub = MqttPublisher(f"mqtt://{HOST}:{free_port()}/none", queue_size=5, reconnect_min_s=0.05)
        async with pub:
            for i in range(8):
                pub.publish_nowait("attitude", {"i": i, "v": math.nan})
            await asyncio.sleep(0.3)
        assert pub.counters["connects"] == 0 and pub.counters["connect_attempts"] >= 2
        assert pub.counters["dropped_queue_full"] == 3 and pub.queued == 5

    t0 = time.monotonic()
    run(scenario())
    assert time.monotonic() - t0 < 2.0


def test_silent_server_never_stalls_and_exit_is_prompt() -> None:
    """A TCP peer that accepts but never answers CONNECT (a hung broker): no stall, exit within ~1 s."""

    async def scenario() -> tuple[float, float, dict[str, int]]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as silent:
            silent.bind((HOST, 0))
            silent.listen(8)  # the kernel completes the handshake; nobody ever reads
            port = silent.getsockname()[1]
            pub = MqttPublisher(f"mqtt://{HOST}:{port}/hung", reconnect_min_s=0.05)
            worst = 0.0
            async with pub:
                for i in range(25):
                    t0 = time.perf_counter()
                    pub.publish_nowait("attitude", {"i": i})
                    worst = max(worst, time.perf_counter() - t0)
                    await asyncio.sleep(0.02)
                t_exit = time.monotonic()
            return worst, time.monotonic() - t_exit, dict(pub.counters)

    worst, exit_s, counters = run(scenario())
    print(f"\nsilent server: publish_nowait max {worst * 1e6:.0f} us, exit {exit_s:.2f} s, {counters}")
    assert worst < 0.05  # generous: a blocking publish would take the connect timeout
    assert exit_s < 3.0  # the 1 s grace, not the 5 s connect timeout (generous for a loaded box)
    assert counters["connect_attempts"] == 1 and counters["connects"] == 0
