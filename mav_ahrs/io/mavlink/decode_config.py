"""What the decoder reads, and how: :class:`IngestConfig` (message per stream, wire scales, mounting,
source), validated on creation. Pure: importing it does not start the decoder."""

from __future__ import annotations

import math
from dataclasses import dataclass

from mav_ahrs.io.mavlink.decode_rotation import sensor_rotation_matrix

IMU_MESSAGES = ("RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU")
BARO_MESSAGES = ("SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3", "HIGHRES_IMU")
INSTANCED_MESSAGES = ("RAW_IMU", "HIGHRES_IMU")  # carry an ``id`` field; SCALED_IMUn are numbered by type

G_PER_MG_M_S2 = 9.80665e-3  # m/s^2 per mg (ArduPilot's GRAVITY_MSS / 1000)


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


__all__ = ["BARO_MESSAGES", "G_PER_MG_M_S2", "IMU_MESSAGES", "INSTANCED_MESSAGES", "IngestConfig"]
