"""Robustness: the service stays up, its outputs stay finite and correct, and every case is counted.

The parsing cases drive ``Service.feed_bytes`` in-process (fast, deterministic): random bytes, truncated
frames and bad CRCs, unknown message ids, MAVLink 1 frames. A clean tail after the damage shows that the
service is back to normal. "Counted" means: every autopilot frame is either received or counted lost
(``rx_seq_lost``, from the MAVLink sequence), and the damage itself shows up (``rx_bad_data``,
``rx_mavlink1``, ``UNKNOWN_<id>`` in ``rx_by_type`` and ``ignored_type`` in the ingest counters).

The flood runs the real thing: ``mav-ahrs run`` as a subprocess and a separate sender process pacing a
2000 Hz RAW_IMU stream (10x the nominal 200 Hz) over loopback UDP for the full 30 s, with 2 % upstream
loss. Memory (VmRSS) stays bounded, ATTITUDE_QUATERNION keeps its rate, and the drops are reported in
SYS_STATUS drop_rate_comm and in the final counters logged at SIGINT.
"""

from __future__ import annotations

import functools
import json
import math
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from conftest import HOST, Gcs, ServiceProcess, free_udp_port, site_overrides
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.generator.mavcrc import x25crc

from mav_ahrs.config import load_config, parse_connection
from mav_ahrs.core.rotation import quat_to_euler, wrap_pi
from mav_ahrs.io.transports import Link
from mav_ahrs.service import Service
from sitl import simulate
from sitl.mavlink_out import Packet, encode_run

SEED = 7
DURATION_S = 12.0
CLEAN_TAIL_S = 2.0  # the last seconds are fed undamaged: the service must be back to exact 50 Hz
AUTOPILOT_TYPES = ("HEARTBEAT", "RAW_IMU", "SCALED_PRESSURE")
UNKNOWN_ID = 12345
assert UNKNOWN_ID not in mavlink2.mavlink_map


# --------------------------------------------------------------------------------------------------
# In-process harness


@functools.cache
def scenario() -> tuple[Any, tuple[Packet, ...]]:
    run = simulate("maneuver", seed=SEED, duration_s=DURATION_S)
    return run, tuple(encode_run(run))


def overrides(run: Any) -> list[str]:
    return ["system_id=1", *(o for o in site_overrides(run) if o != "--set")]


class Capture(Link):
    """Stands in for a ground-station link: keeps every frame the service sends."""

    def __init__(self) -> None:
        super().__init__(parse_connection("udpout:127.0.0.1:9"), 1)
        self.frames: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.frames.append(bytes(data))


@dataclass
class Fed:
    service: Service
    capture: Capture
    _sent: list[Any] | None = None

    @property
    def counters(self) -> dict[str, int]:
        return self.service.stats.counters

    def received(self, types: Iterable[str] = AUTOPILOT_TYPES) -> int:
        return sum(self.service.stats.rx_by_type.get(t, 0) for t in types)

    def sent(self, mtype: str) -> list[Any]:
        if self._sent is None:
            parser = mavlink2.MAVLink(None)
            self._sent = [m for f in self.capture.frames for m in parser.parse_buffer(f) or []]
        return [m for m in self._sent if m.get_type() == mtype]

    def quats(self) -> np.ndarray:
        return np.array([[m.q1, m.q2, m.q3, m.q4] for m in self.sent("ATTITUDE_QUATERNION")])

    def times(self) -> np.ndarray:
        return np.array([m.time_boot_ms for m in self.sent("ATTITUDE_QUATERNION")]) / 1000.0


def feed(chunks: Iterable[bytes]) -> Fed:
    run, _ = scenario()
    fed = Fed(Service(load_config(None, overrides(run))), Capture())
    fed.service._outputs.append(fed.capture)  # what run() does with the --out links
    for chunk in chunks:
        fed.service.feed_bytes(chunk)  # must never raise
    return fed


