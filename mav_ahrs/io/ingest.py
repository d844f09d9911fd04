"""Decoded MAVLink sensor messages -> SI samples: wire units, time and frame are converted here, once.

* Time comes from the message (``time_usec`` or ``time_boot_ms``), never from arrival. Each stream
  (imu, mag, baro) keeps its own clock in integer microseconds, so duplicate detection is exact.
  Same stamp as the last: duplicate (dropped). Earlier by less than ``reboot_threshold_s``:
  reordered (dropped). Earlier by more: autopilot reboot (emitted; the estimator restarts its
  time base on it).
* Stale repeats (ArduCopter repeats its 10 Hz compass and baro values in every RAW_IMU /
  SCALED_PRESSURE) are not measurements: a mag vector or a (pressure, temperature) pair
  bit-identical to the previous one on its stream is dropped. HIGHRES_IMU says so itself in
  ``fields_updated``. A genuinely unchanged reading (quantised, very still) is dropped too:
  losing one sample costs less than fusing a repeat as new.
* Wire units: RAW_IMU per the configured LSBs (ArduPilot: calibrated mg, mrad/s, mgauss);
  SCALED_IMU/2/3 mg, mrad/s, mgauss, cdegC; HIGHRES_IMU SI with gauss, hPa, degC;
  SCALED_PRESSURE/2/3 hPa, cdegC.
* The sensor -> body rotation is one fixed 3x3 matrix, applied to gyro, accel and mag.
* Assumes all configured streams share one time base (since boot, as ArduPilot and PX4 send).

Pure: no I/O, no clock.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.core.aid_sources.gnss import GnssFix
from mav_ahrs.io.held import HeldTracker
from mav_ahrs.io.samples import (
    BaroSample,
    GnssSample,
    ImuSample,
    MagSample,
    Position,
    Sample,
    SiteSample,
    SystemTime,
    Vec3,
)

IMU_MESSAGES = ("RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU")
BARO_MESSAGES = ("SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3", "HIGHRES_IMU")
_INSTANCED = ("RAW_IMU", "HIGHRES_IMU")  # carry an ``id`` field; SCALED_IMUn are numbered by type

G_PER_MG_M_S2 = 9.80665e-3  # m/s^2 per mg (ArduPilot's GRAVITY_MSS / 1000)
# HIGHRES_IMU mag: gauss per wire unit by MAV_AUTOPILOT (the spec says gauss; ArduPilot 4.7-dev, 3, sends
# 1e6x that). Only a tie-break: the magnitude decides (a real field is 0.05..3 gauss anywhere on earth).
HIGHRES_MAG_UNIT_GAUSS = {3: 1e-6}
MAG_PLAUSIBLE_GAUSS = (0.05, 3.0)
_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6

# HIGHRES_IMU fields_updated bits (HIGHRES_IMU_UPDATED_FLAGS).
HR_ACCEL_GYRO = 0x003F
HR_MAG = 0x01C0
HR_ABS_PRESSURE = 0x0200
HR_TEMPERATURE = 0x1000

STREAMS = ("imu", "mag", "baro")
COUNTER_NAMES = (
    *STREAMS,  # samples emitted
    *(f"{s}_{e}" for e in ("duplicates", "reordered", "reboots", "nonfinite") for s in STREAMS),
    "imu_not_updated",  # HIGHRES_IMU without all accel and gyro bits
    "mag_stale",  # a held (repeated) value within the sensor's own update interval: not a measurement
    "baro_stale",
    "mag_held",  # an unchanged value after the sensor's update interval: a genuine reading, emitted
    "baro_held",
    "mag_unit_suspect",
    "mag_unit_rescaled",  # HIGHRES_IMU mag in a non-spec unit (ArduPilot), converted to gauss
    "wrong_source",
    "other_instance",
    "gnss",  # GNSS fixes emitted
    "gnss_unstamped",  # a GNSS fix before any IMU time to stamp it with
    "ignored_type",
    "source_changes",  # provisional source lock replaced by an autopilot heartbeat
    # Clock validation (live: ``feed(msg, now=...)``): named rejections, never a new time base.
    *(
        f"{s}_{e}"
        for e in ("time_invalid", "time_jump", "time_back", "gaps", "clock_changes", "two_clocks")
        for s in STREAMS
    ),
    "wrong_component",  # the source's system id, another component (a spoofer's favourite)
    "unsigned_refused",  # ingest.require_signed with a key: unsigned or badly signed sensor data
    "other_autopilot",  # heartbeats of an autopilot that is not the source
    "boot_changes",  # SYSTEM_TIME of the source says it rebooted
)
MAX_T_US = 1 << 52  # beyond any boot or UNIX time in microseconds (140 years): never a time base

Matrix3 = tuple[Vec3, Vec3, Vec3]


@dataclass(frozen=True)
class IngestConfig:
    """Which messages feed which stream, wire scales, mounting and source. Validated on creation."""

    imu_message: str = "RAW_IMU"
    """RAW_IMU | SCALED_IMU | SCALED_IMU2 | SCALED_IMU3 | HIGHRES_IMU."""
    imu_instance: int = 0
    """RAW_IMU.id / HIGHRES_IMU.id of the IMU (and of HIGHRES_IMU baro); ignored for SCALED_IMUn."""
    mag_message: str | None = None
    """Message carrying the magnetometer; None: the IMU message. Any IMU message type."""
    mag_instance: int | None = None
    """RAW_IMU.id / HIGHRES_IMU.id of the magnetometer; None: imu_instance."""
    baro_message: str = "SCALED_PRESSURE"
    """SCALED_PRESSURE | SCALED_PRESSURE2 | SCALED_PRESSURE3 | HIGHRES_IMU."""
    raw_imu_accel_lsb_m_s2: float = G_PER_MG_M_S2
    """RAW_IMU is 'sensor units'; ArduPilot sends calibrated mg."""
    raw_imu_gyro_lsb_rad_s: float = 1e-3
    """RAW_IMU gyro scale; ArduPilot: mrad/s."""
    raw_imu_mag_lsb_gauss: float = 1e-3
    """RAW_IMU mag scale; ArduPilot: mgauss."""
    sensor_rotation: str = "NONE"
    """MAV_SENSOR_ORIENTATION name without its prefix (NONE, YAW_90, ROLL_180_YAW_45, ...), or CUSTOM."""
    sensor_rotation_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """With CUSTOM: the sensor -> body rotation as ZYX roll, pitch, yaw (v_body = Rz Ry Rx v_sensor)."""
    source_system: int | None = None
    """Accept sensor messages only from this system id. None: the system of the first HEARTBEAT that
    names a real autopilot (until one is heard, the first system that sends sensor messages); another
    autopilot takes over only after the current source has been silent (``source_silent_s``)."""
    source_component: int | None = None
    """...and from this component id. None: the component of the source's autopilot HEARTBEAT."""
    source_silent_s: float = 2.0
    """An auto-detected source this long silent (wall clock) yields to another autopilot's heartbeats."""
    require_signed: bool = False
    """With a signing key configured: sensor data must be signed (unsigned is counted and dropped)."""
    gcs_systems: tuple[int, ...] = (255, 245)
    """System ids whose unsigned output-changing commands are obeyed (QGC/Mission Planner 255, MAVSDK
    245). With a signing key set, those commands must be signed instead."""
    time_jump_s: float = 0.25
    """A forward step above max(this, 5 sample intervals) not explained by the wall clock is a jump:
    rejected (named, counted), unless it becomes a sustained clock of its own (``clock_confirm_n``)."""
    clock_confirm_n: int = 10
    """Consistent samples on a new clock, with the old clock silent meanwhile, that make it the time
    base (a reboot); while the old clock still runs, the new one is a second clock (a fault)."""
    highres_mag_unit_gauss: float | None = None
    """Gauss per HIGHRES_IMU mag unit (the spec: 1). None: detected from the first plausible field's
    magnitude (a power of 1000 off), the source autopilot's known unit breaking a tie (ArduPilot 4.7-dev
    sends 1e6x the spec value)."""
    mag_expected_gauss: float = 0.5
    """A mag norm outside [expected / 4, expected * 4] is a unit error: counted, not emitted."""
    reboot_threshold_s: float = 1.0
    """Time going back by more than this is an autopilot reboot (emitted, counted)."""

    def __post_init__(self) -> None:
        if self.imu_message not in IMU_MESSAGES:
            raise ValueError(f"imu_message: {self.imu_message!r} is not one of {', '.join(IMU_MESSAGES)}")
        if self.mag_message is not None and self.mag_message not in IMU_MESSAGES:
            raise ValueError(f"mag_message: {self.mag_message!r} is not one of {', '.join(IMU_MESSAGES)}")
        if self.baro_message not in BARO_MESSAGES:
            raise ValueError(f"baro_message: {self.baro_message!r} is not one of {', '.join(BARO_MESSAGES)}")
        for name in ("imu_instance", "mag_instance"):
            v = getattr(self, name)
            if v is not None and (not _is_int(v) or not 0 <= v <= 255):
                raise ValueError(f"{name}: {v!r} is not an integer in 0..255")
        if self.source_system is not None and (
            not _is_int(self.source_system) or not 1 <= self.source_system <= 255
        ):
            raise ValueError(f"source_system: {self.source_system!r} is not an integer in 1..255")
        if self.source_component is not None and (
            not _is_int(self.source_component) or not 0 <= self.source_component <= 255
        ):
            raise ValueError(f"source_component: {self.source_component!r} is not an integer in 0..255")
        if not all(_is_int(v) and 1 <= v <= 255 for v in self.gcs_systems):
            raise ValueError(f"gcs_systems: {self.gcs_systems!r} are not all integers in 1..255")
        if not _is_int(self.clock_confirm_n) or not 2 <= self.clock_confirm_n <= 1000:
            raise ValueError(f"clock_confirm_n: {self.clock_confirm_n!r} is not an integer in 2..1000")
        for name in (
            "raw_imu_accel_lsb_m_s2",
            "raw_imu_gyro_lsb_rad_s",
            "raw_imu_mag_lsb_gauss",
            "mag_expected_gauss",
            "reboot_threshold_s",
            "time_jump_s",
            "source_silent_s",
        ):
            v = getattr(self, name)
            if not _is_number(v) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: {v!r} must be a finite number > 0")
        rpy = self.sensor_rotation_rpy_deg
        if len(rpy) != 3 or not all(_is_number(v) and math.isfinite(v) for v in rpy):
            raise ValueError(f"sensor_rotation_rpy_deg: {rpy!r} is not 3 finite numbers")
        sensor_rotation_matrix(self.sensor_rotation, rpy)  # raises with the key name

    @property
    def effective_mag_message(self) -> str:
        return self.mag_message if self.mag_message is not None else self.imu_message

    @property
    def effective_mag_instance(self) -> int:
        return self.mag_instance if self.mag_instance is not None else self.imu_instance


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


