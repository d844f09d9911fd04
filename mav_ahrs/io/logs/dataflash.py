"""ArduPilot DataFlash logs (.bin): a sequential, streaming reader on pymavlink's DFReader formats.

``pymavlink.DFReader.DFReader_binary`` first indexes every message offset of the file into Python
lists (about 40 bytes per message: 0.8 GB for a 1 GB log) before it returns the first message. This
reader uses DFReader's own format machinery (``DFFormat``: FMT columns, struct codes, the c/C/e/E/L
multipliers, FMTU units and instance fields) but walks the file once, front to back, in chunks,
unpacking only the message types asked for. Garbage between messages (corruption, the zero blocks of
logs sent over MAVLink, a torn last block) is skipped to the next ``A3 95`` header of a known type
and counted; a truncated last message is counted as the tail.

Units are checked against FMTU where the log has it (new format); old logs have no FMTU and
ArduPilot's fixed units are assumed: IMU GyrX.. rad/s, AccX.. m/s^2, MAG MagX.. milligauss,
BARO Press Pa. Times are TimeUS (µs) or TimeMS (ms) since boot; the old GPS message's TimeMS is the
GPS time of week and its boot time is T.
"""

from __future__ import annotations

import heapq
import math
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from mav_ahrs.core.aid_sources.gnss import GnssFix
from mav_ahrs.core.rotation import quat_to_euler
from mav_ahrs.io.logs.modes import ardupilot_mode_name, vehicle_type_from_text
from mav_ahrs.io.logs.records import (
    Event,
    Item,
    Position,
    ReaderSource,
    ReadStats,
    RefAltitude,
    RefAttitude,
    refill,
)
from mav_ahrs.io.samples import BaroSample, GnssSample, ImuSample, MagSample

os.environ.setdefault("MAVLINK20", "1")  # DFReader imports mavutil, which picks its dialect at import
from pymavlink.DFReader import DFFormat, null_term  # type: ignore[import-untyped, unused-ignore]

HEAD1, HEAD2 = 0xA3, 0x95
FMT_TYPE = 0x80
_MAX_MSG = 256
GPS_EPOCH_UNIX_S = 315964800.0  # 1980-01-06
# The numbered old-format names map to instances.
_SENSOR_RECORDS = frozenset(("IMU", "MAG", "BARO"))
_REFERENCE_RECORDS = frozenset(
    ("ATT", "AHR2", "EKF1", "NKF1", "XKF1", "SIM", "SIM2", "XKQ", "NKQ", "XKQ1", "NKQ1", "CTUN")
)
_INSTANCE_SUFFIX = {"IMU2": ("IMU", 1), "IMU3": ("IMU", 2), "MAG2": ("MAG", 1), "MAG3": ("MAG", 2),
                    "BAR2": ("BARO", 1), "BAR3": ("BARO", 2), "GPS2": ("GPS", 1)}  # fmt: skip
# Expected FMTU units per field (after the format multiplier), and a conversion for others.
_EXPECTED_UNITS = {
    "GyrX": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
    "AccX": {"m/s/s": 1.0, "m/s^2": 1.0},
    "MagX": {"mGauss": 1e-3, "Gauss": 1.0, "mG": 1e-3},
    "Press": {"Pa": 1.0, "hPa": 100.0, "kPa": 1000.0},
}
WANTED = (
    "IMU", "IMU2", "IMU3", "MAG", "MAG2", "MAG3", "BARO", "BAR2", "BAR3", "ATT", "AHR2", "EKF1", "NKF1",
    "XKF1", "NKQ", "NKQ1", "XKQ", "XKQ1", "CTUN", "GPS", "GPS2", "MODE", "EV", "ARM", "PARM", "MSG", "SIM",
    "SIM2", "FMTU", "UNIT", "MULT",
)  # fmt: skip


