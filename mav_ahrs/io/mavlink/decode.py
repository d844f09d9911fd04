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

In parts: ``decode_config`` (:class:`IngestConfig`), ``decode_rotation`` (the mounting matrix),
``decode_clock`` (the per-stream time checks); this module decodes and keeps the source lock. Pure: no
I/O, no clock.
"""

from __future__ import annotations

import math
from typing import Any

from mav_ahrs.io.held import HeldTracker
from mav_ahrs.io.mavlink.decode_clock import ClockCheck, StreamState
from mav_ahrs.io.mavlink.decode_config import (
    BARO_MESSAGES,
    G_PER_MG_M_S2,
    IMU_MESSAGES,
    INSTANCED_MESSAGES,
    IngestConfig,
)
from mav_ahrs.io.mavlink.decode_gnss import gnss_fix_from_gps_input, gnss_fix_from_gps_raw_int
from mav_ahrs.io.mavlink.decode_rotation import Matrix3, orientation_names, rotate, sensor_rotation_matrix
from mav_ahrs.io.samples import (
    AirspeedSample,
    BaroSample,
    GnssSample,
    ImuSample,
    MagSample,
    Position,
    Sample,
    SiteSample,
    SystemTime,
)

# HIGHRES_IMU mag: gauss per wire unit by MAV_AUTOPILOT (the spec says gauss; ArduPilot 4.7-dev, 3, sends
# 1e6x that). Only a tie-break: the magnitude decides (a real field is 0.05..3 gauss anywhere on earth).
HIGHRES_MAG_UNIT_GAUSS = {3: 1e-6}
MAG_PLAUSIBLE_GAUSS = (0.05, 3.0)
_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6

# The GNSS message in use may hand over to the other (GPS_RAW_INT <-> GPS_INPUT) after this long
# without a 3-D fix: beyond the GNSS aid's own 2 s timeout (gnss_timeout_s), so one late fix is not a
# switch, and well inside a flight without GNSS.
GNSS_SOURCE_TIMEOUT_US = 3_000_000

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
    "gnss_other_source",  # GPS_INPUT beside GPS_RAW_INT (or the reverse): the first one seen is used
    "gnss_source_switches",  # the used one had no 3-D fix for GNSS_SOURCE_TIMEOUT_US; the other took over
    "airspeed",  # VFR_HUD airspeeds emitted
    "airspeed_unstamped",  # a VFR_HUD before any IMU time to stamp it with
    "airspeed_unavailable",  # a VFR_HUD airspeed of NaN (PX4: no airspeed sensor)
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
        self.gnss_source: str | None = None  # GPS_RAW_INT or GPS_INPUT: the first that came with a fix
        self._gnss_fix_us: int | None = None  # IMU time of the source's last 3-D fix
        self.require_signed = False  # set by the service when a key is configured and cfg asks for it
        self._streams = {s: StreamState() for s in STREAMS}
        # message type -> [(stream, instance or None)], in emit order imu, mag, baro
        self._roles: dict[str, list[tuple[str, int | None]]] = {}
        wanted = (
            ("imu", cfg.imu_message, cfg.imu_instance),
            ("mag", cfg.effective_mag_message, cfg.effective_mag_instance),
            ("baro", cfg.baro_message, cfg.imu_instance),
        )
        for stream, mtype, inst in wanted:
            self._roles.setdefault(mtype, []).append((stream, inst if mtype in INSTANCED_MESSAGES else None))
        lo, hi = cfg.mag_expected_gauss / 4.0, cfg.mag_expected_gauss * 4.0
        self._mag_norm_sq_range = (lo * lo, hi * hi)
        self._held = {"mag": HeldTracker(), "baro": HeldTracker()}
        self._hr_mag_scale: float | None = cfg.highres_mag_unit_gauss
        self.autopilot: int | None = None  # MAV_AUTOPILOT of the first real autopilot heartbeat
        self._reboot_us = round(cfg.reboot_threshold_s * 1e6)
        self._clocks = ClockCheck(cfg, self.counters)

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
        if roles is None and mtype not in ("SYSTEM_TIME", "GPS_RAW_INT", "GPS_INPUT", "VFR_HUD"):
            self.counters["ignored_type"] += 1
            return []
        if self.require_signed and not signed:
            self.counters["unsigned_refused"] += 1  # before the lock: unsigned data cannot claim it
            return []
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "GPS_INPUT":  # a companion's receiver: the source's system, any component
            if self._locked_system is None:
                self.counters["gnss_unstamped"] += 1  # never a lock of its own: no source, no IMU time
                return []
            if sysid != self._locked_system:
                self.counters["wrong_source"] += 1
                return []
            return self._gnss(msg)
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
            if mtype == "VFR_HUD":
                return self._airspeed(msg)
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
        self._streams = {s: StreamState() for s in STREAMS}  # its clock starts fresh
        self._boot_ms = None
        self._source_heard(now)

    def _gnss(self, msg: Any) -> list[Sample]:
        """GPS_RAW_INT / GPS_INPUT -> GnssSample, from the first of the two to bring a fix (the
        autopilot's GPS_RAW_INT of a GPS_INPUT receiver is the same fix again); the other takes over
        when the one in use has brought no 3-D fix for GNSS_SOURCE_TIMEOUT_US of IMU time.
        GPS_RAW_INT's time_usec may be UNIX time (the spec allows either): a stamp that is not on the
        IMU's boot clock (more than 10 s from it) takes the newest IMU time. GPS_INPUT's is the
        companion's own clock, so it always takes the newest IMU time (the GNSS aid learns the lag)."""
        mtype = msg.get_type()
        imu_us = self._streams["imu"].last_t_us
        if self.gnss_source is not None and mtype != self.gnss_source:
            fix_us = self._gnss_fix_us
            lost = imu_us is not None and (fix_us is None or abs(imu_us - fix_us) > GNSS_SOURCE_TIMEOUT_US)
            if not (lost and int(msg.fix_type) >= 3):
                self.counters["gnss_other_source"] += 1
                return []
            # The source in use has had no 3-D fix for a while and this one has: it takes over.
            self.counters["gnss_source_switches"] += 1
            self.gnss_source = mtype
        if imu_us is None:
            self.counters["gnss_unstamped"] += 1
            return []
        raw = mtype == "GPS_RAW_INT"
        fix = gnss_fix_from_gps_raw_int(msg) if raw else gnss_fix_from_gps_input(msg)
        if fix.fix_type >= 3:
            if self.gnss_source is None:
                self.gnss_source = mtype
            self._gnss_fix_us = imu_us
        t_us = int(msg.time_usec) if raw else imu_us
        if abs(t_us - imu_us) > 10_000_000:
            t_us = imu_us
        self.counters["gnss"] += 1
        return [GnssSample(t_us * 1e-6, fix, mtype)]

    def _airspeed(self, msg: Any) -> list[Sample]:
        """VFR_HUD -> AirspeedSample at the newest IMU time; the estimator checks the value."""
        imu_us = self._streams["imu"].last_t_us
        if imu_us is None:
            self.counters["airspeed_unstamped"] += 1
            return []
        eas = float(msg.airspeed)
        if not math.isfinite(eas):  # PX4's "no airspeed sensor is the source": not a fault
            self.counters["airspeed_unavailable"] += 1
            return []
        self.counters["airspeed"] += 1
        return [AirspeedSample(imu_us * 1e-6, eas, "VFR_HUD")]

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

    def _decode(self, stream: str, mtype: str, msg: Any, now: float | None = None) -> Sample | None:
        highres = mtype == "HIGHRES_IMU"
        t_us = int(msg.time_usec) if highres or mtype == "RAW_IMU" else int(msg.time_boot_ms) * 1000
        if not self._clocks.check(stream, self._streams[stream], t_us, now):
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
        return ImuSample(t_s, rotate(self._rot, gyro), rotate(self._rot, acc), temp_c, _label(mtype, msg))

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
        return MagSample(t_s, rotate(self._rot, m), _label(mtype, msg), held, tracker.rate_hz)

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


def site_sample(msg: Any, t_s: float) -> SiteSample | None:
    """What a message says for the site (mav_ahrs.pipeline.site.SiteLearner), stamped ``t_s``:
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
    return f"{mtype}[{msg.id}]" if mtype in INSTANCED_MESSAGES else mtype


__all__ = [
    "BARO_MESSAGES",
    "COUNTER_NAMES",
    "IMU_MESSAGES",
    "Ingest",
    "IngestConfig",
    "gnss_fix_from_gps_input",
    "gnss_fix_from_gps_raw_int",
    "orientation_names",
    "sensor_rotation_matrix",
    "site_sample",
]