# ---------------------------------------------------------------------------- rotation
_TOKEN = re.compile(r"(ROLL|PITCH|YAW)_(\d+)")


@functools.cache
def orientation_names() -> tuple[str, ...]:
    """The MAV_SENSOR_ORIENTATION names (without prefix) accepted here: multiples of 45 degrees."""
    names = []
    for entry in mavlink2.enums["MAV_SENSOR_ORIENTATION"].values():
        name = entry.name.removeprefix("MAV_SENSOR_ROTATION_")
        if name == "CUSTOM" or name.startswith("ENUM_END"):
            continue
        if _rpy_from_name(name) is not None:
            names.append(name)
    return tuple(names)


def _rpy_from_name(name: str) -> tuple[float, float, float] | None:
    """Roll, pitch, yaw in degrees from e.g. ROLL_180_YAW_45; None unless every angle is k*45."""
    if name == "NONE":
        return (0.0, 0.0, 0.0)
    angles = {"ROLL": 0.0, "PITCH": 0.0, "YAW": 0.0}
    pos = 0
    for m in _TOKEN.finditer(name):
        if m.start() != pos:
            return None
        angles[m.group(1)] = float(m.group(2))
        pos = m.end() + 1  # skip the "_" between tokens
    if pos != len(name) + 1 or any(a % 45.0 for a in angles.values()):
        return None
    return (angles["ROLL"], angles["PITCH"], angles["YAW"])


