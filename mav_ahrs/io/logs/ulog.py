"""PX4 ULog (.ulg): definitions through pyulog, the data section streamed here.

``pyulog.ULog`` accumulates every subscribed topic in memory before it returns. This reader lets
pyulog parse the header and the definitions section (formats, info, initial parameters), then walks
the data section itself, message by message: ``A`` (subscribe) builds an unpacker for just the fields
needed from the flattened format, ``D`` (data) is unpacked only for the wanted topics, ``O``
(dropout) is counted. A message with an unknown type, a zero or absurd size is corruption: the
reader skips to the next sync marker (or byte by byte in logs without them) and counts the bytes.
A truncated last message is counted as the tail.

Topics: ``sensor_combined`` (gyro rad/s, accel m/s^2, and in older logs magnetometer_ga / baro_alt
with relative timestamps, INT32_MAX = none), or ``sensor_gyro`` / ``sensor_accel`` (instance 0);
the magnetometer from ``vehicle_magnetometer``, else ``sensor_combined``, else ``sensor_mag``; the
baro from ``vehicle_air_data`` (Pa), else ``sensor_baro`` (hPa in old logs, Pa in new: judged by
magnitude), else ``sensor_combined.baro_alt_meter`` (turned back into ISA pressure).
References: ``vehicle_attitude`` q, ``vehicle_attitude_groundtruth`` (SITL), ``vehicle_local_position``
z; fixes from ``vehicle_gps_position`` / ``sensor_gps``; arming and nav_state from ``vehicle_status``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mav_ahrs.core.rotation import quat_to_euler
from mav_ahrs.io.logs.dataflash import MergedSource
from mav_ahrs.io.logs.modes import PX4_NAV_STATE
from mav_ahrs.io.logs.records import Event, Item, Position, ReadStats, RefAltitude, RefAttitude, refill
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample

SYNC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
_KNOWN_TYPES = frozenset(b"FDIMPQARSOLCB")
_INT32_MAX = 2147483647
_REFERENCE_TOPICS = frozenset(
    ("vehicle_attitude", "vehicle_attitude_groundtruth", "vehicle_local_position", "vehicle_gps_position",
     "sensor_gps")
)  # fmt: skip
_STRUCT = {
    "int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i", "uint32_t": "I",
    "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d", "bool": "?", "char": "c",
}  # fmt: skip

# topic -> fields wanted (flattened names); every field is optional but timestamp.
TOPICS: dict[str, tuple[str, ...]] = {
    "sensor_combined": (
        "timestamp", "gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]", "accelerometer_timestamp_relative",
        "accelerometer_m_s2[0]", "accelerometer_m_s2[1]", "accelerometer_m_s2[2]",
        "magnetometer_timestamp_relative", "magnetometer_ga[0]", "magnetometer_ga[1]", "magnetometer_ga[2]",
        "baro_timestamp_relative", "baro_alt_meter", "baro_temp_celcius",
    ),
    "sensor_gyro": ("timestamp", "timestamp_sample", "x", "y", "z", "temperature"),
    "sensor_accel": ("timestamp", "timestamp_sample", "x", "y", "z", "temperature"),
    "vehicle_magnetometer": ("timestamp", "timestamp_sample", "magnetometer_ga[0]", "magnetometer_ga[1]",
                             "magnetometer_ga[2]"),
    "sensor_mag": ("timestamp", "timestamp_sample", "x", "y", "z"),
    "vehicle_air_data": ("timestamp", "timestamp_sample", "baro_pressure_pa", "baro_temp_celcius"),
    "sensor_baro": ("timestamp", "timestamp_sample", "pressure", "temperature"),
    "vehicle_attitude": ("timestamp", "q[0]", "q[1]", "q[2]", "q[3]"),
    "vehicle_attitude_groundtruth": ("timestamp", "q[0]", "q[1]", "q[2]", "q[3]"),
    "vehicle_local_position": ("timestamp", "z", "z_valid"),
    "vehicle_gps_position": ("timestamp", "time_utc_usec", "lat", "lon", "alt", "fix_type"),
    "sensor_gps": ("timestamp", "time_utc_usec", "lat", "lon", "alt", "fix_type"),
    "vehicle_status": ("timestamp", "arming_state", "nav_state", "system_type"),
}  # fmt: skip


@dataclass
class _Subscription:
    name: str
    multi_id: int
    fields: tuple[str, ...]  # the wanted fields present, in unpack order
    unpack: Any  # struct.Struct.unpack_from
    size: int  # payload size (without msg_id)


class _KeepOpen:
    """A file wrapper pyulog may 'close' after the definitions: we keep reading the data section."""

    def __init__(self, fh: BinaryIO) -> None:
        self._fh = fh

    def read(self, n: int = -1) -> bytes:
        return self._fh.read(n)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._fh.seek(offset, whence)

    def tell(self) -> int:
        return self._fh.tell()

    def close(self) -> None:
        pass


class UlogReader:
    """Iterate ``(topic, multi_id, {field: value})`` over the wanted topics' data messages."""

    def __init__(self, path: str | Path, topics: dict[str, tuple[str, ...]] | None = None) -> None:
        self.path = Path(path)
        self.topics = TOPICS if topics is None else topics
        self.stats = ReadStats()
        self.bytes_consumed = 0
        self.info: dict[str, Any] = {}
        self.parameters: dict[str, Any] = {}
        self.dropouts_ms = 0

    def __iter__(self) -> Iterator[tuple[str, int, dict[str, Any]]]:
        from mav_ahrs.io.startup import require

        ULog = require("pyulog", "replay", f"reading the PX4 log {self.path.name}").ULog

        self.stats = ReadStats(bytes_total=self.path.stat().st_size)
        with open(self.path, "rb") as fh:
            wrapper = _KeepOpen(fh)
            ulog = ULog(wrapper, parse_header_only=True)  # reads the definitions, stops at the data
            self.info = dict(ulog.msg_info_dict)
            self.parameters = dict(ulog.initial_parameters)
            formats = {name: f.fields for name, f in ulog.message_formats.items()}
            data_start = fh.tell()
            yield from self._data(fh, data_start, formats)

    def _data(
        self, fh: BinaryIO, start: int, formats: dict[str, list[tuple[str, int, str]]]
    ) -> Iterator[tuple[str, int, dict[str, Any]]]:
        st = self.stats
        subs: dict[int, _Subscription | None] = {}
        fh.seek(start)
        buf = bytearray()
        pos, offset = 0, start
        eof = False
        in_garbage = False
        while True:
            if not eof and len(buf) - pos < 3 + 65535:
                pos, offset, eof = refill(fh, buf, pos, offset)
                self.bytes_consumed = offset
            remaining = len(buf) - pos
            if remaining == 0:
                break
            if remaining < 3:
                if eof:
                    st.truncated_tail_bytes += remaining
                    break
                continue
            size = buf[pos] | buf[pos + 1] << 8
            mtype = buf[pos + 2]
            if mtype not in _KNOWN_TYPES or size == 0 or size > 10000:
                nxt = buf.find(SYNC, pos + 1)
                skip_to = nxt if nxt >= 0 else pos + 1
                st.bytes_skipped += skip_to - pos
                if not in_garbage:
                    st.bad["bad_frame"] += 1
                    in_garbage = True
                pos = skip_to
                continue
            if pos + 3 + size > len(buf):
                if eof:
                    st.truncated_tail_bytes += remaining
                    break
                continue
            body = bytes(buf[pos + 3 : pos + 3 + size])
            pos += 3 + size
            in_garbage = False
            st.records += 1
            if mtype == 0x44:  # 'D'
                msg_id = body[0] | body[1] << 8
                sub = subs.get(msg_id)
                if sub is None:
                    if msg_id not in subs:
                        st.bad["no_subscription"] += 1
                    continue
                if len(body) - 2 < sub.size:
                    st.bad["short_data"] += 1
                    continue
                st.by_type[sub.name] += 1
                self.bytes_consumed = offset + pos  # exact, for progress by bytes (a chunk is 1 MiB)
                yield sub.name, sub.multi_id, dict(zip(sub.fields, sub.unpack(body, 2), strict=True))
            elif mtype == 0x41:  # 'A'
                multi_id, msg_id = body[0], body[1] | body[2] << 8
                name = body[3:].split(b"\0", 1)[0].decode("ascii", "replace")
                subs[msg_id] = self._subscribe(name, multi_id, formats) if name in self.topics else None
            elif mtype == 0x52:  # 'R'
                subs.pop(body[0] | body[1] << 8, None)
            elif mtype == 0x4F:  # 'O' dropout
                self.dropouts_ms += body[0] | body[1] << 8
                st.by_type["dropout"] += 1
            elif mtype == 0x53:  # 'S'
                st.by_type["sync"] += 1
        st.bytes_read = offset + pos
        self.bytes_consumed = st.bytes_total

    def _subscribe(
        self, name: str, multi_id: int, formats: dict[str, list[tuple[str, int, str]]]
    ) -> _Subscription | None:
        flat: list[tuple[str, str]] = []  # (field name, C type) in wire order

        def walk(type_name: str, prefix: str) -> None:
            for ftype, count, fname in formats[type_name]:
                names = [f"{prefix}{fname}[{i}]" for i in range(count)] if count > 0 else [prefix + fname]
                for n in names:
                    if ftype in _STRUCT:
                        flat.append((n, ftype))
                    else:
                        walk(ftype, n + ".")

        try:
            walk(name, "")
        except KeyError:
            self.stats.bad["bad_format"] += 1
            return None
        wanted = set(self.topics[name])
        codes, fields, gap = ["<"], [], 0
        for fname, ftype in flat:
            code = _STRUCT[ftype]
            width = struct.calcsize("<" + code)
            if fname in wanted:
                if gap:
                    codes.append(f"{gap}x")
                    gap = 0
                codes.append(code)
                fields.append(fname)
            else:
                gap += width
        if "timestamp" not in fields:
            return None
        s = struct.Struct("".join(codes))
        return _Subscription(name, multi_id, tuple(fields), s.unpack_from, s.size)


