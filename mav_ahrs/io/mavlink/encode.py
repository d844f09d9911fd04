"""Our outputs as MAVLink 2 bytes, from one component of the vehicle's system.

Nothing non-finite goes on the wire, and no field value makes an encoder raise anything but the one
documented refusal:

* A required float that is NaN, inf or beyond float32 range refuses the whole message: it raises
  :class:`NonFiniteOutput` naming the field (the caller counts and skips that message) and the
  encoder counts it in ``refused[message name]``. Where the spec defines an "unknown" value, that
  value is sent instead; MAG_CAL_PROGRESS ``direction`` (a display hint) is sent as 0.
* Integer fields are clamped to their wire range: NaN -> the low end, +-inf -> the ends.
  ``time_usec`` is clamped to 0..2^64-1 (a stamp of 2^64-1 us as a float rounds up to 2^64);
  ``time_boot_ms`` wraps like a uint32 (as on autopilots), a negative or NaN time is sent as 0.
  A STATUSTEXT severity outside 0..7 is clamped; a character UTF-8 cannot encode is sent as '?'.

Spec decisions (common.xml):

* ALTITUDE: monotonic = the baro-inertial height (ISA pressure altitude, never re-datumed); amsl =
  the same on the GNSS's MSL datum once a fix has come (mav_ahrs.core.amsl_datum); local and
  relative = height over the power-on height, up positive (we have no home). ``altitude_terrain``:
  the spec says values below -1000 mean unknown, so we send -1001. ``bottom_clearance``: negative
  means no measurement, so we send -1.
* ESTIMATOR_STATUS: the spec's ratio is "magnitude of the innovation divided by the innovation check
  threshold", i.e. |innov| / (gate * sqrt(S)). Our test ratio is innov^2 / (gate^2 * S), so we send
  its square root; 1.0 is the rejection limit in both. The flags say which aids are in use: with
  GNSS, VELOCITY_HORIZ, POS_HORIZ_REL and POS_HORIZ_ABS, vel_ratio and pos_horiz_ratio are the GNSS
  aid's, and GPS_GLITCH is set while its gate rejects fixes; without it, CONST_POS_MODE, and the
  ratios are the zero-velocity / position-hold pseudo-measurement's. tas_ratio is the airspeed aid's.
  ``pos_horiz_accuracy`` = 0: not reported (the output carries no horizontal-position sigma).
  ``pos_vert_accuracy`` = 0 while aligning (no sigma yet; no vertical flag is set either).
* SYS_STATUS: battery fields carry their "not sent" values (UINT16_MAX, -1, -1).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.core.health import HealthFlags

MAV_COMP_ID_IMU = 200
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

MAV_STATE_BOOT = 1
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

SENSOR_3D_GYRO = 0x01
SENSOR_3D_ACCEL = 0x02
SENSOR_3D_MAG = 0x04
SENSOR_ABSOLUTE_PRESSURE = 0x08
SENSOR_AHRS = 0x200000
SENSORS_OURS = SENSOR_3D_GYRO | SENSOR_3D_ACCEL | SENSOR_3D_MAG | SENSOR_ABSOLUTE_PRESSURE | SENSOR_AHRS
SENSORS_ALL = 0xFFFFFFFF  # every MAV_SYS_STATUS_SENSOR bit (the enum defines all 32)

ESTIMATOR_ATTITUDE = 1
ESTIMATOR_VELOCITY_HORIZ = 2
ESTIMATOR_VELOCITY_VERT = 4
ESTIMATOR_POS_HORIZ_REL = 8
ESTIMATOR_POS_HORIZ_ABS = 16
ESTIMATOR_POS_VERT_ABS = 32
ESTIMATOR_CONST_POS_MODE = 128
ESTIMATOR_GPS_GLITCH = 1024
ESTIMATOR_ACCEL_ERROR = 2048

ALTITUDE_TERRAIN_UNKNOWN_M = -1001.0  # spec: "values smaller than -1000 should be interpreted as unknown"
BOTTOM_CLEARANCE_UNKNOWN_M = -1.0  # spec: "a negative value indicates no measurement available"
STATUSTEXT_MAX_BYTES = 50
_FLT_MAX = 3.4028234663852886e38


class NonFiniteOutput(ValueError):
    """A value that must go on the wire is NaN, inf or beyond float32 range; ``field`` names it."""

    def __init__(self, field: str, value: float) -> None:
        super().__init__(f"{field}: {value!r} is not a finite float32")
        self.field = field
        self.value = value


def _f(field: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):  # e.g. an int beyond float range
        raise NonFiniteOutput(field, math.nan) from None
    if not (math.isfinite(v) and abs(v) <= _FLT_MAX):
        raise NonFiniteOutput(field, v)
    return v


_UINT64_MAX = (1 << 64) - 1


def _display(value: float) -> float:
    """A display-only float (MAG_CAL_PROGRESS direction): non-finite or beyond float32 -> 0."""
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        return 0.0
    return v if math.isfinite(v) and abs(v) <= _FLT_MAX else 0.0


def _clamp(value: float, lo: int, hi: int) -> int:
    """An integer field's wire value; never raises (NaN -> lo, +-inf -> the ends)."""
    if isinstance(value, float):
        if math.isnan(value):
            return lo
        if math.isinf(value):
            return hi if value > 0 else lo
    try:
        v = int(value)
    except (TypeError, ValueError, OverflowError):
        return lo
    return max(lo, min(hi, v))


