"""Our outputs as MAVLink 2 bytes, from one component of the vehicle's system.

Nothing non-finite goes on the wire: every float passes a guard, and a required value that is NaN,
inf or beyond float32 range raises :class:`NonFiniteOutput` naming the field (the caller counts
and skips that message). Where the spec defines an "unknown" value, that value is sent instead.

Spec decisions (common.xml):

* ALTITUDE: monotonic = AMSL (baro-based, never reset while running); local and relative = height
  over the power-on height, up positive (we have no home). ``altitude_terrain``: the spec says
  values below -1000 mean unknown, so we send -1001. ``bottom_clearance``: negative means no
  measurement, so we send -1.
* ESTIMATOR_STATUS: the spec's ratio is "magnitude of the innovation divided by the innovation check
  threshold", i.e. |innov| / (gate * sqrt(S)). Our test ratio is innov^2 / (gate^2 * S), so we send
  its square root; 1.0 is the rejection limit in both. ``pos_horiz_accuracy`` = 0: horizontal
  position is not estimated (constant-position mode, no POS_HORIZ flag). ``pos_vert_accuracy`` = 0
  while aligning (no sigma yet; no vertical flag is set either).
* SYS_STATUS: battery fields carry their "not sent" values (UINT16_MAX, -1, -1).
"""

from __future__ import annotations

import math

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

ESTIMATOR_ATTITUDE = 1
ESTIMATOR_VELOCITY_VERT = 4
ESTIMATOR_POS_VERT_ABS = 32
ESTIMATOR_CONST_POS_MODE = 128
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
    v = float(value)
    if not (math.isfinite(v) and abs(v) <= _FLT_MAX):
        raise NonFiniteOutput(field, v)
    return v


def _clamp(value: int, lo: int, hi: int) -> int:
    return max(lo, min(hi, int(value)))


def _time_usec(value: int) -> int:
    v = int(value)
    if not 0 <= v < 1 << 64:
        raise ValueError(f"time_usec: {v} is outside uint64")
    return v


def health_bits(flags: HealthFlags) -> tuple[int, int, int]:
    """SYS_STATUS (present, enabled, health) sensor bitmaps for our health flags.

    All our inputs and the AHRS are present and enabled; a missing sensor shows as unhealthy.
    Gyro and accel are unhealthy while clipping, the mag while disturbed or absent, the baro while
    absent, the AHRS unless roll and pitch are valid.
    """
    health = SENSORS_OURS
    if flags & HealthFlags.IMU_CLIPPING:
        health &= ~(SENSOR_3D_GYRO | SENSOR_3D_ACCEL)
    if flags & (HealthFlags.MAG_DISTURBED | HealthFlags.NO_MAG):
        health &= ~SENSOR_3D_MAG
    if flags & HealthFlags.NO_BARO:
        health &= ~SENSOR_ABSOLUTE_PRESSURE
    if not flags & HealthFlags.ATTITUDE_VALID or flags & HealthFlags.ALIGNING:
        health &= ~SENSOR_AHRS
    return SENSORS_OURS, SENSORS_OURS, health


def SYSTEM_STATUS_FOR(flags: HealthFlags) -> int:  # noqa: N802 (reads as a table lookup)
    """HEARTBEAT system_status: BOOT while aligning, ACTIVE while attitude is valid, else CRITICAL."""
    if flags & HealthFlags.ALIGNING:
        return MAV_STATE_BOOT
    if flags & HealthFlags.ATTITUDE_VALID:
        return MAV_STATE_ACTIVE
    return MAV_STATE_CRITICAL


