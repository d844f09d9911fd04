"""Signed factory writes (issue #9): the timestamp starts from the wall clock, is shared by every link and
persisted across restarts; replays, old, zero, far-future, wrong-key and unsigned frames are refused;
no unsigned message changes the factory session. In-process services with real files, plus one
restart over real UDP."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import CaptureLink
from peers import mav, signing_now
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import load_config
from mav_ahrs.io.mavlink import signing
from mav_ahrs.io.samples import ImuSample
from mav_ahrs.service import Service
from mav_ahrs.service.mode_machine import Mode

KEY = bytes(range(32))
WRONG = bytes(range(1, 33))


class OtherLink:
    """A second input link (in-process): its own parser, datagram framing."""

    datagrams = True
    name = "other"


def factory(tmp_path: Path) -> tuple[Service, CaptureLink]:
    cfg = load_config(
        None,
        [
            "system_id=1",
            f"params_file={json.dumps(str(tmp_path / 'params.json'))}",
            "factory=true",
            f"factory_key_hex={KEY.hex()}",
        ],
    )
    service = Service(cfg)
    capture = CaptureLink()
    service._outputs.append(capture)  # type: ignore[arg-type]
    heartbeat(service, armed=False)  # the source: system 1, component 1
    for i in range(1000):
        service.push_sample(ImuSample(i * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665)))
        if service.modes.mode is not Mode.POWER_ON:
            break
    assert service.modes.mode is Mode.FACTORY
    return service, capture


def heartbeat(service: Service, armed: bool, key: bytes | None = None, system: int = 1) -> None:
    ap = mav(system, 1, key)
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    hb = ap.heartbeat_encode(2, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 0, 3)
    service.feed_bytes(hb.pack(ap))


def param_set(
    value: float,
    key: bytes | None = KEY,
    ts: int | None = None,
    system: int = 255,
    link_id: int = 0,
    dt_s: float = 0.0,
) -> bytes:
    """A PARAM_SET from a GCS; ``ts`` (signing units) or ``dt_s`` from now."""
    g = mav(system, 190, key, ts if ts is not None else signing_now() + int(dt_s * 100_000))
    if key is not None:
        g.signing.link_id = link_id
    return bytes(g.param_set_encode(1, 200, b"AHRS_MAG_GATE", value, mavlink2.MAV_PARAM_TYPE_REAL32).pack(g))


def accepted(service: Service, frame: bytes, link: Any = None) -> bool:
    before = service.stats.counters["param_set_accepted"]
    service.feed_bytes(frame, link)
    return bool(service.stats.counters["param_set_accepted"] > before)


def flip(frame: bytes, index: int) -> bytes:
    b = bytearray(frame)
    b[index] ^= 0x01
    return bytes(b)


# ---------------------------------------------------------------------------- the cases, one table
def _cases() -> list[tuple[str, bool, Callable[[Service, Path], bool]]]:
    def first(value: float, **kw: Any) -> Callable[[Service, Path], bool]:
        return lambda s, _p: accepted(s, param_set(value, **kw))

    def after_one(make_second: Callable[[bytes], bytes], link: Any = None) -> Callable[[Service, Path], bool]:
        def run(s: Service, _p: Path) -> bool:
            f1 = param_set(4.1)
            assert accepted(s, f1)
            return accepted(s, make_second(f1), link)

        return run

    def after_restart(make_second: Callable[[bytes, int], bytes]) -> Callable[[Service, Path], bool]:
        def run(s: Service, p: Path) -> bool:
            ts = signing_now()
            f1 = param_set(4.1, ts=ts)
            assert accepted(s, f1)
            s2, _ = factory(p)  # the same params file: a restart
            return accepted(s2, make_second(f1, ts))

        return run

    def poisoned(s: Service, _p: Path) -> bool:
        forged = flip(param_set(4.2, dt_s=30.0), -1)  # a bad signature, 30 s ahead
        s.feed_bytes(forged)
        return accepted(s, param_set(4.3))  # the real one must still get through

    def mavlink1(s: Service, _p: Path) -> bool:
        g = mav(255, 190)
        g.WIRE_PROTOCOL_VERSION = "1.0"
        msg = g.param_set_encode(1, 200, b"AHRS_MAG_GATE", 4.4, mavlink2.MAV_PARAM_TYPE_REAL32)
        return accepted(s, bytes(msg.pack(g, force_mavlink1=True)))

    def corrupt_state(s: Service, p: Path) -> bool:
        (p / "params.json.signing.json").write_text("{not json")
        s2, _ = factory(p)
        return accepted(s2, param_set(4.5, dt_s=-7200.0))

    return [
        ("valid, now", True, first(4.1)),
        ("valid, 30 s ahead (clock skew)", True, first(4.1, dt_s=30.0)),
        ("valid, 50 s old, new stream", True, first(4.1, dt_s=-50.0)),
        ("second GCS (system 254), new stream", True, first(4.1, system=254)),
        ("valid after a restart", True, after_restart(lambda _f, ts: param_set(4.2, ts=ts + 10))),
        ("unsigned", False, first(4.1, key=None)),
        ("wrong key", False, first(4.1, key=WRONG)),
        ("zero timestamp", False, first(4.1, ts=0)),
        ("timestamp 1", False, first(4.1, ts=1)),
        ("far future (+1 day)", False, first(4.1, dt_s=86400.0)),
        ("far future (+10 min)", False, first(4.1, dt_s=600.0)),
        ("2 hours old, first of the session", False, first(4.1, dt_s=-7200.0)),
        ("2 minutes old, new stream", False, first(4.1, dt_s=-120.0)),
        ("replay, same session", False, after_one(lambda f: f)),
        (
            "older than the last accepted",
            False,
            after_one(lambda f: param_set(4.2, ts=signing.frame_timestamp(f) - 100)),
        ),
        (
            "same timestamp, other payload",
            False,
            after_one(lambda f: param_set(4.2, ts=signing.frame_timestamp(f))),
        ),
        ("replay on another link", False, after_one(lambda f: f, OtherLink())),
        (
            "replay with another link id",
            False,
            after_one(lambda f: param_set(4.1, ts=signing.frame_timestamp(f), link_id=1)),
        ),
        ("replay after a restart", False, after_restart(lambda f, _ts: f)),
        ("older frame after a restart", False, after_restart(lambda _f, ts: param_set(4.2, ts=ts - 100))),
        ("payload tampered", False, lambda s, _p: accepted(s, flip(param_set(4.1), 12))),
        ("timestamp tampered", False, lambda s, _p: accepted(s, flip(param_set(4.1), -8))),
        ("signature tampered", False, lambda s, _p: accepted(s, flip(param_set(4.1), -1))),
        ("signature truncated", False, lambda s, _p: accepted(s, param_set(4.1)[:-3])),
        ("MAVLink 1 (cannot be signed)", False, mavlink1),
        ("corrupt state file, 2 h old frame", False, corrupt_state),
        ("a forged future frame does not lock the GCS out", True, poisoned),
    ]


CASES = _cases()


@pytest.mark.parametrize(("name", "expected", "case"), CASES, ids=[c[0] for c in CASES])
def test_signing_case(
    tmp_path: Path, name: str, expected: bool, case: Callable[[Service, Path], bool]
) -> None:
    service, _ = factory(tmp_path)
    assert case(service, tmp_path) is expected, name


def test_the_signing_state_starts_from_the_wall_clock_and_is_persisted(tmp_path: Path) -> None:
    service, _ = factory(tmp_path)
    assert service.signing is not None
    assert abs(service.signing.timestamp - signing.wall_timestamp()) < 5 * 100_000
    ts = signing_now() + 20 * 100_000
    assert accepted(service, param_set(4.1, ts=ts))
    state = json.loads((tmp_path / "params.json.signing.json").read_text())
    assert state["streams"]["255/190"] == ts and state["timestamp"] >= ts
    s2, _ = factory(tmp_path)
    assert s2.signing is not None and s2.signing.timestamp >= ts


# ---------------------------------------------------------------------------- the factory session
def test_an_unsigned_armed_heartbeat_does_not_end_the_factory_session(tmp_path: Path) -> None:
    service, _ = factory(tmp_path)
    heartbeat(service, armed=True)  # unsigned, from system 1
    assert service.modes.mode is Mode.FACTORY
    assert not accepted(service, param_set(4.1))  # writes held while it stands
    heartbeat(service, armed=True, key=KEY, system=3)  # signed, but not the source
    assert service.modes.mode is Mode.FACTORY
    heartbeat(service, armed=False)
    assert accepted(service, param_set(4.2))
    assert service.stats.counters["factory_arm_unsigned"] == 1
    heartbeat(service, armed=True, key=KEY)  # signed, from the source: the session ends
    assert service.modes.mode is Mode.NORMAL


def test_unsigned_sensor_data_is_refused_when_required(tmp_path: Path) -> None:
    cfg = load_config(None, ["system_id=1", f"factory_key_hex={KEY.hex()}", "ingest.require_signed=true"])
    service = Service(cfg)
    for key in (None, WRONG, KEY):
        ap = mav(1, 1, key)
        for i in range(5):
            service.feed_bytes(
                bytes(
                    ap.raw_imu_encode((i + 1) * 10_000, 0, 0, -1000, 0, 0, 0, 230, 52, -530, 0, 2500).pack(ap)
                )
            )
    assert service.ingest.counters["unsigned_refused"] == 10
    assert service.ingest.counters["imu"] == 5


def test_signed_restart_replay_over_udp(tmp_path: Path, start_service: Callable[..., Any]) -> None:
    """Session 1 accepts a signed PARAM_SET over UDP; after a restart the captured frame is refused."""
    from conftest import HOST, Gcs, free_udp_port
    from peers import Autopilot

    params = tmp_path / "params.json"
    frame = param_set(4.7)
    results = []
    for session in range(2):
        p_in, p_gcs = free_udp_port(), free_udp_port()
        gcs = Gcs(p_gcs)
        svc = start_service(
            "--input", f"udpin:{HOST}:{p_in}", "--out", f"udpout:{HOST}:{p_gcs}", "--factory",
            "--set", "system_id=1", "--set", f"factory_key_hex={KEY.hex()}",
            "--set", f"params_file={json.dumps(str(params))}",
        )  # fmt: skip
        ap = Autopilot(p_in, seed=session)
        ap.start()
        try:
            assert gcs.pump(
                30.0, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == int(Mode.FACTORY)
            )
            gcs.sock.sendto(frame, (HOST, p_in))
            assert gcs.pump(10.0, lambda m: m.get_type() == "PARAM_VALUE")
            time.sleep(0.3)
        finally:
            ap.stop()
            gcs.close()
        assert svc.stop() == 0
        results.append(svc.final_counters()["counters"])
    assert results[0]["param_set_accepted"] == 1 and results[0]["signed_ok"] >= 1
    assert results[1]["param_set_accepted"] == 0 and results[1]["sig_replay"] == 1