def _time_usec(value: float) -> int:
    return _clamp(value, 0, _UINT64_MAX)


def _time_boot_ms(value: float) -> int:
    if isinstance(value, float) and not math.isfinite(value):
        return 0 if math.isnan(value) or value < 0 else 0xFFFFFFFF
    v = int(value)
    return v & 0xFFFFFFFF if v > 0 else 0  # uint32 wraps after 49.7 days, as on autopilots


def wire_times(t_s: float) -> tuple[int, int]:
    """(time_boot_ms, time_usec) for a sample time in seconds; never raises (NaN/negative -> 0)."""
    if not t_s > 0.0:  # NaN too
        return 0, 0
    if math.isinf(t_s):
        return 0xFFFFFFFF, _UINT64_MAX
    return _time_boot_ms(int(t_s * 1000.0)), _time_usec(int(t_s * 1e6))


def health_bits(flags: HealthFlags) -> tuple[int, int, int]:
    """SYS_STATUS (present, enabled, health) sensor bitmaps for our health flags.

    All our inputs and the AHRS are present and enabled; a missing sensor shows as unhealthy.
    Gyro and accel are unhealthy while clipping, the mag while disturbed or absent, the baro while
    absent, the AHRS unless roll and pitch are valid. The health bit of a sensor we do not have is set:
    the field says "0: error, 1: healthy", and what is not there has no error (a ground station that
    reads one bit without its present bit, as MAVProxy's fence module does with GEOFENCE, would
    otherwise announce a fence breach).
    """
    health = SENSORS_ALL
    if flags & HealthFlags.IMU_CLIPPING:
        health &= ~(SENSOR_3D_GYRO | SENSOR_3D_ACCEL)
    if flags & (HealthFlags.MAG_DISTURBED | HealthFlags.NO_MAG):
        health &= ~SENSOR_3D_MAG
    if flags & HealthFlags.NO_BARO:
        health &= ~SENSOR_ABSOLUTE_PRESSURE
    if not flags & HealthFlags.ATTITUDE_VALID or flags & HealthFlags.ALIGNING:
        health &= ~SENSOR_AHRS
    return SENSORS_OURS, SENSORS_OURS, health


def SYSTEM_STATUS_FOR(flags: HealthFlags) -> int:  # named as the table lookup it reads as
    """HEARTBEAT system_status: BOOT while aligning, ACTIVE while attitude is valid, else CRITICAL."""
    if flags & HealthFlags.ALIGNING:
        return MAV_STATE_BOOT
    if flags & HealthFlags.ATTITUDE_VALID:
        return MAV_STATE_ACTIVE
    return MAV_STATE_CRITICAL


