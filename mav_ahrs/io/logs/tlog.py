"""MAVLink telemetry logs (.tlog): records of an 8-byte big-endian timestamp (µs since the Unix epoch,
the ground station's wall clock) followed by one MAVLink 1 or 2 packet.

Parsed record by record with the generated ``ardupilotmega`` dialect's definitions: good frames of
numeric messages by mav_ahrs.io.mavlink.lean_decode (the same fields, faster), the rest by the dialect's
pure codec (``MAVLink.decode``: no mavutil, no environment variables, no globals). The file is read in chunks;
nothing but the current chunk is held. Bad records are skipped and counted, never fatal:

* ``crc``: a well-framed packet whose checksum does not match (corruption, or a message whose
  definition differs from ours: its CRC_EXTRA is different). The next record is where it should be.
* ``unknown_message``: a well-framed packet of an id the dialect does not know.
* ``bad_frame``: no valid packet where one should start; the reader scans forward for the next
  record (a MAVLink start byte after a plausible timestamp, with a good CRC) and counts the bytes.
* a truncated tail (the file ends inside a record) is counted in ``truncated_tail_bytes``.

The wall-clock timestamp is kept for pacing a re-broadcast and for the date (WMM); sensor timing
always comes from the messages' own ``time_usec`` / ``time_boot_ms``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.core.rotation import quat_to_euler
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
from mav_ahrs.io.mavlink.decode import Ingest, IngestConfig, site_sample
from mav_ahrs.io.mavlink.lean_decode import decode as lean_decode
from mav_ahrs.io.mavlink.lean_decode import frame_length
from mav_ahrs.io.samples import plausible_position

_V1, _V2 = 0xFE, 0xFD
_PLAUSIBLE_STEP_US = 86_400 * 1_000_000  # a resync candidate's timestamp within a day of the last good one


def _message_id(buf: bytearray, start: int) -> int:
    """The message id in the header of the packet at ``start`` (MAVLink 1: byte 5; 2: bytes 7..9 LE)."""
    if buf[start] == _V1:
        return int(buf[start + 5])
    return int.from_bytes(buf[start + 7 : start + 10], "little")


def message_label(msg_id: int) -> str:
    """``"DISTANCE_SENSOR (132)"``, or ``"id 60000"`` for an id our dialect does not know."""
    known = mavlink2.mavlink_map.get(msg_id)
    return f"{known.msgname} ({msg_id})" if known is not None else f"id {msg_id}"


class TlogReader:
    """Iterate ``(wall_us, message)`` over a .tlog; ``stats`` fills as it goes. Re-iterable."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.stats = ReadStats()
        self.bytes_consumed = 0
        self._in_garbage = False

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        self.stats = ReadStats(bytes_total=self.path.stat().st_size)
        with open(self.path, "rb") as fh:
            yield from self._records(fh)

    def _records(self, fh: BinaryIO) -> Iterator[tuple[int, Any]]:
        st = self.stats
        codec = mavlink2.MAVLink(None)
        buf = bytearray()
        pos = 0
        offset = 0  # file offset of buf[0]
        eof = False
        last_ts: int | None = None
        self._in_garbage = False
        while True:
            if not eof and len(buf) - pos < 8 + 280 + 9:
                pos, offset, eof = refill(fh, buf, pos, offset)
                self.bytes_consumed = offset
            remaining = len(buf) - pos
            if remaining == 0:
                break
            if remaining < 8 + 3:
                if eof:
                    if self._in_garbage:
                        st.bytes_skipped += remaining
                    else:
                        st.truncated_tail_bytes += remaining
                    break
                continue
            magic = buf[pos + 8]
            n = frame_length(buf, pos + 8) if magic in (_V1, _V2) else None
            if n is None:
                pos = self._resync(buf, pos, last_ts)
                continue
            if pos + 8 + n > len(buf):
                if eof:
                    st.truncated_tail_bytes += remaining
                    break
                continue
            ts = int.from_bytes(buf[pos : pos + 8], "big")
            msg = lean_decode(buf, pos + 8, n)
            try:
                if msg is None:  # not plainly good, or not numeric: pymavlink decodes it, or says why not
                    msg = codec.decode(buf[pos + 8 : pos + 8 + n])
            except mavlink2.MAVError as exc:
                if self._next_is_record(buf, pos + 8 + n, eof):
                    st.records += 1
                    st.bad["crc" if "CRC" in exc.message else "bad_message"] += 1
                    st.bad_by_message[message_label(_message_id(buf, pos + 8))] += 1
                    pos += 8 + n
                    last_ts = ts
                else:
                    pos = self._resync(buf, pos, last_ts)
                continue
            st.records += 1
            pos += 8 + n
            last_ts = ts
            self._in_garbage = False
            mtype = msg.get_type()
            if mtype.startswith("UNKNOWN_"):
                st.bad["unknown_message"] += 1
                st.bad_by_message[message_label(_message_id(buf, pos - n))] += 1
                continue
            st.by_type[mtype] += 1
            self.bytes_consumed = offset + pos  # exact, for progress by bytes (a chunk is 1 MiB)
            yield ts, msg
        st.bytes_read = offset + pos
        self.bytes_consumed = st.bytes_total

    @staticmethod
    def _next_is_record(buf: bytearray, at: int, eof: bool) -> bool:
        """Framing check after a failed decode: the next record starts right after this one."""
        if at + 8 >= len(buf):
            return eof or at + 8 >= len(buf)  # at the end of the buffer: give it the benefit of the doubt
        return buf[at + 8] in (_V1, _V2)

    def _resync(self, buf: bytearray, pos: int, last_ts: int | None) -> int:
        """Skip forward to the next plausible record start in ``buf``; count the bytes skipped."""
        codec = mavlink2.MAVLink(None)
        i = pos + 1
        end = len(buf) - 11
        while i < end:
            if buf[i + 8] in (_V1, _V2):
                ts = int.from_bytes(buf[i : i + 8], "big")
                if last_ts is None or abs(ts - last_ts) < _PLAUSIBLE_STEP_US:
                    n = frame_length(buf, i + 8)
                    if n is not None and i + 8 + n <= len(buf):
                        try:
                            ok = not codec.decode(buf[i + 8 : i + 8 + n]).get_type().startswith("UNKNOWN_")
                        except mavlink2.MAVError:
                            ok = False
                        if ok:
                            break
            i += 1
        if i >= end:
            i = max(end, pos + 1)  # nothing plausible yet: keep the last bytes for the next chunk
        self.stats.bytes_skipped += i - pos
        if not self._in_garbage:  # one count per stretch of garbage
            self.stats.bad["bad_frame"] += 1
            self._in_garbage = True
        return i