class DataflashReader:
    """Iterate ``(fmt, values)`` for the wanted message types; ``values`` have multipliers applied."""

    def __init__(self, path: str | Path, wanted: Iterable[str] = WANTED) -> None:
        self.path = Path(path)
        self.wanted = frozenset(wanted)
        self.stats = ReadStats()
        self.bytes_consumed = 0
        self.formats: dict[int, Any] = {}
        self._unit_lookup: dict[str, str] = {}
        self._mult_lookup: dict[str, float] = {}

    def __iter__(self) -> Iterator[tuple[Any, list[Any]]]:
        self.stats = st = ReadStats(bytes_total=self.path.stat().st_size)
        fmt_fmt = DFFormat(FMT_TYPE, "FMT", 89, "BBnNZ", "Type,Length,Name,Format,Columns")
        self.formats = formats = {FMT_TYPE: fmt_fmt}
        unpackers: dict[int, Callable[[bytes | bytearray], tuple[Any, ...]] | None] = {}
        buf = bytearray()
        pos = offset = 0
        eof = False
        in_garbage = False
        with open(self.path, "rb") as fh:
            while True:
                if not eof and len(buf) - pos < _MAX_MSG:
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
                mtype = buf[pos + 2]
                fmt = formats.get(mtype) if buf[pos] == HEAD1 and buf[pos + 1] == HEAD2 else None
                if fmt is None:
                    nxt = buf.find(bytes((HEAD1, HEAD2)), pos + 1)
                    skip_to = nxt if nxt >= 0 else (len(buf) if eof else max(pos + 1, len(buf) - 2))
                    st.bytes_skipped += skip_to - pos
                    if not in_garbage:
                        st.bad["bad_frame"] += 1
                        in_garbage = True
                    pos = skip_to
                    continue
                flen = fmt.len
                if pos + flen > len(buf):
                    if eof:
                        st.truncated_tail_bytes += remaining
                        break
                    continue
                in_garbage = False
                st.records += 1
                name = fmt.name
                st.by_type[name] += 1
                if mtype == FMT_TYPE or name in self.wanted:
                    unpack = unpackers.get(mtype)
                    if unpack is None:
                        unpack = unpackers[mtype] = _unpacker(fmt)
                    if unpack is None:
                        st.bad["bad_format"] += 1
                        pos += flen
                        continue
                    raw = unpack(buf[pos + 3 : pos + flen])
                    values = [v * m if m is not None else v for v, m in zip(raw, fmt.msg_mults, strict=False)]
                    if mtype == FMT_TYPE:
                        self._define(values)
                        unpackers.pop(int(values[0]), None)
                    elif name == "UNIT":
                        self._unit_lookup[chr(values[1])] = null_term(values[2])
                    elif name == "MULT":
                        self._mult_lookup[chr(values[1])] = float(f"{values[2]:.7g}")
                    elif name == "FMTU":
                        self._units(fmt, values)
                    self.bytes_consumed = offset + pos + flen  # exact, for progress by bytes
                    yield fmt, values
                pos += flen
        st.bytes_read = offset + pos
        self.bytes_consumed = st.bytes_total

    def _define(self, values: list[Any]) -> None:
        ftype = int(values[0])
        try:
            self.formats[ftype] = DFFormat(
                ftype, null_term(values[2]), int(values[1]), null_term(values[3]), null_term(values[4]),
                oldfmt=self.formats.get(ftype),
            )  # fmt: skip
        except Exception:  # noqa: BLE001 - an unsupported format character: that type is skipped as garbage
            self.stats.bad["bad_format"] += 1

    def _units(self, fmtu: Any, values: list[Any]) -> None:
        ftype = int(values[fmtu.colhash["FmtType"]])
        target = self.formats.get(ftype)
        if target is None:
            return
        if "UnitIds" in fmtu.colhash:
            target.set_unit_ids(null_term(values[fmtu.colhash["UnitIds"]]), self._unit_lookup)
        if "MultIds" in fmtu.colhash and target.units is not None:
            target.set_mult_ids(null_term(values[fmtu.colhash["MultIds"]]), self._mult_lookup)