def estimator_flags(flags: HealthFlags) -> int:
    """ESTIMATOR_STATUS_FLAGS for our health flags.

    ACCEL_ERROR ("bad accelerometer data") is raised while gravity is rejected (ACCEL_DYNAMIC) or
    the IMU clips; CONST_POS_MODE always after alignment, since we never have position aiding.
    """
    bits = 0
    if flags & HealthFlags.ATTITUDE_VALID:
        bits |= ESTIMATOR_ATTITUDE
    if flags & HealthFlags.ALTITUDE_VALID:
        bits |= ESTIMATOR_VELOCITY_VERT | ESTIMATOR_POS_VERT_ABS
    if not flags & HealthFlags.ALIGNING:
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

    @property
    def system_id(self) -> int:
        return int(self.mav.srcSystem)

    @system_id.setter
    def system_id(self, value: int) -> None:
        # The autopilot's id may only be known after we start (system_id = None in the config).
        if not 1 <= value <= 255:
            raise ValueError(f"system_id: {value} is outside 1..255")
        self.mav.srcSystem = value

    @property
    def component_id(self) -> int:
        return int(self.mav.srcComponent)

    def _pack(self, msg: object) -> bytes:
        data = bytes(msg.pack(self.mav))  # type: ignore[attr-defined]
        self.mav.seq = (self.mav.seq + 1) % 256  # pack() does not advance it (only MAVLink.send does)
        return data

    def heartbeat(self, system_status: int, custom_mode: int = 0) -> bytes:
        base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED if custom_mode else 0
        return self._pack(
            self.mav.heartbeat_encode(
                MAV_TYPE_ONBOARD_CONTROLLER,
                MAV_AUTOPILOT_INVALID,
                base_mode,
                _clamp(custom_mode, 0, 0xFFFFFFFF),
                _clamp(system_status, 0, 255),
            )
        )

    def attitude_quaternion(self, out: EstimatorOutput, time_boot_ms: int) -> bytes:
        w, x, y, z = out.quaternion_wxyz
        p, q, r = out.angular_rate_rad_s
        return self._pack(
            self.mav.attitude_quaternion_encode(
                int(time_boot_ms) & 0xFFFFFFFF,  # uint32 wraps after 49.7 days, as on autopilots
                _f("q1", w),
                _f("q2", x),
                _f("q3", y),
                _f("q4", z),
                _f("rollspeed", p),
                _f("pitchspeed", q),
                _f("yawspeed", r),
                [0.0, 0.0, 0.0, 0.0],  # repr_offset_q not supported
            )
        )

    def attitude(self, out: EstimatorOutput, time_boot_ms: int) -> bytes:
        roll, pitch, yaw = out.euler_rad
        p, q, r = out.angular_rate_rad_s
        return self._pack(
            self.mav.attitude_encode(
                int(time_boot_ms) & 0xFFFFFFFF,
                _f("roll", roll),
                _f("pitch", pitch),
                _f("yaw", yaw),
                _f("rollspeed", p),
                _f("pitchspeed", q),
                _f("yawspeed", r),
            )
        )

    def altitude(self, out: EstimatorOutput, time_usec: int) -> bytes:
        amsl = _f("altitude_amsl", out.altitude_amsl_m)
        relative = _f("altitude_relative", out.altitude_relative_m)
        return self._pack(
            self.mav.altitude_encode(
                _time_usec(time_usec),
                amsl,  # monotonic: the baro height, never reset while we run
                amsl,
                relative,  # local: our origin is the power-on height
                relative,  # relative: no home, so the power-on height again
                ALTITUDE_TERRAIN_UNKNOWN_M,
                BOTTOM_CLEARANCE_UNKNOWN_M,
            )
        )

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
        health &= ~health_clear
        return self._pack(
            self.mav.sys_status_encode(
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
            )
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
        horizontal = _ratio(out, "horizontal_constraint", "vel_ratio")
        aligning = bool(out.flags & HealthFlags.ALIGNING)
        return self._pack(
            self.mav.estimator_status_encode(
                _time_usec(time_usec),
                (estimator_flags(out.flags) | flags_set) & ~flags_clear,
                horizontal,  # vel_ratio: the zero-velocity / position-hold pseudo-measurement
                horizontal,  # pos_horiz_ratio: the same record (one gate for both)
                _ratio(out, "baro_height", "pos_vert_ratio"),
                max(_ratio(out, "mag_heading", "mag_ratio"), mag_ratio_min),
                0.0,  # hagl_ratio: no range finder
                0.0,  # tas_ratio: no airspeed
                0.0,  # pos_horiz_accuracy: not estimated
                0.0 if aligning else _f("pos_vert_accuracy", out.sigma_altitude_m),
            )
        )

    def statustext(self, severity: int, text: str) -> bytes:
        if not 0 <= severity <= 7:
            raise ValueError(f"severity: {severity} is not a MAV_SEVERITY (0..7)")
        raw = text.encode("utf-8")[:STATUSTEXT_MAX_BYTES]
        raw = raw.decode("utf-8", "ignore").encode("utf-8")  # never cut a character in half
        return self._pack(self.mav.statustext_encode(severity, raw))

    def command_ack(self, command: int, result: int, target_system: int, target_component: int) -> bytes:
        return self._pack(
            self.mav.command_ack_encode(
                _clamp(command, 0, 0xFFFF),
                _clamp(result, 0, 255),
                0,
                0,
                _clamp(target_system, 0, 255),
                _clamp(target_component, 0, 255),
            )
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
        mask = (bytes(completion_mask) + bytes(10))[:10]
        return self._pack(
            self.mav.mag_cal_progress_encode(
                _clamp(compass_id, 0, 255),
                _clamp(cal_mask, 0, 255),
                _clamp(status, 0, 255),
                _clamp(attempt, 0, 255),
                _clamp(completion_pct, 0, 100),
                list(mask),
                _f("direction_x", direction[0]),
                _f("direction_y", direction[1]),
                _f("direction_z", direction[2]),
            )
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
        values = [_f(n, fields[n]) for n in names]
        return self._pack(
            self.mav.mag_cal_report_encode(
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
        )


__all__ = [
    "MAV_COMP_ID_IMU",
    "NonFiniteOutput",
    "OutputEncoder",
    "SYSTEM_STATUS_FOR",
    "estimator_flags",
    "health_bits",
]