@functools.cache
def clean() -> Fed:
    _, packets = scenario()
    return feed(p.data for p in packets)


def damaged_then_clean(damage: Callable[[int, bytes], list[bytes]]) -> Iterable[bytes]:
    """Each packet through ``damage(k, data)`` except in the clean tail."""
    _, packets = scenario()
    for k, p in enumerate(packets):
        yield from (damage(k, p.data) if p.t_s < DURATION_S - CLEAN_TAIL_S else [p.data])


def assert_up_finite_and_correct(fed: Fed) -> None:
    run, _ = scenario()
    c = fed.counters
    assert c["internal_errors"] == 0 and c["tx_nonfinite_skipped"] == 0, c
    q, t = fed.quats(), fed.times()
    assert len(q) > 0.5 * 50 * DURATION_S
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in fed.sent("ATTITUDE_QUATERNION")} == {(1, 200)}
    assert np.isfinite(q).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    for qi, ti in zip(q, t, strict=True):
        if ti > 5.0:
            k = int(np.clip(np.searchsorted(run.truth.t_s, ti - 1e-4), 0, len(run.truth.t_s) - 1))
            pairs = zip(quat_to_euler(tuple(qi)), run.truth.euler_rad[k], strict=True)
            err = [math.degrees(wrap_pi(a - b)) for a, b in pairs]
            assert abs(err[0]) < 3.0 and abs(err[1]) < 3.0, (ti, err)
    alts = fed.sent("ALTITUDE")
    alt_t = np.array([m.time_usec for m in alts]) / 1e6
    alt = np.array([m.altitude_amsl for m in alts])
    assert len(alts) > 0.5 * 10 * DURATION_S and np.isfinite(alt).all()
    truth_alt = np.interp(alt_t, run.truth.t_s, run.truth.alt_m)
    assert np.abs(alt - truth_alt)[alt_t > 5.0].max() < 3.0
    # Back to normal: in the clean tail, outputs on every 20 ms of sample time again
    tail = t[t > DURATION_S - CLEAN_TAIL_S + 0.1]
    assert len(tail) == pytest.approx(50 * (CLEAN_TAIL_S - 0.1), abs=2)
    np.testing.assert_allclose(np.diff(tail), 0.02, atol=1.5e-3)  # time_boot_ms resolution


def assert_every_frame_accounted(fed: Fed, tolerance: int = 0, others: int = 0) -> None:
    """Each autopilot frame sent was received or counted lost (sequence gaps); ``others``: frames of the
    same types from other senders."""
    _, packets = scenario()
    got = fed.received() - others + fed.counters["rx_seq_lost"]
    assert abs(got - len(packets)) <= tolerance, (fed.received(), fed.counters["rx_seq_lost"], len(packets))


def test_the_clean_reference_is_lossless() -> None:
    fed = clean()
    _, packets = scenario()
    assert fed.received() == len(packets) and fed.counters["rx_seq_lost"] == 0
    assert fed.counters["rx_bad_data"] == 0
    assert_up_finite_and_correct(fed)