# ---------------------------------------------------------------------------- messages -> items
_TIME_USEC_SINCE_BOOT = ("RAW_IMU", "HIGHRES_IMU")
_GCS = 6
_AUTOPILOT_INVALID = 8
_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED


class MavlinkRefs:
    """Autopilot references, fixes and events from decoded MAVLink messages.

    Only the autopilot's own component counts (the first HEARTBEAT that names a real autopilot and
    is not a GCS): camera, companion and GCS components have clocks and estimates of their own.
    Messages without a timestamp (AHRS2, VFR_HUD, SIMSTATE, HEARTBEAT) take the newest autopilot time;
    SIM_STATE takes the newest ATTITUDE's (ArduPilot sends them in the same scheduler slot).
    """

    def __init__(self) -> None:
        self.autopilot: tuple[int, int] | None = None
        self.mav_type: int | None = None
        self.t_s: float | None = None
        self.unix_time_s: float | None = None
        self._armed: bool | None = None
        self._mode: int | None = None
        self._attitude_t: float | None = None

    def feed(self, msg: Any) -> list[Item]:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT" and self.autopilot is None:
            if msg.autopilot != _AUTOPILOT_INVALID and msg.type != _GCS:
                self.autopilot = src
                self.mav_type = int(msg.type)
                t_first = self.t_s if self.t_s is not None else 0.0
                return [Event(t_first, "vehicle", str(self.mav_type)), *self.feed(msg)]
        if self.autopilot is not None and src != self.autopilot:
            return []
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None:
            self.t_s = tb * 1e-3
        elif mtype in _TIME_USEC_SINCE_BOOT:
            self.t_s = msg.time_usec * 1e-6
        t = self.t_s
        if t is None:
            return []
        out: list[Item] = []
        if mtype == "ATTITUDE":
            self._attitude_t = t
            out.append(RefAttitude(t, "ATTITUDE", msg.roll, msg.pitch, msg.yaw))
        elif mtype == "ATTITUDE_QUATERNION":
            r, p, y = quat_to_euler((msg.q1, msg.q2, msg.q3, msg.q4))
            out.append(RefAttitude(t, "ATTITUDE_QUATERNION", r, p, y))
        elif mtype in ("AHRS2", "AHRS3"):
            out.append(RefAttitude(t, mtype, msg.roll, msg.pitch, msg.yaw))
        elif mtype == "SIMSTATE":
            out.append(RefAttitude(t, "SIMSTATE", msg.roll, msg.pitch, msg.yaw))
        elif mtype == "SIM_STATE":
            # ArduPilot SITL truth: no timestamp; sent in ATTITUDE's 20 ms bucket, so it takes that time.
            ts = self._attitude_t if self._attitude_t is not None else t
            r, p, y = quat_to_euler((msg.q1, msg.q2, msg.q3, msg.q4))
            out.append(RefAttitude(ts, "SIM_STATE", r, p, y))
            out.append(RefAltitude(ts, "SIM_STATE.alt", msg.alt, True))
        elif mtype == "GLOBAL_POSITION_INT":
            fix = site_sample(msg, t)
            if fix is not None:
                out.append(RefAltitude(t, "GLOBAL_POSITION_INT.alt", msg.alt * 1e-3, True))
                out.append(fix)
            out.append(RefAltitude(t, "GLOBAL_POSITION_INT.relative_alt", msg.relative_alt * 1e-3, False))
        elif mtype == "GPS_RAW_INT":
            fix = site_sample(msg, t)
            if fix is not None:
                out.append(fix)
        elif mtype == "VFR_HUD":
            # Relative on most ArduPilot versions (AMSL on some): compared with its offset removed.
            out.append(RefAltitude(t, "VFR_HUD.alt", msg.alt, False))
        elif mtype == "ALTITUDE":
            out.append(RefAltitude(t, "ALTITUDE.altitude_amsl", msg.altitude_amsl, True))
        elif mtype == "SYSTEM_TIME":
            clock = site_sample(msg, t)
            if clock is not None:
                self.unix_time_s = clock.unix_time_s
                out.append(clock)
        elif mtype == "HEARTBEAT":
            armed = bool(msg.base_mode & _ARMED)
            if armed != self._armed:
                out.append(Event(t, "armed" if armed else "disarmed"))
                self._armed = armed
            if msg.custom_mode != self._mode:
                from mav_ahrs.io.logs.modes import ardupilot_mode_name

                self._mode = int(msg.custom_mode)
                out.append(Event(t, "mode", ardupilot_mode_name(self.mav_type, self._mode)))
        return out