def _unpacker(fmt: Any) -> Callable[[bytes | bytearray], tuple[Any, ...]] | None:
    try:
        s = struct.Struct(fmt.msg_struct)
    except struct.error:
        return None
    if s.size != fmt.len - 3:
        return None
    return s.unpack


# ---------------------------------------------------------------------------- messages -> items
class MergedSource(ReaderSource):
    """A source whose ``_items()`` yields ``(t, item)`` nearly in time order (several streams of one
    file): iterated through :func:`merge_by_time`, with per-reason counts by name."""

    reorder_window_s: float
    _counters: dict[str, int]

    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    def __iter__(self) -> Iterator[Item]:
        return merge_by_time(self._items(), self.reorder_window_s)

    def _count(self, name: str) -> None:
        self._counters[name] = self._counters.get(name, 0) + 1

    def _items(self) -> Iterator[tuple[float, Item]]:
        raise NotImplementedError


class DataflashSource(MergedSource):
    """A .bin log as a time-ordered stream of SI samples (every instance; ``source`` says which),
    the autopilot's references, GPS fixes and arming / mode events."""

    format = "bin"

    def __init__(self, path: str | Path, reorder_window_s: float = 0.5) -> None:
        self.path = Path(path)
        self.reader = DataflashReader(path)
        self.reorder_window_s = reorder_window_s
        self.params: dict[str, float] = {}
        self.units_checked: dict[str, str] = {}  # field -> "FMTU <unit>" or "assumed <unit>"
        self.mav_type: int | None = None
        self.firmware = ""
        self.unix_time_s: float | None = None  # of the first GPS time seen, at boot time t_unix_at_s
        self.unix_time_at_s: float | None = None
        self._counters = {}

    def _items(self) -> Iterator[tuple[float, Item]]:
        self._counters = {}
        last_t = 0.0
        scale_cache: dict[tuple[int, str], float] = {}
        last_stamp: dict[str, float] = {}
        armed: bool | None = None
        for fmt, v in self.reader:
            name = fmt.name
            col = fmt.colhash
            base, inst = _INSTANCE_SUFFIX.get(name, (name, 0))
            if "I" in col and base in ("IMU", "MAG", "BARO", "GPS"):
                inst = int(v[col["I"]])
            elif "C" in col and base in ("XKF1", "NKF1", "XKQ", "NKQ"):
                inst = int(v[col["C"]])
            if "TimeUS" in col:
                t = v[col["TimeUS"]] * 1e-6
            elif base == "GPS" and "T" in col:
                t = v[col["T"]] * 1e-3
            elif "TimeMS" in col:
                t = v[col["TimeMS"]] * 1e-3
            else:
                t = last_t
            last_t = t if "TimeUS" in col or "TimeMS" in col else last_t
            label = f"{base}[{inst}]"

            def scale(field: str, fmt: Any = fmt) -> float:
                key = (fmt.type, field)
                s = scale_cache.get(key)
                if s is None:
                    s = scale_cache[key] = self._scale(fmt, field)
                return s

            if base in _SENSOR_RECORDS:
                yield from self._sensor(base, label, t, v, col, scale, last_stamp)
            elif base in _REFERENCE_RECORDS:
                yield from self._reference(base, inst, label, t, v, col)
            elif base in ("EV", "ARM"):
                if base == "EV":
                    ev = int(v[col["Id"]])
                    state = True if ev == 10 else False if ev == 11 else None
                else:
                    state = bool(v[col["ArmState"]])
                if state is not None and state != armed:
                    armed = state
                    yield t, Event(t, "armed" if state else "disarmed")
            else:
                yield from self._other(base, inst, label, t, v, col)
    def _sensor(
        self, base: str, label: str, t: float, v: list[Any], col: dict[str, int],
        scale: Callable[[str], float], last_stamp: dict[str, float],
    ) -> Iterator[tuple[float, Item]]:  # fmt: skip
        """IMU, MAG and BARO records: a sample each, unless unhealthy or not newer than the last."""
        if base == "IMU":
            if label in last_stamp and t <= last_stamp[label]:
                self._count("imu_not_newer")
                return
            last_stamp[label] = t
            g, a = scale("GyrX"), scale("AccX")
            temp = v[col["T"]] if "T" in col else v[col["Temp"]] if "Temp" in col else None
            yield (
                t,
                ImuSample(
                    t,
                    (v[col["GyrX"]] * g, v[col["GyrY"]] * g, v[col["GyrZ"]] * g),
                    (v[col["AccX"]] * a, v[col["AccY"]] * a, v[col["AccZ"]] * a),
                    float(temp) if temp is not None else None,
                    label,
                ),
            )
        elif base == "MAG":
            if "Health" in col and not v[col["Health"]]:
                self._count("mag_unhealthy")
                return
            if label in last_stamp and t <= last_stamp[label]:
                self._count("mag_not_newer")
                return
            last_stamp[label] = t
            m = scale("MagX")
            yield t, MagSample(t, (v[col["MagX"]] * m, v[col["MagY"]] * m, v[col["MagZ"]] * m), label)
        elif base == "BARO":
            if "Health" in col and not v[col["Health"]]:
                self._count("baro_unhealthy")
                return
            if label in last_stamp and t <= last_stamp[label]:
                self._count("baro_not_newer")
                return
            last_stamp[label] = t
            temp = v[col["Temp"]] if "Temp" in col else None
            yield t, BaroSample(t, v[col["Press"]] * scale("Press"), temp, label)
            if "Alt" in col:
                yield t, RefAltitude(t, f"{label}.Alt", v[col["Alt"]], False)

    def _reference(
        self, base: str, inst: int, label: str, t: float, v: list[Any], col: dict[str, int]
    ) -> Iterator[tuple[float, Item]]:
        """The autopilot's (and a simulator's) attitude and height: references, never fused."""
        if base in ("ATT", "AHR2", "EKF1", "NKF1", "XKF1", "SIM", "SIM2"):
            if inst != 0:
                return
            src = base if base in ("ATT", "AHR2", "EKF1", "SIM", "SIM2") else label
            # The autopilot logs these Euler angles minus AHRS_TRIM (its vehicle frame); added back,
            # they are in the IMU frame this estimator runs in, as XKQ and the simulator's are.
            trim_x, trim_y = (0.0, 0.0) if base in ("SIM", "SIM2") else self.trim_rad()
            yield t, RefAttitude(
                t, src, math.radians(v[col["Roll"]]) + trim_x, math.radians(v[col["Pitch"]]) + trim_y,
                math.radians(v[col["Yaw"]]),
            )  # fmt: skip
            if "PD" in col:  # (AHR2.Alt is the GPS height: not a height reference)
                yield t, RefAltitude(t, f"{src}.PD", -v[col["PD"]], False)
        elif base in ("XKQ", "NKQ", "XKQ1", "NKQ1"):
            if inst != 0:
                return
            q = (v[col["Q1"]], v[col["Q2"]], v[col["Q3"]], v[col["Q4"]])
            r, p, y = quat_to_euler(q)
            yield t, RefAttitude(t, f"{base.rstrip('1')}[0]", r, p, y)
        elif base == "CTUN":
            if "Alt" in col:
                yield t, RefAltitude(t, "CTUN.Alt", v[col["Alt"]], False)

    def _other(
        self, base: str, inst: int, label: str, t: float, v: list[Any], col: dict[str, int]
    ) -> Iterator[tuple[float, Item]]:
        """GPS fixes, modes, parameters and the firmware's banner."""
        if base == "GPS":
            if inst != 0:
                return
            status = int(v[col["Status"]]) if "Status" in col else 0
            lat, lng = v[col["Lat"]], v[col["Lng"]]
            if status >= 3 and (lat or lng):
                week = v[col["GWk"]] if "GWk" in col else v[col.get("Week", -1)] if "Week" in col else 0
                tow_ms = v[col["GMS"]] if "GMS" in col else v[col["TimeMS"]] if "T" in col else 0
                unix = GPS_EPOCH_UNIX_S + week * 604800.0 + tow_ms * 1e-3 if week else None
                if unix is not None and self.unix_time_s is None:
                    self.unix_time_s, self.unix_time_at_s = unix, t
                yield t, Position(t, "GPS", lat, lng, v[col["Alt"]], True, unix)
            if "Spd" in col and "GCrs" in col:
                yield t, GnssSample(t, _gnss_fix(v, col, status), label)
        elif base == "MODE":
            mode = v[col["Mode"]] if "Mode" in col else None
            num = int(v[col["ModeNum"]]) if "ModeNum" in col else int(mode or 0)
            if isinstance(mode, bytes | str) and mode:
                mode_name = null_term(mode)
            else:
                mode_name = ardupilot_mode_name(self.mav_type, num)
            yield t, Event(t, "mode", mode_name)
        elif base == "PARM":
            self.params[null_term(v[col["Name"]])] = float(v[col["Value"]])
        elif base == "MSG":
            text = null_term(v[col["Message"]])
            if not self.firmware and vehicle_type_from_text(text) is not None:
                self.firmware = text
                self.mav_type = vehicle_type_from_text(text)
                yield t, Event(t, "vehicle", str(self.mav_type))

    def trim_rad(self) -> tuple[float, float]:
        """AHRS_TRIM_X / _Y (rad): the roll and pitch the autopilot subtracts from its logged Euler
        angles (ArduPilot's getEulerAngles: euler - trim)."""
        return self.params.get("AHRS_TRIM_X", 0.0), self.params.get("AHRS_TRIM_Y", 0.0)

    def _scale(self, fmt: Any, field: str) -> float:
        """SI scale of a field, from FMTU when the log has it (new format), else ArduPilot's units."""
        expected = _EXPECTED_UNITS[field]
        unit = fmt.get_unit(field) if fmt.units is not None else ""
        if not unit:
            self.units_checked[f"{fmt.name}.{field}"] = f"assumed {next(iter(expected))} (no FMTU)"
            return next(iter(expected.values()))
        if unit not in expected:
            raise ValueError(f"{fmt.name}.{field}: unit {unit!r} is not one of {sorted(expected)}")
        self.units_checked[f"{fmt.name}.{field}"] = f"FMTU {unit}"
        return expected[unit]