def estimator_flags(flags: HealthFlags) -> int:
    """ESTIMATOR_STATUS_FLAGS for our health flags.

    ACCEL_ERROR ("bad accelerometer data") is raised while gravity is rejected (ACCEL_DYNAMIC) or
    the IMU clips. With GNSS in use (GNSS_AIDING) the horizontal velocity and position are aided;
    without it, after alignment, CONST_POS_MODE: the drag and airspeed aids give air velocity, not a
    position. GPS_GLITCH needs the aid records (:meth:`OutputEncoder.estimator_status`).
    """
    bits = 0
    # "The attitude estimate is good": the quaternion on the wire has a yaw too, so both.
    if flags & HealthFlags.ATTITUDE_VALID and flags & HealthFlags.HEADING_VALID:
        bits |= ESTIMATOR_ATTITUDE
    if flags & HealthFlags.ALTITUDE_VALID:
        bits |= ESTIMATOR_VELOCITY_VERT | ESTIMATOR_POS_VERT_ABS
    if flags & HealthFlags.GNSS_AIDING:
        bits |= ESTIMATOR_VELOCITY_HORIZ | ESTIMATOR_POS_HORIZ_REL | ESTIMATOR_POS_HORIZ_ABS
    elif not flags & HealthFlags.ALIGNING:
        bits |= ESTIMATOR_CONST_POS_MODE
    if flags & (HealthFlags.ACCEL_DYNAMIC | HealthFlags.IMU_CLIPPING):
        bits |= ESTIMATOR_ACCEL_ERROR
    return bits


def _ratio(out: EstimatorOutput, aid: str, field: str) -> float:
    status = out.aid_status.get(aid)
    if status is None:
        return 0.0  # output() taken without aid status
    return _f(field, math.sqrt(max(status.test_ratio, 0.0)))