def sensor_rotation_matrix(rotation: str, rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Matrix3:
    """R with v_body = R v_sensor: Rz(yaw) Ry(pitch) Rx(roll), as ArduPilot applies its rotations."""
    name = rotation.strip().upper().removeprefix("MAV_SENSOR_ROTATION_")
    if name == "CUSTOM":
        rpy = rpy_deg
    else:
        parsed = _rpy_from_name(name)
        if parsed is None or name not in orientation_names():
            raise ValueError(
                f"sensor_rotation: {rotation!r} is not a 45-degree MAV_SENSOR_ORIENTATION name "
                "(e.g. NONE, YAW_90, ROLL_180) or CUSTOM"
            )
        rpy = parsed
    cr, sr = _cos_sin(rpy[0])
    cp, sp = _cos_sin(rpy[1])
    cy, sy = _cos_sin(rpy[2])
    return (
        _row(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        _row(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        _row(-sp, cp * sr, cp * cr),
    )


def _row(a: float, b: float, c: float) -> Vec3:
    return (_snap(a), _snap(b), _snap(c))


def _cos_sin(deg: float) -> tuple[float, float]:
    # Exact 0 / +-1 for multiples of 90 degrees, so orthogonal mountings are pure axis swaps.
    a = math.radians(deg)
    return _snap(math.cos(a)), _snap(math.sin(a))


def _snap(v: float) -> float:
    r = float(round(v))
    return r + 0.0 if abs(v - r) < 1e-12 else v  # + 0.0: no -0.0


def _rotate(m: Matrix3 | None, v: Vec3) -> Vec3:
    if m is None:
        return v
    x, y, z = v
    r0, r1, r2 = m
    return (
        r0[0] * x + r0[1] * y + r0[2] * z,
        r1[0] * x + r1[1] * y + r1[2] * z,
        r2[0] * x + r2[1] * y + r2[2] * z,
    )


# ---------------------------------------------------------------------------- ingest
@dataclass(slots=True)
class _Stream:
    last_t_us: int | None = None
    last_raw: tuple[float, ...] | None = None  # wire values of the last message, for stale repeats
    last_wall: float | None = None  # arrival (monotonic s) of the last accepted sample
    step_us: float = 0.0  # typical accepted step (EWMA), scales the jump threshold
    cand_t_us: int | None = None  # a clock that does not continue ours: its last stamp
    cand_n: int = 0  # its consistent samples so far
    est_hits: int = 0  # our clock's samples accepted since the candidate appeared
    cand_quiet: int = 0  # ...and since the candidate's last sample
    reorder_score: float = 0.0  # decays per accepted sample: many reorders = someone runs ahead
    two_clocks: bool = False  # reported for this episode
    reboot_hint: bool = False  # SYSTEM_TIME said the source rebooted: follow the new clock at once
    rate: float = 1.0  # stream seconds per wall second (a log fed at 6x real time: 6)
    win_t_us: int | None = None  # the start of the window that measures ``rate``
    win_wall: float = 0.0


class Ingest:
    """Feed decoded messages one at a time; get 0..3 SI samples back. See the module docstring."""

    def __init__(self, cfg: IngestConfig) -> None:
        self.cfg = cfg
        rot = sensor_rotation_matrix(cfg.sensor_rotation, cfg.sensor_rotation_rpy_deg)
        identity = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        self._rot: Matrix3 | None = None if rot == identity else rot
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self._locked_system: int | None = cfg.source_system
        self._lock_final = cfg.source_system is not None and cfg.source_component is not None
        self._locked_component: int | None = cfg.source_component
        self._from_heartbeat = False  # the lock came from an autopilot HEARTBEAT (not just sensor data)
        self._source_seen: float | None = None  # arrival of the source's last message (monotonic s)
        self._candidate: tuple[int, int] | None = None  # another autopilot's heartbeats since...
        self._candidate_n = 0
        self._boot_ms: int | None = None
        self.require_signed = False  # set by the service when a key is configured and cfg asks for it
        self._streams = {s: _Stream() for s in STREAMS}
        # message type -> [(stream, instance or None)], in emit order imu, mag, baro
        self._roles: dict[str, list[tuple[str, int | None]]] = {}
        wanted = (
            ("imu", cfg.imu_message, cfg.imu_instance),
            ("mag", cfg.effective_mag_message, cfg.effective_mag_instance),
            ("baro", cfg.baro_message, cfg.imu_instance),
        )
        for stream, mtype, inst in wanted:
            self._roles.setdefault(mtype, []).append((stream, inst if mtype in _INSTANCED else None))
        lo, hi = cfg.mag_expected_gauss / 4.0, cfg.mag_expected_gauss * 4.0
        self._mag_norm_sq_range = (lo * lo, hi * hi)
        self._held = {"mag": HeldTracker(), "baro": HeldTracker()}
        self._hr_mag_scale: float | None = cfg.highres_mag_unit_gauss
        self.autopilot: int | None = None  # MAV_AUTOPILOT of the first real autopilot heartbeat
        self._reboot_us = round(cfg.reboot_threshold_s * 1e6)

    @property
    def locked_system(self) -> int | None:
        """The system id sensor messages are accepted from (None until one is known)."""
        return self._locked_system

    @property
    def source(self) -> tuple[int | None, int | None]:
        """(system, component) sensor data is accepted from; None parts are not known yet."""
        return self._locked_system, self._locked_component

    def is_source(self, msg: Any) -> bool:
        """The message comes from the sensor source (its system and component)."""
        system, component = msg.get_srcSystem(), msg.get_srcComponent()
        return bool(system == self._locked_system and component == self._locked_component)

    @property
    def two_clocks(self) -> list[str]:
        """Streams on which a second clock is running now."""
        return [name for name, st in self._streams.items() if st.two_clocks]

    def feed(self, msg: Any, now: float | None = None, signed: bool = False) -> list[Sample]:
        """One pymavlink MAVLink_message in; the SI samples it carries out (usually 0 or 1).

        ``now``: arrival time (monotonic s) for the live checks (a time jump explained by silence, the
        source's silence); None (replay) keeps the log's time as it is. ``signed``: the frame's
        signature was verified (see ``require_signed``)."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if self.autopilot is None and msg.autopilot != _MAV_AUTOPILOT_INVALID:
                self.autopilot = int(msg.autopilot) if msg.type != _MAV_TYPE_GCS else None
            self._heartbeat(msg, now)
            return []
        roles = self._roles.get(mtype)
        if roles is None and mtype not in ("SYSTEM_TIME", "GPS_RAW_INT"):
            self.counters["ignored_type"] += 1
            return []
        if self.require_signed and not signed:
            self.counters["unsigned_refused"] += 1  # before the lock: unsigned data cannot claim it
            return []
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self._locked_system is None:
            self._locked_system = sysid
        elif sysid != self._locked_system:
            self.counters["wrong_source"] += 1
            return []
        if self._locked_component is None:
            self._locked_component = compid
        elif compid != self._locked_component:
            self.counters["wrong_component"] += 1
            return []
        self._source_heard(now)
        if roles is None:
            if mtype == "GPS_RAW_INT":
                return self._gnss(msg)
            self._system_time(msg)
            return []
        out: list[Sample] = []
        matched = False
        for stream, inst in roles:
            if inst is not None and msg.id != inst:
                continue
            matched = True
            sample = self._decode(stream, mtype, msg, now)
            if sample is not None:
                self.counters[stream] += 1
                out.append(sample)
        if not matched:
            self.counters["other_instance"] += 1
        return out

    def _source_heard(self, now: float | None) -> None:
        self._source_seen = now
        self._candidate, self._candidate_n = None, 0

    def _heartbeat(self, msg: Any, now: float | None) -> None:
        if msg.autopilot == _MAV_AUTOPILOT_INVALID or msg.type == _MAV_TYPE_GCS:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == self.source:
            self._from_heartbeat = True
            self._source_heard(now)
            return
        cfg = self.cfg
        if self._lock_final or (cfg.source_system is not None and src[0] != cfg.source_system):
            self.counters["other_autopilot"] += 1
            return
        if self._locked_system is None or not self._from_heartbeat:
            # Nothing known, or a provisional lock from sensor data alone: the autopilot wins.
            if self._locked_system is not None:
                self.counters["source_changes"] += 1
            self._adopt(src, now)
            return
        # Another autopilot while ours is known: it takes over only once ours has gone silent (a fake
        # that spoke first must not lock the real one out; a live source cannot be displaced).
        self.counters["other_autopilot"] += 1
        if self._candidate != src:
            self._candidate, self._candidate_n = src, 0
        self._candidate_n += 1
        silent = now is None or self._source_seen is None or now - self._source_seen >= cfg.source_silent_s
        if self._candidate_n >= 2 and silent:
            self.counters["source_changes"] += 1
            self._adopt(src, now)

    def _adopt(self, src: tuple[int, int], now: float | None) -> None:
        self._locked_system = src[0]
        if self.cfg.source_component is None:
            self._locked_component = src[1]
        self._from_heartbeat = True
        self._streams = {s: _Stream() for s in STREAMS}  # its clock starts fresh
        self._boot_ms = None
        self._source_heard(now)

    def _gnss(self, msg: Any) -> list[Sample]:
        """GPS_RAW_INT -> GnssSample. Its time_usec may be UNIX time (the spec allows either): a stamp
        that is not on the IMU's boot clock (more than 10 s from it) takes the newest IMU time."""
        imu_us = self._streams["imu"].last_t_us
        if imu_us is None:
            self.counters["gnss_unstamped"] += 1
            return []
        t_us = int(msg.time_usec)
        if abs(t_us - imu_us) > 10_000_000:
            t_us = imu_us
        self.counters["gnss"] += 1
        return [GnssSample(t_us * 1e-6, gnss_fix_from_gps_raw_int(msg), "GPS_RAW_INT")]

    def _system_time(self, msg: Any) -> None:
        """SYSTEM_TIME from the source: time_boot_ms going back is a reboot, so follow the new clock."""
        if msg.get_type() != "SYSTEM_TIME":
            return
        boot_ms = int(msg.time_boot_ms)
        last, self._boot_ms = self._boot_ms, boot_ms
        if last is not None and last - boot_ms > self._reboot_us // 1000:
            self.counters["boot_changes"] += 1
            for st in self._streams.values():
                st.reboot_hint = True

    def _clock(self, stream: str, t_us: int, now: float | None = None) -> bool:
        """Per-stream time check against the stream's own clock; False drops the sample (counted)."""
        st = self._streams[stream]
        c = self.counters
        if not 0 <= t_us < MAX_T_US:
            c[f"{stream}_time_invalid"] += 1
            return False
        last = st.last_t_us
        if last is None:
            return self._accept(st, t_us, now)
        d = t_us - last
        if d == 0:
            c[f"{stream}_duplicates"] += 1
            return False
        jump_us = max(self.cfg.time_jump_s * 1e6, 5.0 * st.step_us)
        if 0 < d <= jump_us:
            if st.cand_t_us is not None:
                st.est_hits += 1
                st.cand_quiet += 1
                if st.cand_quiet > 4 * self.cfg.clock_confirm_n:
                    st.cand_t_us, st.cand_n, st.two_clocks = None, 0, False  # the other clock stopped
            return self._accept(st, t_us, now)
        if d < 0 and -d <= self._reboot_us:
            c[f"{stream}_reordered"] += 1
            st.reorder_score += 1.0
            if st.reorder_score > 10.0 and not st.two_clocks:
                # Interleaved stamps that keep going back: a second sender slightly ahead of ours.
                st.two_clocks = True
                c[f"{stream}_two_clocks"] += 1
            return False
        if now is None:
            # Replay: a log's gap is a gap and time going back far is a reboot (no wall clock to ask).
            if d < 0:
                c[f"{stream}_reboots"] += 1
                st.last_raw = None
            return self._accept(st, t_us, now)
        if d > 0 and st.last_wall is not None and d <= (now - st.last_wall) * 1.5e6 * st.rate + 50_000:
            c[f"{stream}_gaps"] += 1  # as much wall time passed (at the stream's pace): an outage
            return self._accept(st, t_us, now)
        return self._candidate_clock(stream, st, t_us, now, back=d < 0)

    def _candidate_clock(self, stream: str, st: _Stream, t_us: int, now: float, back: bool) -> bool:
        """A stamp that does not continue our clock: a jump, unless a new clock takes over by itself."""
        c = self.counters
        cfg = self.cfg
        cand = st.cand_t_us
        if cand is not None and 0 < t_us - cand <= max(cfg.time_jump_s * 1e6, 5.0 * st.step_us):
            st.cand_n += 1
        else:
            st.cand_n, st.est_hits = 1, 0
        st.cand_t_us, st.cand_quiet = t_us, 0
        if (back and st.reboot_hint) or (st.cand_n >= cfg.clock_confirm_n and st.est_hits == 0):
            # Our clock went silent and the new one is consistent: a reboot (or a restarted feeder).
            c[f"{stream}_reboots" if back else f"{stream}_clock_changes"] += 1
            st.reboot_hint = False
            st.last_raw = None  # a new boot: nothing to be a stale repeat of
            st.cand_t_us, st.cand_n, st.two_clocks, st.step_us = None, 0, False, 0.0
            return self._accept(st, t_us, now)
        c[f"{stream}_time_back" if back else f"{stream}_time_jump"] += 1
        if st.cand_n >= 3 and st.est_hits >= 3 and not st.two_clocks:
            st.two_clocks = True  # both clocks run: keep ours, say so
            c[f"{stream}_two_clocks"] += 1
        return False

    def _accept(self, st: _Stream, t_us: int, now: float | None) -> bool:
        if st.last_t_us is not None and t_us > st.last_t_us:
            step = t_us - st.last_t_us
            st.step_us = float(step) if st.step_us == 0.0 else st.step_us + 0.05 * (step - st.step_us)
        st.reorder_score *= 0.99
        st.last_t_us = t_us
        st.last_wall = now
        if now is not None:
            # The stream's pace over >= 2 s windows of accepted samples (a stream fed faster than real
            # time has longer honest steps after a loss); clamped, so that no pace excuses an hour.
            if st.win_t_us is None or t_us < st.win_t_us:
                st.win_t_us, st.win_wall = t_us, now
            elif now - st.win_wall >= 2.0:
                pace = (t_us - st.win_t_us) * 1e-6 / (now - st.win_wall)
                st.rate = min(max(pace, 1.0), 50.0)
                st.win_t_us, st.win_wall = t_us, now
        return True

    def _decode(self, stream: str, mtype: str, msg: Any, now: float | None = None) -> Sample | None:
        highres = mtype == "HIGHRES_IMU"
        t_us = int(msg.time_usec) if highres or mtype == "RAW_IMU" else int(msg.time_boot_ms) * 1000
        if not self._clock(stream, t_us, now):
            return None
        t_s = t_us * 1e-6
        if stream == "imu":
            return self._imu(mtype, msg, t_s)
        if stream == "mag":
            return self._mag(mtype, msg, t_s)
        return self._baro(mtype, msg, t_s)

    def _imu(self, mtype: str, msg: Any, t_s: float) -> ImuSample | None:
        cfg = self.cfg
        temp_c: float | None
        if mtype == "HIGHRES_IMU":
            if msg.fields_updated & HR_ACCEL_GYRO != HR_ACCEL_GYRO:
                self.counters["imu_not_updated"] += 1
                return None
            acc_scale = gyro_scale = 1.0
            temp_c = float(msg.temperature) if msg.fields_updated & HR_TEMPERATURE else None
        else:
            if mtype == "RAW_IMU":
                acc_scale, gyro_scale = cfg.raw_imu_accel_lsb_m_s2, cfg.raw_imu_gyro_lsb_rad_s
            else:
                acc_scale, gyro_scale = G_PER_MG_M_S2, 1e-3
            # cdegC; 0 means "no temperature" on the wire.
            temp_c = msg.temperature * 0.01 if msg.temperature != 0 else None
        acc = (msg.xacc * acc_scale, msg.yacc * acc_scale, msg.zacc * acc_scale)
        gyro = (msg.xgyro * gyro_scale, msg.ygyro * gyro_scale, msg.zgyro * gyro_scale)
        if not _finite(*acc, *gyro) or (temp_c is not None and not math.isfinite(temp_c)):
            self.counters["imu_nonfinite"] += 1
            return None
        return ImuSample(t_s, _rotate(self._rot, gyro), _rotate(self._rot, acc), temp_c, _label(mtype, msg))

    def _mag(self, mtype: str, msg: Any, t_s: float) -> MagSample | None:
        raw = (msg.xmag, msg.ymag, msg.zmag)
        st = self._streams["mag"]
        tracker = self._held["mag"]
        held = False
        if mtype == "HIGHRES_IMU":
            fresh = msg.fields_updated & HR_MAG == HR_MAG
            scale = self._highres_mag_scale(raw) if fresh else 1.0
        else:
            scale = self.cfg.raw_imu_mag_lsb_gauss if mtype == "RAW_IMU" else 1e-3
            if st.last_raw is None:
                tracker.reset()  # a new boot or source: nothing to be a repeat of
            fresh, held = tracker.update(raw, t_s)
            st.last_raw = raw
        # Stale first: HIGHRES_IMU may carry NaN in fields it has not updated.
        if not fresh:
            self.counters["mag_stale"] += 1
            return None
        m = (raw[0] * scale, raw[1] * scale, raw[2] * scale)
        if not _finite(*m):
            self.counters["mag_nonfinite"] += 1
            return None
        lo, hi = self._mag_norm_sq_range
        if not lo <= m[0] * m[0] + m[1] * m[1] + m[2] * m[2] <= hi:
            self.counters["mag_unit_suspect"] += 1
            return None
        if held:
            self.counters["mag_held"] += 1
        if scale != 1.0 and mtype == "HIGHRES_IMU":
            self.counters["mag_unit_rescaled"] += 1
        return MagSample(t_s, _rotate(self._rot, m), _label(mtype, msg), held, tracker.rate_hz)

    def _highres_mag_scale(self, raw: tuple[float, float, float]) -> float:
        """Gauss per HIGHRES_IMU mag unit: configured, or detected once from a plausible magnitude."""
        if self._hr_mag_scale is not None:
            return self._hr_mag_scale
        n = math.sqrt(sum(v * v for v in raw)) if _finite(*raw) else 0.0
        known = HIGHRES_MAG_UNIT_GAUSS.get(self.autopilot or -1, 1.0)
        for scale in (known, 1.0, 1e-3, 1e-6):
            if MAG_PLAUSIBLE_GAUSS[0] <= n * scale <= MAG_PLAUSIBLE_GAUSS[1]:
                self._hr_mag_scale = scale  # locked: one unit per source for the whole run
                return scale
        return known  # implausible at any unit: the norm check counts it

    def _baro(self, mtype: str, msg: Any, t_s: float) -> BaroSample | None:
        temp_c: float | None
        tracker = self._held["baro"]
        held = False
        if mtype == "HIGHRES_IMU":
            pressure_pa = msg.abs_pressure * 100.0
            temp_c = float(msg.temperature) if msg.fields_updated & HR_TEMPERATURE else None
            fresh = bool(msg.fields_updated & HR_ABS_PRESSURE)
        else:
            st = self._streams["baro"]
            raw = (msg.press_abs, msg.temperature)
            if st.last_raw is None:
                tracker.reset()
            fresh, held = tracker.update(raw, t_s)
            st.last_raw = raw
            pressure_pa = msg.press_abs * 100.0
            temp_c = msg.temperature * 0.01
        if not fresh:
            self.counters["baro_stale"] += 1
            return None
        if not math.isfinite(pressure_pa) or (temp_c is not None and not math.isfinite(temp_c)):
            self.counters["baro_nonfinite"] += 1
            return None
        if held:
            self.counters["baro_held"] += 1
        return BaroSample(t_s, pressure_pa, temp_c, _label(mtype, msg), held, tracker.rate_hz)


def gnss_fix_from_gps_raw_int(msg: Any) -> GnssFix:
    """GPS_RAW_INT in SI: degE7, mm, cm/s and cdeg on the wire; UINT16_MAX / 0 mean "not sent"."""
    speed = msg.vel * 0.01 if msg.vel != 65535 else math.nan
    cog = math.radians(msg.cog * 0.01) if msg.cog != 65535 else 0.0
    sats = msg.satellites_visible if msg.satellites_visible != 255 else None

    def accuracy(value: int, scale: float) -> float | None:
        return value * scale if value > 0 else None  # 0 on the wire: the receiver did not say

    return GnssFix(
        fix_type=int(msg.fix_type),
        latitude_deg=msg.lat * 1e-7,
        longitude_deg=msg.lon * 1e-7,
        altitude_m=msg.alt * 1e-3,
        velocity_ned_m_s=(speed * math.cos(cog), speed * math.sin(cog), None),
        satellites=sats,
        horizontal_accuracy_m=accuracy(getattr(msg, "h_acc", 0), 1e-3),
        vertical_accuracy_m=accuracy(getattr(msg, "v_acc", 0), 1e-3),
        speed_accuracy_m_s=accuracy(getattr(msg, "vel_acc", 0), 1e-3),
    )


def site_sample(msg: Any, t_s: float) -> SiteSample | None:
    """What a message says for the site (mav_ahrs.survey.SiteLearner), stamped ``t_s``:
    GLOBAL_POSITION_INT with a position (not 0, 0) and GPS_RAW_INT with a 3-D fix -> Position (degE7
    and mm on the wire), SYSTEM_TIME with a UNIX time -> SystemTime; anything else None."""
    mtype = msg.get_type()
    if mtype == "GLOBAL_POSITION_INT" or (mtype == "GPS_RAW_INT" and msg.fix_type >= 3):
        if msg.lat == 0 and msg.lon == 0:
            return None
        return Position(t_s, mtype, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, True)
    if mtype == "SYSTEM_TIME" and msg.time_unix_usec > 0:
        return SystemTime(t_s, msg.time_unix_usec * 1e-6)
    return None


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))


def _label(mtype: str, msg: Any) -> str:
    return f"{mtype}[{msg.id}]" if mtype in _INSTANCED else mtype


__all__ = [
    "BARO_MESSAGES",
    "COUNTER_NAMES",
    "IMU_MESSAGES",
    "Ingest",
    "IngestConfig",
    "orientation_names",
    "sensor_rotation_matrix",
    "site_sample",
]
