"""The link parsers (io/mavlink/framing.py): per link, and a fresh parser for every datagram."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.io.mavlink.framing import LinkParsers


def _heartbeat(seq: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = seq
    return bytes(mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav))


def _types(messages: list[object]) -> list[str]:
    return [m.get_type() for m in messages]  # type: ignore[attr-defined]


def test_a_stream_link_joins_a_frame_delivered_in_pieces() -> None:
    frame = _heartbeat(7)
    parsers = LinkParsers()
    assert parsers.parse("serial", frame[:5], whole_frames=False) == []
    (msg,) = parsers.parse("serial", frame[5:], whole_frames=False)
    assert msg.get_type() == "HEARTBEAT" and msg.get_seq() == 7


def test_a_cut_datagram_does_not_swallow_the_next_one() -> None:
    # GIVEN a datagram holding half a frame, then one holding a whole frame
    half, whole = _heartbeat(1)[:8], _heartbeat(2)
    parsers = LinkParsers()
    # WHEN they arrive on a datagram link
    assert "HEARTBEAT" not in _types(parsers.parse("udp", half, whole_frames=True))
    out = parsers.parse("udp", whole, whole_frames=True)
    # THEN the whole frame decodes on its own: the half frame is forgotten, not prefixed to it
    assert _types(out) == ["HEARTBEAT"] and out[0].get_seq() == 2


def test_links_do_not_share_a_parser() -> None:
    frame = _heartbeat(3)
    parsers = LinkParsers()
    parsers.parse("tcp", frame[:6], whole_frames=False)
    # another link's complete frame is not spliced into the first link's partial one
    assert _types(parsers.parse("serial", frame, whole_frames=False)) == ["HEARTBEAT"]
    assert _types(parsers.parse("tcp", frame[6:], whole_frames=False)) == ["HEARTBEAT"]