def _gnss_fix(v: list[Any], col: dict[str, int], status: int) -> GnssFix:
    """A GPS record as a fix: ground speed and course (deg) to north/east, VZ is down-positive (it is
    the receiver's NED velocity); HDop is not an accuracy, so none is claimed."""
    speed = float(v[col["Spd"]])
    course = math.radians(float(v[col["GCrs"]]))
    vz = float(v[col["VZ"]]) if "VZ" in col else None
    return GnssFix(
        fix_type=status,
        latitude_deg=float(v[col["Lat"]]),
        longitude_deg=float(v[col["Lng"]]),
        altitude_m=float(v[col["Alt"]]),
        velocity_ned_m_s=(speed * math.cos(course), speed * math.sin(course), vz),
        satellites=int(v[col["NSats"]]) if "NSats" in col else None,
    )


def merge_by_time(items: Iterable[tuple[float, Item]], window_s: float) -> Iterator[Item]:
    """Re-order a nearly time-ordered stream: hold items ``window_s`` behind the newest time seen.

    Equal times keep their file order. Bounded memory: ``window_s`` of items.
    """
    heap: list[tuple[float, int, Item]] = []
    newest = -math.inf
    for seq, (t, item) in enumerate(items):
        if t > newest:
            newest = t
        elif t < newest - 1000.0:  # a reboot: flush what was held, then start over
            while heap:
                yield heapq.heappop(heap)[2]
            newest = t
        heapq.heappush(heap, (t, seq, item))
        limit = newest - window_s
        while heap and heap[0][0] <= limit:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


__all__ = ["DataflashReader", "DataflashSource", "MergedSource", "merge_by_time"]