# ---------------------------------------------------------------------------- survey
# Tie-break only: streams are ranked by a usable magnetometer first, then by rate (message count).
_IMU_PREFERENCE = ("RAW_IMU", "HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
_BARO_PREFERENCE = ("SCALED_PRESSURE", "HIGHRES_IMU", "SCALED_PRESSURE2", "SCALED_PRESSURE3")
_HR_MAG = 0x01C0
_HR_PRESSURE = 0x0200


def stream_label(mtype: str, instance: int = 0) -> str:
    """The label a stream has in replay (``RAW_IMU[0]``; SCALED_IMUn and SCALED_PRESSUREn have none)."""
    return f"{mtype}[{instance}]" if mtype in ("RAW_IMU", "HIGHRES_IMU") else mtype


def parse_stream_label(label: str) -> tuple[str, int]:
    """``RAW_IMU[1]`` -> ("RAW_IMU", 1); ``SCALED_IMU2`` -> ("SCALED_IMU2", 0); ValueError otherwise."""
    text = label.strip()
    mtype, sep, rest = text.partition("[")
    inst = 0
    if sep:
        if not rest.endswith("]") or not rest[:-1].isdigit():
            raise ValueError(f"stream label {label!r}: expected e.g. RAW_IMU[0]")
        inst = int(rest[:-1])
    return mtype.strip().upper(), inst


@dataclass
class TlogSurvey:
    """What the start of a tlog holds: which messages carry the sensors, and the site and date.

    Counts are per stream label (``RAW_IMU[0]``, ``HIGHRES_IMU[1]``, ``SCALED_IMU2``,
    ``SCALED_PRESSURE``), over the same stretch of the log, so they compare as rates."""

    counts: Counter[str] = field(default_factory=Counter)
    nonzero_imu: Counter[str] = field(default_factory=Counter)  # accel or gyro not all zero
    nonzero_mag: Counter[str] = field(default_factory=Counter)  # a field (HIGHRES_IMU: flagged updated)
    baro: Counter[str] = field(default_factory=Counter)  # messages carrying a pressure
    first_wall_us: int | None = None
    position: Position | None = None
    unix_time_s: float | None = None
    autopilot: int | None = None  # MAV_AUTOPILOT of the source's HEARTBEAT
    bytes_surveyed: int = 0

    def imu_ranking(self) -> list[str]:
        """IMU stream labels, best first: with a magnetometer, then the highest rate."""

        def key(label: str) -> tuple[int, int, int, int]:
            mtype, inst = parse_stream_label(label)
            pref = _IMU_PREFERENCE.index(mtype) if mtype in _IMU_PREFERENCE else len(_IMU_PREFERENCE)
            return (-int(self.nonzero_mag[label] > 0), -self.nonzero_imu[label], inst, pref)

        return sorted((lb for lb in self.nonzero_imu if self.nonzero_imu[lb]), key=key)

    def labels(self) -> dict[str, list[str]]:
        """Every stream the surveyed stretch has, per role (what --imu / --mag / --baro accept)."""
        return {
            "imu": sorted(lb for lb in self.counts if self.counts[lb]),
            "mag": sorted(lb for lb in self.nonzero_mag if self.nonzero_mag[lb]),
            "baro": sorted(lb for lb in self.baro if self.baro[lb]),
        }

    def ingest_config(
        self, imu: str | None = None, mag: str | None = None, baro: str | None = None, **overrides: Any
    ) -> IngestConfig:
        """The ingest configuration for the best streams, or for the labels given."""
        ranking = self.imu_ranking()
        imu_label = imu or (ranking[0] if ranking else "RAW_IMU[0]")
        if mag is None:
            with_mag = [lb for lb in ranking if self.nonzero_mag[lb]]
            mag = imu_label if self.nonzero_mag[imu_label] else (with_mag[0] if with_mag else None)
        if baro is None:
            order = {m: i for i, m in enumerate(_BARO_PREFERENCE)}
            have = [lb for lb in self.baro if self.baro[lb]]
            have.sort(key=lambda lb: (order.get(parse_stream_label(lb)[0], 99), parse_stream_label(lb)[1]))
            baro = have[0] if have else "SCALED_PRESSURE"
        imu_m, imu_i = parse_stream_label(imu_label)
        kwargs: dict[str, Any] = {"imu_message": imu_m, "imu_instance": imu_i}
        if mag is not None:
            mag_m, mag_i = parse_stream_label(mag)
            kwargs.update(mag_message=mag_m, mag_instance=mag_i)
        kwargs["baro_message"] = parse_stream_label(baro)[0]
        kwargs.update(overrides)
        return IngestConfig(**kwargs)


def survey_tlog(
    path: str | Path, max_bytes: int = 64 << 20, imu_span_s: float = 60.0, wait_for_fix: bool = True
) -> TlogSurvey:
    """Read the start of the log: until a 3-D fix and ``imu_span_s`` of IMU data, or ``max_bytes``.
    ``wait_for_fix=False``: ``imu_span_s`` of IMU data only (enough to choose the messages)."""
    reader = TlogReader(path)
    sv = TlogSurvey()
    refs = MavlinkRefs()
    imu_t0: float | None = None
    imu_t1 = 0.0
    for wall_us, msg in reader:
        if sv.first_wall_us is None:
            sv.first_wall_us = wall_us
        mtype = msg.get_type()
        for item in refs.feed(msg):
            if isinstance(item, Position) and sv.position is None:
                if plausible_position(item.lat_deg, item.lon_deg):
                    sv.position = item
        if mtype == "HEARTBEAT" and sv.autopilot is None and refs.autopilot is not None:
            sv.autopilot = int(msg.autopilot)
        if mtype in _IMU_PREFERENCE:
            if refs.autopilot is not None and (msg.get_srcSystem(), msg.get_srcComponent()) != refs.autopilot:
                continue
            label = stream_label(mtype, getattr(msg, "id", 0))
            sv.counts[label] += 1
            if any((msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)):
                sv.nonzero_imu[label] += 1
                t = refs.t_s or 0.0
                imu_t0 = t if imu_t0 is None else imu_t0
                imu_t1 = t
            mag_flagged = mtype != "HIGHRES_IMU" or msg.fields_updated & _HR_MAG == _HR_MAG
            if mag_flagged and any((msg.xmag, msg.ymag, msg.zmag)):
                sv.nonzero_mag[label] += 1
            if mtype == "HIGHRES_IMU" and msg.fields_updated & _HR_PRESSURE:
                sv.baro[label] += 1
        elif mtype.startswith("SCALED_PRESSURE"):
            sv.baro[mtype] += 1
        long_enough = imu_t0 is not None and imu_t1 - imu_t0 >= imu_span_s
        if long_enough and (sv.position is not None or not wait_for_fix):
            break
        if reader.bytes_consumed > max_bytes:
            break
        if long_enough and imu_t1 - (imu_t0 or 0.0) >= 5 * imu_span_s:
            break
    sv.unix_time_s = refs.unix_time_s
    sv.bytes_surveyed = reader.bytes_consumed
    return sv


# ---------------------------------------------------------------------------- source
class TlogSource(ReaderSource):
    """A .tlog as a stream of items: SI samples through :class:`Ingest` (exactly as the live service
    feeds it), then the autopilot's references, fixes and events."""

    format = "tlog"

    def __init__(self, path: str | Path, ingest_cfg: IngestConfig) -> None:
        self.path = Path(path)
        self.ingest_cfg = ingest_cfg
        self.reader = TlogReader(path)
        self.ingest = Ingest(ingest_cfg)
        self.refs = MavlinkRefs()
        self.messages: Any = None  # optional callback(wall_us, msg) for re-broadcast

    def counters(self) -> dict[str, int]:
        return dict(self.ingest.counters)

    def __iter__(self) -> Iterator[Item]:
        self.ingest = Ingest(self.ingest_cfg)
        self.refs = MavlinkRefs()
        ingest = self.ingest
        refs = self.refs
        tap = self.messages
        for wall_us, msg in self.reader:
            if tap is not None:
                tap(wall_us, msg)
            if msg.get_type() == "COMMAND_LONG":  # the service answers these; no samples in them
                continue
            yield from ingest.feed(msg)
            yield from refs.feed(msg)


__all__ = [
    "MavlinkRefs",
    "TlogReader",
    "TlogSource",
    "TlogSurvey",
    "parse_stream_label",
    "stream_label",
    "survey_tlog",
]