class UlogSource(MergedSource):
    """A .ulg log as a time-ordered stream of SI samples, references, fixes and events."""

    format = "ulg"

    def __init__(self, path: str | Path, reorder_window_s: float = 0.5) -> None:
        self.path = Path(path)
        self.reader = UlogReader(path)
        self.reorder_window_s = reorder_window_s
        self.unix_time_s: float | None = None
        self.unix_time_at_s: float | None = None
        self.units_checked: dict[str, str] = {
            "sensor_combined.gyro_rad": "rad/s (ULog field name)",
            "sensor_combined.accelerometer_m_s2": "m/s^2 (ULog field name)",
            "magnetometer_ga": "gauss (ULog field name)",
        }
        self._counters = {}
        self._topics_seen: set[str] = set()

    def _items(self) -> Iterator[tuple[float, Item]]:
        self._counters = {}
        last_mag_t: float | None = None
        last_baro_t: float | None = None
        last_imu_t: float | None = None
        accel: dict[int, tuple[float, tuple[float, float, float]]] = {}
        seen = _StatusSeen()
        have = self._topics_seen = set()
        for topic, inst, v in self.reader:
            have.add(topic)
            t = v["timestamp"] * 1e-6
            if topic == "sensor_combined":
                g = (v["gyro_rad[0]"], v["gyro_rad[1]"], v["gyro_rad[2]"])
                a = (v["accelerometer_m_s2[0]"], v["accelerometer_m_s2[1]"], v["accelerometer_m_s2[2]"])
                if last_imu_t is None or t > last_imu_t:
                    last_imu_t = t
                    yield t, ImuSample(t, g, a, None, "sensor_combined")
                else:
                    self._count("imu_not_newer")
                rel = v.get("magnetometer_timestamp_relative", _INT32_MAX)
                if rel != _INT32_MAX and "magnetometer_ga[0]" in v and "vehicle_magnetometer" not in have:
                    tm = t + rel * 1e-6
                    if last_mag_t is None or tm > last_mag_t:
                        last_mag_t = tm
                        m = (v["magnetometer_ga[0]"], v["magnetometer_ga[1]"], v["magnetometer_ga[2]"])
                        yield tm, MagSample(tm, m, "sensor_combined")
                rel = v.get("baro_timestamp_relative", _INT32_MAX)
                if rel != _INT32_MAX and "baro_alt_meter" in v and "vehicle_air_data" not in have:
                    tb = t + rel * 1e-6
                    if last_baro_t is None or tb > last_baro_t:
                        last_baro_t = tb
                        p = _isa_pressure(v["baro_alt_meter"])
                        yield tb, BaroSample(tb, p, v.get("baro_temp_celcius"), "sensor_combined.baro_alt")
            elif topic in ("sensor_gyro", "sensor_accel") and "sensor_combined" not in have:
                if inst != 0:
                    continue
                ts = v.get("timestamp_sample", v["timestamp"]) * 1e-6
                vec = (v["x"], v["y"], v["z"])
                if topic == "sensor_accel":
                    accel[0] = (ts, vec)
                elif 0 in accel and (last_imu_t is None or ts > last_imu_t):
                    last_imu_t = ts
                    yield ts, ImuSample(ts, vec, accel[0][1], v.get("temperature"), "sensor_gyro+accel")
            elif topic in ("vehicle_magnetometer", "sensor_mag"):
                if topic == "sensor_mag" and ("vehicle_magnetometer" in have or inst != 0):
                    continue
                tm = v.get("timestamp_sample", v["timestamp"]) * 1e-6
                key = "magnetometer_ga" if topic == "vehicle_magnetometer" else None
                m = (v[f"{key}[0]"], v[f"{key}[1]"], v[f"{key}[2]"]) if key else (v["x"], v["y"], v["z"])
                if last_mag_t is None or tm > last_mag_t:
                    last_mag_t = tm
                    yield tm, MagSample(tm, m, topic)
            elif topic in ("vehicle_air_data", "sensor_baro"):
                if topic == "sensor_baro" and ("vehicle_air_data" in have or inst != 0):
                    continue
                tb = v.get("timestamp_sample", v["timestamp"]) * 1e-6
                if topic == "vehicle_air_data":
                    p, temp = v["baro_pressure_pa"], v.get("baro_temp_celcius")
                else:
                    p, temp = v["pressure"], v.get("temperature")
                    p = p * 100.0 if p < 2000.0 else p  # old PX4 logged mbar
                if last_baro_t is None or tb > last_baro_t:
                    last_baro_t = tb
                    yield tb, BaroSample(tb, p, temp, topic)
            elif topic in _REFERENCE_TOPICS:
                yield from self._reference(topic, inst, t, v)
            elif topic == "vehicle_status":
                yield from _vehicle_status(t, v, seen)

    def _reference(self, topic: str, inst: int, t: float, v: dict[str, Any]) -> Iterator[tuple[float, Item]]:
        """The autopilot's attitude and height (references, never fused) and its GPS fixes."""
        if topic in ("vehicle_attitude", "vehicle_attitude_groundtruth"):
            if inst != 0:
                return
            q = (v["q[0]"], v["q[1]"], v["q[2]"], v["q[3]"])
            if not all(map(math.isfinite, q)) or abs(sum(c * c for c in q) - 1.0) > 0.1:
                self._count(f"{topic}_invalid")
                return
            r, p_, y = quat_to_euler(q)
            src = "vehicle_attitude" if topic == "vehicle_attitude" else "groundtruth"
            yield t, RefAttitude(t, src, r, p_, y)
        elif topic == "vehicle_local_position":
            if inst == 0 and v.get("z_valid", True):
                yield t, RefAltitude(t, "vehicle_local_position.z", -v["z"], False)
        elif topic in ("vehicle_gps_position", "sensor_gps"):
            if inst == 0 and v["fix_type"] >= 3 and (v["lat"] or v["lon"]):
                unix = v["time_utc_usec"] * 1e-6 if v.get("time_utc_usec") else None
                if unix is not None and self.unix_time_s is None:
                    self.unix_time_s, self.unix_time_at_s = unix, t
                yield t, Position(t, topic, v["lat"] * 1e-7, v["lon"] * 1e-7, v["alt"] * 1e-3, True, unix)


@dataclass
class _StatusSeen:
    """What vehicle_status said last: an event is the change."""

    armed: bool | None = None
    nav: int | None = None
    vehicle: int | None = None


def _vehicle_status(t: float, v: dict[str, Any], seen: _StatusSeen) -> Iterator[tuple[float, Item]]:
    """The vehicle type (once), arming and the navigation state (mode), as events when they change."""
    if seen.vehicle is None and v.get("system_type") is not None:
        seen.vehicle = int(v["system_type"])
        yield t, Event(t, "vehicle", str(seen.vehicle))
    is_armed = v["arming_state"] == 2
    if is_armed != seen.armed:
        seen.armed = is_armed
        yield t, Event(t, "armed" if is_armed else "disarmed")
    if v["nav_state"] != seen.nav:
        nav = seen.nav = int(v["nav_state"])
        yield t, Event(t, "mode", PX4_NAV_STATE.get(nav, f"NAV{nav}"))


def _isa_pressure(alt_m: float) -> float:
    """ISA troposphere: the pressure at a geopotential altitude (inverse of the baro model)."""
    return float(101325.0 * (1.0 - alt_m / 44330.769) ** (1.0 / 0.19026))


__all__ = ["UlogReader", "UlogSource"]