def test_random_bytes() -> None:
    rng = np.random.default_rng(1)
    junk_chunks = 0

    def damage(k: int, data: bytes) -> list[bytes]:
        nonlocal junk_chunks
        if k % 10 != 5:
            return [data]
        junk_chunks += 1
        return [data, rng.bytes(int(rng.integers(1, 300)))]

    # GIVEN 256 KiB of noise before anything valid, then noise after every 10th frame
    fed = feed([rng.bytes(1 << 18), *damaged_then_clean(damage)])
    # THEN the service is up, finite and on the truth, and the noise is counted
    assert_up_finite_and_correct(fed)
    assert fed.counters["rx_bad_data"] > junk_chunks
    # A noise byte that looks like a frame start swallows the frames after it (pymavlink does not
    # rescan a failed frame, nor does the C library); those frames are counted lost. The tolerance
    # covers noise that happens to decode as an UNKNOWN frame from the autopilot's own ids.
    assert_every_frame_accounted(fed, tolerance=len(scenario()[1]) // 100)
    assert fed.counters["rx_seq_lost"] > 0


def test_truncated_frames_and_bad_crcs() -> None:
    n = {"truncated": 0, "bad_payload": 0, "bad_crc": 0}

    def damage(k: int, data: bytes) -> list[bytes]:
        d = bytearray(data)
        if k % 30 == 3:
            n["truncated"] += 1
            return [bytes(d[: len(d) // 2])]
        if k % 30 == 13:
            n["bad_payload"] += 1
            d[12] ^= 0x55  # a payload byte: the CRC no longer matches
        elif k % 30 == 23:
            n["bad_crc"] += 1
            d[-1] ^= 0xFF  # the CRC itself
        return [bytes(d)]

    fed = feed(damaged_then_clean(damage))
    assert_up_finite_and_correct(fed)
    # THEN every damaged frame is bad data, never a sample: no corrupt value reached the estimator
    assert fed.counters["rx_bad_data"] >= sum(n.values())
    est, ing = fed.service.estimator.counters, fed.service.ingest.counters
    assert est["imu_rejected_range"] == est["imu_rejected_nonfinite"] == ing["imu_nonfinite"] == 0
    assert est["imu_accepted"] < clean().service.estimator.counters["imu_accepted"]
    # AND every lost frame (the damaged ones, and those a truncated one swallowed) is counted, exactly
    assert_every_frame_accounted(fed)
    assert fed.counters["rx_seq_lost"] >= sum(n.values())


def test_frames_lost_upstream_are_counted_exactly() -> None:
    _, packets = scenario()
    # (the very last frame is kept: a loss after the last frame received cannot be seen)
    kept = [p.data for k, p in enumerate(packets) if k % 37 != 11 or k == len(packets) - 1]
    fed = feed(kept)
    assert fed.counters["rx_seq_lost"] == len(packets) - len(kept)
    assert fed.counters["rx_bad_data"] == 0
    assert_every_frame_accounted(fed)


def unknown_frame(seq: int, sysid: int = 1, compid: int = 42, payload: bytes = bytes(range(1, 6))) -> bytes:
    """A well-formed MAVLink 2 frame of a message id no dialect of ours knows (CRC with some crc_extra)."""
    msgid = (UNKNOWN_ID & 0xFFFF, UNKNOWN_ID >> 16)
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid, *msgid)
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes([77]))
    return header + payload + struct.pack("<H", crc.crc)


def test_unknown_message_ids_are_counted_and_change_nothing() -> None:
    sent = 0

    def damage(k: int, data: bytes) -> list[bytes]:
        nonlocal sent
        if k % 7:
            return [data]
        sent += 1
        return [data, unknown_frame(sent)]  # a newer-dialect peripheral on component 42

    fed = feed(damaged_then_clean(damage))
    assert_up_finite_and_correct(fed)
    assert fed.service.stats.rx_by_type[f"UNKNOWN_{UNKNOWN_ID}"] == sent > 0
    assert fed.service.ingest.counters["ignored_type"] == sent
    assert fed.counters["rx_bad_data"] == 0 and fed.counters["rx_seq_lost"] == 0
    assert_every_frame_accounted(fed)
    # Complete frames, so nothing else was disturbed: bit-identical outputs to the clean run
    np.testing.assert_array_equal(fed.quats(), clean().quats())


def as_mavlink1(data: bytes) -> bytes:
    msg = mavlink2.MAVLink(None).parse_buffer(data)[0]
    enc = mavlink2.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
    enc.seq = msg.get_seq()
    return bytes(msg.pack(enc, force_mavlink1=True))


def test_mavlink1_frames_are_counted_and_fused_the_same() -> None:
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs_hb = gcs.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    v1_heartbeats = 0

    def damage(k: int, data: bytes) -> list[bytes]:
        nonlocal v1_heartbeats
        frames = [as_mavlink1(data) if k % 2 else data]  # the autopilot mixing MAVLink 1 and 2
        if k % 50 == 0:
            v1_heartbeats += 1
            frames.append(bytes(gcs_hb.pack(gcs, force_mavlink1=True)))  # an old GCS
        return frames

    fed = feed(damaged_then_clean(damage))
    assert_up_finite_and_correct(fed)
    assert fed.counters["rx_bad_data"] == 0 and fed.counters["rx_seq_lost"] == 0
    assert_every_frame_accounted(fed, others=v1_heartbeats)
    _, packets = scenario()
    damaged_part = sum(p.t_s < DURATION_S - CLEAN_TAIL_S for p in packets)
    assert fed.counters["rx_mavlink1"] == damaged_part // 2 + v1_heartbeats
    # The samples are the same in either protocol version: bit-identical outputs
    np.testing.assert_array_equal(fed.quats(), clean().quats())


# --------------------------------------------------------------------------------------------------
# The flood: 2000 Hz RAW_IMU for 30 s from a separate process, over real UDP

FLOOD_S = 30.0
FLOOD_IMU_HZ = 2000.0
FLOOD_DROP = 0.02
FLOOD_SEED = 11
_SENDER = """
import json, sys, time
from sitl import simulate
from sitl.mavlink_out import Impairments, encode_run
from sitl.runner import UdpSender
port, seed = int(sys.argv[1]), int(sys.argv[5])
duration, rate, drop = (float(a) for a in sys.argv[2:5])
run = simulate("maneuver", seed=seed, imu_rate_hz=rate, duration_s=duration)
packed = sum(1 for _ in encode_run(run))  # every packet the autopilot numbers, lost or not
packets = list(encode_run(run, impairments=Impairments(drop_prob=drop)))
sender = UdpSender("127.0.0.1", port, speed=1.0)  # paced at the stream's own rate, never faster
t0 = time.monotonic()
for p in packets:
    sender(p)
print(json.dumps({"packed": packed, "sent": sender.count, "elapsed_s": time.monotonic() - t0}))
"""


@pytest.mark.timeout(120)
def test_flood_at_10x_the_imu_rate_for_30_s(start_service: Callable[..., ServiceProcess]) -> None:
    run = simulate("maneuver", seed=FLOOD_SEED, imu_rate_hz=FLOOD_IMU_HZ, duration_s=FLOOD_S)
    p_in = free_udp_port()
    gcs = Gcs(free_udp_port())
    service = start_service(
        "--input", f"udpin:{HOST}:{p_in}", "--out", f"udpout:{HOST}:{gcs.port}", "--set", "system_id=1",
        *site_overrides(run),
    )  # fmt: skip
    sender = None
    rss_kb: list[tuple[float, int]] = []
    try:
        assert gcs.pump(15.0, until=lambda m: m.get_type() == "HEARTBEAT"), service.log_text()[-3000:]
        args = [str(a) for a in (p_in, FLOOD_S, FLOOD_IMU_HZ, FLOOD_DROP, FLOOD_SEED)]
        sender = subprocess.Popen([sys.executable, "-c", _SENDER, *args], stdout=subprocess.PIPE, text=True)
        # WHEN the flood runs, sample the service's memory once a second
        deadline = time.monotonic() + FLOOD_S + 30.0
        while sender.poll() is None:
            assert time.monotonic() < deadline, "the sender did not finish"
            gcs.pump(1.0)
            assert service.alive(), service.log_text()[-3000:]
            rss_kb.append((time.monotonic(), service.rss_kb()))
        report = json.loads(sender.communicate()[0])
        gcs.pump(2.5)  # the last SYS_STATUS (1 Hz)
        assert service.alive()
    finally:
        if sender is not None and sender.poll() is None:
            sender.kill()
        gcs.close()
    assert sender.returncode == 0
    assert service.stop() == 0
    final = service.final_counters()
    c, est, ing = final["counters"], final["estimator"], final["ingest"]

    # THEN the sender kept to the flood rate (not faster), so this was 10x for the full 30 s
    assert report["elapsed_s"] > 0.95 * FLOOD_S
    imu_delivered = ing["imu"]
    assert imu_delivered > 0.9 * FLOOD_IMU_HZ * FLOOD_S, ing

    # AND the output rate held: ATTITUDE_QUATERNION every 20 ms of sample time, and every wall second
    quats = gcs.of("ATTITUDE_QUATERNION")
    t_ms = np.array([m.time_boot_ms for m in quats])
    assert len(quats) == pytest.approx(50 * FLOOD_S, rel=0.05)
    assert (len(t_ms) - 1) / ((t_ms[-1] - t_ms[0]) / 1000.0) == pytest.approx(50.0, rel=0.05)
    pairs = zip(gcs.received, gcs.arrival, strict=True)
    arrivals = np.array([t for m, t in pairs if m.get_type() == "ATTITUDE_QUATERNION"])
    per_second = np.histogram(arrivals, bins=np.arange(arrivals[0], arrivals[-1], 1.0))[0][1:-1]
    assert len(per_second) > 0.8 * FLOOD_S
    # Every wall second has outputs, and every two seconds at least half the rate: one scheduling stall
    # of a loaded 2-core CI machine bunched a second's outputs (16, then 81) but stopped nothing.
    assert per_second.min() > 0 and (per_second[:-1] + per_second[1:]).min() >= 50, per_second
    assert 45 <= np.median(per_second) <= 55, per_second
    # AND the outputs stayed finite and correct
    q = np.array([[m.q1, m.q2, m.q3, m.q4] for m in quats])
    assert np.isfinite(q).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    for qi, ti in zip(q, t_ms / 1000.0, strict=True):
        if ti > 5.0:
            k = int(np.clip(np.searchsorted(run.truth.t_s, ti - 1e-4), 0, len(run.truth.t_s) - 1))
            pairs = zip(quat_to_euler(tuple(qi)), run.truth.euler_rad[k], strict=True)
            err = [math.degrees(wrap_pi(a - b)) for a, b in pairs]
            assert abs(err[0]) < 3.0 and abs(err[1]) < 3.0, (ti, err)

    # AND memory stayed bounded: RSS growth after the first 3 s of the flood under 30 MB
    t0 = rss_kb[0][0]
    settled = [kb for t, kb in rss_kb if t - t0 >= 3.0]
    growth_mb = (max(settled) - settled[0]) / 1024.0
    assert growth_mb < 30.0, rss_kb

    # AND the drops are counted: every frame the autopilot numbered was received or counted lost
    # (upstream loss + anything the kernel or our bounded inbox shed), reported in SYS_STATUS too
    lost, rx = c["rx_seq_lost"], c["rx_messages"]
    upstream = report["packed"] - report["sent"]
    assert upstream > 0.01 * report["packed"]
    assert report["packed"] - 5 <= rx + lost <= report["packed"], (rx, lost, report)
    assert lost >= upstream
    assert est["imu_accepted"] == imu_delivered and c["rx_bad_data"] == 0 and c["internal_errors"] == 0
    status = gcs.of("SYS_STATUS")
    assert status
    reported = status[-1].drop_rate_comm  # 0.01 %
    assert reported == pytest.approx(10000.0 * lost / (lost + rx), abs=50.0), (reported, lost, rx)
    assert reported >= 100  # the 2 % loss is visible to the ground station
    assert status[-1].errors_comm == c["rx_bad_data"]
    print(
        f"flood: {report['sent']} datagrams in {report['elapsed_s']:.1f} s, {lost} lost "
        f"({upstream} upstream), drop_rate_comm {reported / 100:.2f} %, "
        f"RSS {settled[0] / 1024:.1f} -> {max(settled) / 1024:.1f} MB, "
        f"AQ/s min {per_second.min()} median {np.median(per_second):.0f}"
    )
