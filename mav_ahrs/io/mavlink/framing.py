"""Frames from bytes: pymavlink's parser, one per link, through its public API only; a datagram's
plainly good numeric frames by the lean decoder (mav_ahrs.io.mavlink.lean_decode), the same fields.

The parsers carry no signing key: ``io/mavlink/signing`` checks every signed frame once, whatever
link it came on.
"""

from __future__ import annotations

from collections.abc import Hashable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.io.mavlink.lean_decode import decode_leading

__all__ = ["LinkParsers", "new_parser"]


def new_parser() -> Any:
    """A robust parser (bad bytes come back as BAD_DATA messages, never stop it), without a key."""
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return parser


class LinkParsers:
    """One parser per link: a stream link (serial, TCP) delivers frames in pieces, and a shared parser
    would splice another link's datagram into the middle of a half-received frame."""

    def __init__(self) -> None:
        self._parsers: dict[Hashable, Any] = {}

    def parse(self, link: Hashable, chunk: bytes, whole_frames: bool) -> list[Any]:
        """The messages (BAD_DATA included) that ``chunk`` completes on ``link``.

        ``whole_frames``: the link delivers datagrams, each holding whole frames, so each is parsed by
        a fresh parser: damage cannot spill into the next (pymavlink has no public reset). May raise
        on some corrupt frames, robust parsing or not."""
        if whole_frames:
            # Good numeric frames (nearly every datagram) decode lean, at a quarter of the cost.
            lean, pos = decode_leading(chunk)
            out: list[Any] = list(lean)
            if pos < len(chunk):
                out += new_parser().parse_buffer(chunk[pos:]) or []
            return out
        parser = self._parsers.get(link)
        if parser is None:
            parser = self._parsers[link] = new_parser()
        return list(parser.parse_buffer(chunk) or [])
