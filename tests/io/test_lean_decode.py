"""The lean frame decoder gives exactly pymavlink's fields, and leaves every frame it is unsure of to
pymavlink (which then says what is wrong, as the reader counted it before)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.io.logs.tlog import TlogReader
from mav_ahrs.io.mavlink.lean_decode import LeanMessage, decode
from mav_ahrs.replay.ardupilot import ARDUPILOT_DIR, ardupilot_log

REAL = Path(__file__).resolve().parents[3] / "shared/data/real"


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b) and type(a) is type(b)


def _assert_as_pymavlink(msg: LeanMessage) -> None:
    ref = mavlink2.MAVLink(None).decode(bytearray(msg.get_msgbuf()))
    assert msg.get_type() == ref.get_type() and msg.get_msgId() == ref.get_msgId()
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (ref.get_srcSystem(), ref.get_srcComponent())
    for name in ref.fieldnames:
        assert _same(getattr(msg, name), getattr(ref, name)), (msg.get_type(), name)


def _logs(tmp_path: Path) -> list[Path]:
    logs = sorted(REAL.glob("*.tlog")) if REAL.is_dir() else []
    if (ARDUPILOT_DIR / "plane.tlog.xz").exists():
        logs.append(ardupilot_log("plane", tmp_path))
    return logs


def test_every_lean_message_of_the_real_logs_is_pymavlinks(tmp_path: Path) -> None:
    logs = _logs(tmp_path)
    if not logs:
        pytest.skip("no tlogs in shared/data")
    for log in logs:
        # GIVEN a tlog no one here wrote (MAVLink 1 from 2013, ArduSub, ArduPilot SITL's MAVLink 2)
        lean = other = 0
        # WHEN the reader reads it
        for k, (_, msg) in enumerate(TlogReader(log)):
            if k == 20_000:
                break
            # THEN each message it decoded itself has pymavlink's type, source and every field
            if isinstance(msg, LeanMessage):
                lean += 1
                _assert_as_pymavlink(msg)
            else:
                other += 1
        # AND that is nearly every message (text-bearing ones are pymavlink's)
        assert lean > 0.8 * (lean + other), (log.name, lean, other)


def _frame(msg: Any, **kw: Any) -> bytes:
    codec = mavlink2.MAVLink(None, srcSystem=7, srcComponent=42)
    return bytes(msg.pack(codec, **kw))


def test_frames_of_every_shape_decode_as_pymavlink_decodes_them() -> None:
    imu = mavlink2.MAVLink_raw_imu_message(123456789, 1, -2, 1000, 4, -5, 6, 70, -80, 90, 3, 25)
    offset_q = [0.5, 0.0, 0.0, 0.5]
    quat = mavlink2.MAVLink_attitude_quaternion_message(10, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, offset_q)
    zeros = mavlink2.MAVLink_raw_imu_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)  # MAVLink 2 trims it
    for msg in (imu, quat, zeros):
        for v1 in (False, True):
            buf = _frame(msg, force_mavlink1=v1)
            out = decode(buf, 0, len(buf))
            assert out is not None
            _assert_as_pymavlink(out)
    assert decode(_frame(quat), 0, len(_frame(quat))).repr_offset_q == [0.5, 0.0, 0.0, 0.5]  # type: ignore[union-attr]
    # a signed frame (the signature follows the checksum)
    signer = mavlink2.MAVLink(None, srcSystem=7, srcComponent=42)
    signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.timestamp = b"k" * 32, True, 1
    signed = bytes(imu.pack(signer))
    assert signed[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    out = decode(signed, 0, len(signed))
    assert out is not None and out.zacc == 1000
    _assert_as_pymavlink(out)
    # a frame inside a larger buffer, at an offset
    buf = b"\x00" * 9 + _frame(imu) + b"\xff" * 5
    out = decode(buf, 9, len(_frame(imu)))
    assert out is not None and out.xacc == 1 and out.get_msgbuf() == _frame(imu)


def test_frames_it_is_not_sure_of_are_left_to_pymavlink() -> None:
    imu = _frame(mavlink2.MAVLink_raw_imu_message(1, 1, 2, 3, 4, 5, 6, 7, 8, 9, 0, 0))
    # a wrong checksum: pymavlink raises, the reader counts it as before
    bad = bytearray(imu)
    bad[12] ^= 0x40
    assert decode(bad, 0, len(bad)) is None
    with pytest.raises(mavlink2.MAVError, match="CRC"):
        mavlink2.MAVLink(None).decode(bad)
    # text fields (pymavlink's string handling is its own)
    text = _frame(mavlink2.MAVLink_statustext_message(6, b"hello"))
    assert decode(text, 0, len(text)) is None
    # an id the dialect does not know, and an unknown incompatibility flag
    unknown = bytearray(imu)
    unknown[7:10] = (60000).to_bytes(3, "little")
    assert decode(unknown, 0, len(unknown)) is None
    flagged = bytearray(imu)
    flagged[2] |= 0x02
    assert decode(flagged, 0, len(flagged)) is None
    # not a frame at all
    assert decode(b"\x00" * 20, 0, 20) is None


def _pymavlink_only(chunk: bytes) -> list[Any]:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return list(parser.parse_buffer(chunk) or [])


def test_a_datagram_parses_as_pymavlink_parses_it() -> None:
    from mav_ahrs.io.mavlink.framing import LinkParsers

    codec = mavlink2.MAVLink(None, srcSystem=7, srcComponent=42)
    imu = mavlink2.MAVLink_raw_imu_message(5, 1, -2, 1000, 4, -5, 6, 70, -80, 90, 0, 25)
    baro = mavlink2.MAVLink_scaled_pressure_message(10, 1013.25, 0.1, 2510, 0)
    beat = mavlink2.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3)
    text = mavlink2.MAVLink_statustext_message(6, b"hello")
    good = b"".join(bytes(m.pack(codec)) for m in (beat, imu, baro, imu))  # seq 0, 1, 2, 3
    odd = good + bytes(text.pack(codec)) + b"\x00\x55junk" + bytes(imu.pack(codec))
    truncated = good + bytes(imu.pack(codec))[:-3]
    parsers = LinkParsers()
    for chunk in (good, odd, truncated):
        # GIVEN a datagram of whole frames: all good, or with a text frame, garbage and a frame after
        # it, or a truncated last frame
        ours, ref = parsers.parse("udp", chunk, whole_frames=True), _pymavlink_only(chunk)
        # THEN the same messages in the same order, with the same fields, headers and bytes
        assert [m.get_type() for m in ours] == [m.get_type() for m in ref]
        for a, b in zip(ours, ref, strict=True):
            if b.get_type() == "BAD_DATA":
                continue
            assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (
                b.get_srcSystem(), b.get_srcComponent(), b.get_seq()
            )  # fmt: skip
            assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
            for name in b.fieldnames:
                assert _same(getattr(a, name), getattr(b, name)), (b.get_type(), name)
    # AND the good datagram's frames took the lean path, the text one pymavlink's
    kinds = [type(m).__name__ for m in parsers.parse("udp", odd, whole_frames=True)]
    assert kinds[:4] == ["LeanMessage"] * 4 and "LeanMessage" not in kinds[4:]
    # AND MAVLink 1 frames too
    v1 = b"".join(bytes(m.pack(codec, force_mavlink1=True)) for m in (beat, imu))
    out = parsers.parse("udp", v1, whole_frames=True)
    assert [type(m).__name__ for m in out] == ["LeanMessage"] * 2
    assert [m.get_seq() for m in out] == [m.get_seq() for m in _pymavlink_only(v1)]
