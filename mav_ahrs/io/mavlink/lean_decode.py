"""A lean decoder for good MAVLink frames in logs: the same fields as pymavlink's ``MAVLink.decode``,
for a fraction of its cost.

Replay of an ArduPilot tlog spent most of its time in pymavlink's per-frame decode (header checks,
signing bookkeeping, field reordering, the message object's constructor): the reader alone took 88 %
of the time of a whole replay. Here each message id's layout is taken once from the dialect's
generated class (its struct, wire order, array lengths and CRC_EXTRA: the definitions stay
pymavlink's) and a frame becomes a :class:`LeanMessage` with the fields as attributes.

Only frames that are plainly good take this path: a known id whose fields are all numbers, a
matching checksum, no incompatibility flag but signing. Anything else returns None, and the caller
decodes it with pymavlink, which says what is wrong with it exactly as before.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]


def _crc16_python(data: bytes) -> int:
    return int(mavlink2.x25crc(bytearray(data)).crc)


_crc16: Callable[[bytes], int]
try:
    from fastcrc.crc16 import mcrf4xx as _crc16  # pymavlink's own CRC when installed
except ImportError:  # pragma: no cover - pymavlink depends on fastcrc where it builds
    _crc16 = _crc16_python


_V1, _V2 = mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED


class LeanMessage:
    """One decoded message: its fields as attributes (arrays as lists, as pymavlink has them) and the
    accessors the readers and the re-broadcast use."""

    # Set by decode() through __dict__, beside the fields.
    _type: str
    _msgid: int
    _src_system: int
    _src_component: int
    _seq: int
    _msgbuf: bytes

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._msgid

    def get_srcSystem(self) -> int:
        return self._src_system

    def get_srcComponent(self) -> int:
        return self._src_component

    def get_seq(self) -> int:
        return self._seq

    def get_msgbuf(self) -> bytes:
        return self._msgbuf

    def __repr__(self) -> str:
        fields = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        return f"{self._type} {fields}"


class _Layout:
    __slots__ = ("arrays", "crc_extra", "name", "names", "size", "unpack")

    def __init__(self, cls: Any) -> None:
        self.name: str = cls.msgname
        self.crc_extra = bytes((cls.crc_extra,))
        self.unpack = cls.unpacker.unpack
        self.size: int = cls.unpacker.size
        self.names: tuple[str, ...] = tuple(cls.ordered_fieldnames)  # wire order, as the struct is
        lengths = list(cls.lengths)
        if all(n == 1 for n in lengths):
            self.arrays: tuple[tuple[str, int, int], ...] | None = None
        else:  # (name, first value, count) in wire order
            starts = [sum(lengths[:i]) for i in range(len(lengths))]
            self.arrays = tuple(zip(self.names, starts, lengths, strict=True))


_layouts: dict[int, _Layout | None] = {}


def _layout(msg_id: int) -> _Layout | None:
    cls = mavlink2.mavlink_map.get(msg_id)
    lay = None
    if cls is not None and not any(t == "char" for t in cls.fieldtypes):
        lay = _Layout(cls)
    _layouts[msg_id] = lay
    return lay


def frame_length(buf: bytes | bytearray, start: int) -> int | None:
    """Length of the MAVLink frame whose magic byte is at ``start`` (None: its header is not all there)."""
    if len(buf) < start + 3:
        return None
    if buf[start] == _V1:
        return 6 + buf[start + 1] + 2
    return 10 + buf[start + 1] + 2 + (13 if buf[start + 2] & _SIGNED else 0)


def decode_leading(chunk: bytes | bytearray) -> tuple[list[LeanMessage], int]:
    """The plainly good frames at the start of a chunk of whole frames (a datagram), and the offset of
    the first byte that is not one: from there the caller asks pymavlink, which handles the rest
    exactly as before (a bad or text frame, garbage, a truncated tail)."""
    out: list[LeanMessage] = []
    pos, n = 0, len(chunk)
    while pos < n:
        if chunk[pos] not in (_V1, _V2):
            break
        length = frame_length(chunk, pos)
        if length is None or pos + length > n:
            break
        msg = decode(chunk, pos, length)
        if msg is None:
            break
        out.append(msg)
        pos += length
    return out, pos


def decode(buf: bytes | bytearray, start: int, length: int) -> LeanMessage | None:
    """The frame of ``length`` bytes at ``buf[start]`` (its magic byte) as a message, or None when it
    is not a plainly good frame of a numeric message (the caller then asks pymavlink)."""
    magic = buf[start]
    if magic == _V2:
        flags = buf[start + 2]
        if flags & ~_SIGNED:
            return None
        header = 10
        msg_id = buf[start + 7] | buf[start + 8] << 8 | buf[start + 9] << 16
        seq, sysid, compid = buf[start + 4], buf[start + 5], buf[start + 6]
        crc_at = start + length - 2 - (13 if flags & _SIGNED else 0)
    elif magic == _V1:
        header = 6
        msg_id = buf[start + 5]
        seq, sysid, compid = buf[start + 2], buf[start + 3], buf[start + 4]
        crc_at = start + length - 2
    else:
        return None
    try:
        lay = _layouts[msg_id]
    except KeyError:
        lay = _layout(msg_id)
    if lay is None:
        return None
    frame = bytes(buf[start : start + length])
    crc_at -= start
    if _crc16(frame[1:crc_at] + lay.crc_extra) != frame[crc_at] | frame[crc_at + 1] << 8:
        return None
    payload = frame[header:crc_at]
    if len(payload) < lay.size:  # MAVLink 2 trims trailing zeros; MAVLink 1 has no extensions
        payload += bytes(lay.size - len(payload))
    elif len(payload) > lay.size:
        payload = payload[: lay.size]
    values = lay.unpack(payload)
    msg = LeanMessage()
    d = msg.__dict__
    if lay.arrays is None:
        d.update(zip(lay.names, values, strict=True))
    else:
        for name, first, count in lay.arrays:
            d[name] = values[first] if count == 1 else list(values[first : first + count])
    d["_type"] = lay.name
    d["_msgid"] = msg_id
    d["_src_system"] = sysid
    d["_src_component"] = compid
    d["_seq"] = seq
    d["_msgbuf"] = frame
    return msg