class OutputEncoder:
    """Packs our messages with its own MAVLink instance (its own sequence numbers)."""

    def __init__(self, system_id: int, component_id: int = MAV_COMP_ID_IMU) -> None:
        for name, v in (("system_id", system_id), ("component_id", component_id)):
            if not 1 <= v <= 255:
                raise ValueError(f"{name}: {v} is outside 1..255")
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.refused: dict[str, int] = {}
        """Messages refused (NonFiniteOutput), by name; ``system_id`` counts ignored bad ids."""

    @property
    def system_id(self) -> int:
        return int(self.mav.srcSystem)

    @system_id.setter
    def system_id(self, value: int) -> None:
        # The autopilot's id may only be known after we start (system_id = None in the config).
        # A heartbeat from system 0 (or worse) must not end a replay: keep the id, count it.
        if not (isinstance(value, int) and 1 <= value <= 255):
            self.refused["system_id"] = self.refused.get("system_id", 0) + 1
            return
        self.mav.srcSystem = value

    @property
    def component_id(self) -> int:
        return int(self.mav.srcComponent)

    def _guard(self, name: str, build: Callable[[], object]) -> bytes:
        """Pack ``build()``; a NonFiniteOutput is counted under ``name`` and passed on (the refusal)."""
        try:
            msg = build()
        except NonFiniteOutput:
            self.refused[name] = self.refused.get(name, 0) + 1
            raise
        return self.pack(msg)

    def pack(self, msg: object) -> bytes:
        """Any pymavlink message (e.g. a stream request) as our bytes, with our next sequence number."""
        data = bytes(msg.pack(self.mav))  # type: ignore[attr-defined]
        self.mav.seq = (self.mav.seq + 1) % 256  # pack() does not advance it (only MAVLink.send does)
        return data

    def heartbeat(self, system_status: int, custom_mode: int = 0) -> bytes:
        base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED if custom_mode else 0
        return self._guard(
            "HEARTBEAT",
            lambda: self.mav.heartbeat_encode(
                MAV_TYPE_ONBOARD_CONTROLLER,
                MAV_AUTOPILOT_INVALID,
                base_mode,
                _clamp(custom_mode, 0, 0xFFFFFFFF),
                _clamp(system_status, 0, 255),
            ),
        )

    def attitude_quaternion(self, out: EstimatorOutput, time_boot_ms: int) -> bytes:
        w, x, y, z = out.quaternion_wxyz
        p, q, r = out.angular_rate_rad_s
        return self._guard(
            "ATTITUDE_QUATERNION",
            lambda: self.mav.attitude_quaternion_encode(
                _time_boot_ms(time_boot_ms),
                _f("q1", w),
                _f("q2", x),
                _f("q3", y),
                _f("q4", z),
                _f("rollspeed", p),
                _f("pitchspeed", q),
                _f("yawspeed", r),
                [0.0, 0.0, 0.0, 0.0],  # repr_offset_q not supported
            ),
        )

    def attitude(self, out: EstimatorOutput, time_boot_ms: int) -> bytes:
        roll, pitch, yaw = out.euler_rad
        p, q, r = out.angular_rate_rad_s
        return self._guard(
            "ATTITUDE",
            lambda: self.mav.attitude_encode(
                _time_boot_ms(time_boot_ms),
                _f("roll", roll),
                _f("pitch", pitch),
                _f("yaw", yaw),
                _f("rollspeed", p),
                _f("pitchspeed", q),
                _f("yawspeed", r),
            ),
        )

    def ahrs2(self, out: EstimatorOutput, lat_deg: float | None, lon_deg: float | None) -> bytes:
        """AHRS2 (ardupilotmega): roll, pitch, yaw (rad), altitude AMSL (m), and as its position the
        site (lat/lng degE7; 0 while unknown: we estimate no position). Refused while not finite."""
        roll, pitch, yaw = out.euler_rad

        def deg_e7(v: float | None) -> int:
            return _clamp(round(v * 1e7), -(2**31), 2**31 - 1) if v is not None and math.isfinite(v) else 0

        return self._guard(
            "AHRS2",
            lambda: self.mav.ahrs2_encode(
                _f("roll", roll),
                _f("pitch", pitch),
                _f("yaw", yaw),
                _f("altitude", out.altitude_amsl_m),
                deg_e7(lat_deg),
                deg_e7(lon_deg),
            ),
        )

    def altitude(self, out: EstimatorOutput, time_usec: int) -> bytes:
        def build() -> object:
            amsl = _f("altitude_amsl", out.altitude_amsl_m)
            relative = _f("altitude_relative", out.altitude_relative_m)
            return self.mav.altitude_encode(
                _time_usec(time_usec),
                _f("altitude_monotonic", out.pressure_altitude_m),  # baro-inertial, never re-datumed
                amsl,  # MSL once a GNSS altitude has set the datum (HealthFlags.AMSL_FROM_GNSS)
                relative,  # local: our origin is the power-on height
                relative,  # relative: no home, so the power-on height again
                ALTITUDE_TERRAIN_UNKNOWN_M,
                BOTTOM_CLEARANCE_UNKNOWN_M,
            )

        return self._guard("ALTITUDE", build)

    def sys_status(
        self,
        out: EstimatorOutput,
        load_permille: int,
        drop_rate_comm: int,
        errors_comm: int,
        health_clear: int = 0,
    ) -> bytes:
        """``health_clear``: further health bits to clear (the built-in test's active faults)."""
        present, enabled, health = health_bits(out.flags)
        health &= ~_clamp(health_clear, 0, 0xFFFFFFFF)
        return self._guard(
            "SYS_STATUS",
            lambda: self.mav.sys_status_encode(
                present,
                enabled,
                health,
                _clamp(load_permille, 0, 1000),
                0xFFFF,  # voltage_battery: not sent
                -1,  # current_battery: not sent
                -1,  # battery_remaining: not sent
                _clamp(drop_rate_comm, 0, 10000),  # c%
                _clamp(errors_comm, 0, 0xFFFF),
                0,
                0,
                0,
                0,
            ),
        )

    def estimator_status(
        self,
        out: EstimatorOutput,
        time_usec: int,
        flags_set: int = 0,
        flags_clear: int = 0,
        mag_ratio_min: float = 0.0,
    ) -> bytes:
        """``flags_set`` / ``flags_clear`` / ``mag_ratio_min``: the built-in test's active faults."""

        def build() -> object:
            gnss = bool(out.flags & HealthFlags.GNSS_AIDING)
            # One gate for velocity and position in each: GNSS's, or the pseudo-measurement's without it.
            horizontal = _ratio(out, "gnss" if gnss else "horizontal_constraint", "vel_ratio")
            aligning = bool(out.flags & HealthFlags.ALIGNING)
            mag = max(_ratio(out, "mag_heading", "mag_ratio"), _f("mag_ratio", mag_ratio_min))
            bits = estimator_flags(out.flags)
            fix, air = out.aid_status.get("gnss"), out.aid_status.get("airspeed")
            if gnss and fix is not None and fix.rejected and fix.reject_reason == "innovation gate":
                bits |= ESTIMATOR_GPS_GLITCH
            return self.mav.estimator_status_encode(
                _time_usec(time_usec),
                (bits | _clamp(flags_set, 0, 0xFFFF)) & ~_clamp(flags_clear, 0, 0xFFFF),
                horizontal,  # vel_ratio
                horizontal,  # pos_horiz_ratio
                _ratio(out, "baro_height", "pos_vert_ratio"),
                mag,
                0.0,  # hagl_ratio: no range finder
                _ratio(out, "airspeed", "tas_ratio") if air is not None and air.active else 0.0,
                0.0,  # pos_horiz_accuracy: not estimated
                0.0 if aligning else _f("pos_vert_accuracy", out.sigma_altitude_m),
            )

        return self._guard("ESTIMATOR_STATUS", build)

    def statustext(self, severity: int, text: str) -> bytes:
        """Severity is clamped to MAV_SEVERITY 0..7; the text cut to 50 bytes of UTF-8."""
        raw = str(text).encode("utf-8", "replace")[:STATUSTEXT_MAX_BYTES]  # a lone surrogate: '?'
        severity = _clamp(severity, 0, 7)
        raw = raw.decode("utf-8", "ignore").encode("utf-8")  # never cut a character in half
        return self.pack(self.mav.statustext_encode(severity, raw))

    def param_value(self, name: str, value: float, count: int, index: int) -> bytes:
        """PARAM_VALUE of one parameter (every one of ours is a REAL32), ``index`` of ``count``."""
        return self.pack(
            self.mav.param_value_encode(name.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32, count, index)
        )

    def command_ack(self, command: int, result: int, target_system: int, target_component: int) -> bytes:
        return self._guard(
            "COMMAND_ACK",
            lambda: self.mav.command_ack_encode(
                _clamp(command, 0, 0xFFFF),
                _clamp(result, 0, 255),
                0,
                0,
                _clamp(target_system, 0, 255),
                _clamp(target_component, 0, 255),
            ),
        )

    def mag_cal_progress(
        self,
        compass_id: int,
        cal_mask: int,
        status: int,
        attempt: int,
        completion_pct: int,
        completion_mask: bytes,
        direction: tuple[float, float, float],
    ) -> bytes:
        """MAG_CAL_PROGRESS; ``completion_mask`` is its 10 bytes (80 sphere-section bits)."""
        mask = (bytes(b & 0xFF for b in completion_mask) + bytes(10))[:10]
        return self._guard(
            "MAG_CAL_PROGRESS",
            lambda: self.mav.mag_cal_progress_encode(
                _clamp(compass_id, 0, 255),
                _clamp(cal_mask, 0, 255),
                _clamp(status, 0, 255),
                _clamp(attempt, 0, 255),
                _clamp(completion_pct, 0, 100),
                list(mask),
                *(_display(v) for v in direction[:3]),
            ),
        )

    def mag_cal_report(
        self, compass_id: int, cal_mask: int, status: int, autosaved: bool, fields: dict[str, float]
    ) -> bytes:
        """MAG_CAL_REPORT. ``fields``: fitness (mGauss RMS), ofs_x.. (mGauss), diag_x.., offdiag_x..,
        scale_factor. No orientation check: confidence 0, orientations ROTATION_NONE (0)."""
        names = (
            "fitness", "ofs_x", "ofs_y", "ofs_z", "diag_x", "diag_y", "diag_z",
            "offdiag_x", "offdiag_y", "offdiag_z",
        )  # fmt: skip

        def build() -> object:
            values = [_f(n, fields[n]) for n in names]
            return self.mav.mag_cal_report_encode(
                _clamp(compass_id, 0, 255),
                _clamp(cal_mask, 0, 255),
                _clamp(status, 0, 255),
                1 if autosaved else 0,
                *values,
                0.0,
                0,
                0,
                _f("scale_factor", fields["scale_factor"]),
            )

        return self._guard("MAG_CAL_REPORT", build)


__all__ = [
    "MAV_COMP_ID_IMU",
    "SYSTEM_STATUS_FOR",
    "NonFiniteOutput",
    "OutputEncoder",
    "estimator_flags",
    "health_bits",
    "wire_times",
]
