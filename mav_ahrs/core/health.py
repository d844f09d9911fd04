"""Named health flags: one set, mapped to MAVLink / MQTT / fault log only at the edges."""

from __future__ import annotations

import enum


class HealthFlags(enum.IntFlag):
    """Solution health. Several can be set at once; NONE means not even aligned."""

    NONE = 0
    ALIGNING = enum.auto()
    """Power-on alignment in progress: nothing is valid yet."""
    ATTITUDE_VALID = enum.auto()
    """Roll and pitch are aligned and their 1-sigma is within attitude_valid_sigma_rad."""
    HEADING_VALID = enum.auto()
    """Heading 1-sigma is within heading_valid_sigma_rad."""
    ALTITUDE_VALID = enum.auto()
    """Altitude is baro-aided (a baro sample was fused within baro_timeout_s)."""
    HEADING_MAGNETIC = enum.auto()
    """No declination is known: heading is relative to magnetic north."""
    HEADING_GYRO_ONLY = enum.auto()
    """No magnetometer fused recently: heading is held by the gyro alone and will drift."""
    MAG_DISTURBED = enum.auto()
    """The magnetometer is being rejected (norm / inclination / gate)."""
    ACCEL_DYNAMIC = enum.auto()
    """Gravity observation rejected: the vehicle is accelerating; tilt runs on the gyro."""
    MAG_BIAS_LEARNING = enum.auto()
    """Hard-iron states are being updated (enough rotation to observe them)."""
    ALIGNED_IN_MOTION = enum.auto()
    """Alignment could not find a stationary window; the initial gyro bias is unknown."""
    SITE_UNKNOWN = enum.auto()
    """No latitude given: earth rate is not modelled and gravity is taken at 45 deg."""
    BAD_INPUT = enum.auto()
    """A sample was rejected within the last second (NaN, out of range, time going backwards)."""
    TIME_JUMP = enum.auto()
    """An IMU gap longer than imu_max_dt_s within the last second: it was not integrated."""
    IMU_CLIPPING = enum.auto()
    """An IMU sample at or beyond full scale within the last second."""
    NO_MAG = enum.auto()
    """No magnetometer data has been received (or none recently)."""
    NO_BARO = enum.auto()
    """No barometer data has been received (or none recently)."""
    COVARIANCE_RESET = enum.auto()
    """The covariance lost symmetry or positive definiteness and was rebuilt."""
    GNSS_AIDING = enum.auto()
    """GNSS velocity/position is in use (a fix was fused within gnss_timeout_s)."""
    AMSL_FROM_GNSS = enum.auto()
    """altitude_amsl is datumed on GNSS MSL altitude (mav_ahrs.core.amsl_datum); without it, it is
    the ISA pressure altitude, which the day's weather puts metres to tens of metres off."""


def flag_names(flags: HealthFlags | int) -> list[str]:
    """Names of the flags set in ``flags``, in definition order (NONE is never named)."""
    value = int(flags)
    return [f.name for f in HealthFlags if f.value and f.name and value & f.value]
