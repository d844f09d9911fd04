"""The estimator's data: its output (one solution) and its whole mutable state."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from mav_ahrs.core import earth as earth_model
from mav_ahrs.core.aid_sources import (
    airspeed,
    baro_height,
    drag,
    gnss,
    gravity,
    horizontal_constraint,
    mag_heading,
)
from mav_ahrs.core.aid_sources.vehicle import Vehicle
from mav_ahrs.core.alignment import Aligner, AlignmentResult
from mav_ahrs.core.amsl_datum import AmslDatum
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.kalman import AidStatus
from mav_ahrs.core.rotation import Quat, Vec3
from mav_ahrs.core.state import FilterState, NominalState

AID_NAMES = ("gravity", "mag_heading", "baro_height", "horizontal_constraint", "gnss", "drag", "airspeed")
COUNTER_NAMES = (
    "imu_accepted",
    "imu_rejected_nonfinite",
    "imu_rejected_range",
    "imu_rejected_time",
    "imu_time_jumps",
    "imu_time_resets",
    "imu_clipped",
    "mag_accepted",
    "mag_rejected_nonfinite",
    "mag_rejected_range",
    "mag_rejected_time",
    "mag_overwritten",
    "baro_accepted",
    "baro_rejected_nonfinite",
    "baro_rejected_range",
    "baro_rejected_time",
    "baro_overwritten",
    "gnss_accepted",
    "gnss_rejected_time",
    "gnss_overwritten",
    "amsl_datum_start",
    "amsl_datum_fused",
    "amsl_datum_rejected",
    "airspeed_accepted",
    "airspeed_ignored",
    "airspeed_rejected",
    "airspeed_starts",
    "drag_wind_added",
    "filter_steps",
    "accel_bias_frozen_steps",
    "covariance_resets",
    "mag_hard_iron_suspect",
    "mag_learner_fits",
    "mag_learner_accepted",
    "mag_learner_handoffs",
    "mag_learner_yaw_resets",
    "mag_learner_fused",
)


@dataclass(frozen=True, slots=True)
class EstimatorOutput:
    """One solution. Angles in rad, quaternion (w, x, y, z) body FRD -> NED."""

    time_s: float
    quaternion_wxyz: Quat
    euler_rad: Vec3  # roll, pitch, yaw (true north if declination known, else magnetic)
    angular_rate_rad_s: Vec3  # bias-corrected body rate of the last IMU sample
    altitude_amsl_m: float  # MSL: the baro-inertial height less the GNSS-learned datum (amsl_datum)
    pressure_altitude_m: float  # the baro-inertial height itself: ISA pressure altitude, never re-datumed
    altitude_relative_m: float  # relative to the power-on height
    climb_rate_m_s: float  # positive up
    velocity_ned_m_s: Vec3
    gyro_bias_rad_s: Vec3
    accel_bias_m_s2: Vec3
    mag_bias_gauss: Vec3
    sigma_roll_rad: float
    sigma_pitch_rad: float
    sigma_yaw_rad: float
    sigma_altitude_m: float
    sigma_climb_rate_m_s: float
    flags: HealthFlags
    aid_status: dict[str, AidStatus]

    @property
    def attitude_valid(self) -> bool:
        return bool(self.flags & HealthFlags.ATTITUDE_VALID)

    @property
    def heading_valid(self) -> bool:
        return bool(self.flags & HealthFlags.HEADING_VALID)

    @property
    def altitude_valid(self) -> bool:
        return bool(self.flags & HealthFlags.ALTITUDE_VALID)


# The frozen dataclass's __init__ sets each of its 20 fields through object.__setattr__ (9 us an
# output); the slots' own descriptors do the same in 2 us. Same object, same immutability after.
_OUTPUT_SLOT_SETTERS = tuple(getattr(EstimatorOutput, f.name).__set__ for f in fields(EstimatorOutput))


def make_output(*values: Any) -> EstimatorOutput:
    """EstimatorOutput from its field values, positionally in the order of its fields."""
    if len(values) != len(_OUTPUT_SLOT_SETTERS):
        raise TypeError(f"make_output: {len(values)} values for {len(_OUTPUT_SLOT_SETTERS)} fields")
    out = object.__new__(EstimatorOutput)
    for set_slot, value in zip(_OUTPUT_SLOT_SETTERS, values, strict=True):
        set_slot(out, value)
    return out


@dataclass
class EstimatorState:
    """Everything mutable. ``Estimator.get_state`` / ``set_state`` copy it whole."""

    nominal: NominalState = field(default_factory=NominalState)
    filt: FilterState = field(default_factory=FilterState)
    aligned: bool = False
    aligner: Aligner = field(default_factory=Aligner)
    alignment: AlignmentResult | None = None
    imu_time_s: float | None = None
    prev_dtheta: Vec3 = (0.0, 0.0, 0.0)
    prev_dvel: Vec3 = (0.0, 0.0, 0.0)
    last_rate_rad_s: Vec3 = (0.0, 0.0, 0.0)
    # Accumulated over the current filter interval.
    interval_s: float = 0.0
    interval_accel_sum: Vec3 = (0.0, 0.0, 0.0)
    interval_fned_sum: Vec3 = (0.0, 0.0, 0.0)
    interval_n: int = 0
    interval_yaw_rate_sum: float = 0.0
    interval_rate_sq_sum: float = 0.0
    interval_rate_z_sum: float = 0.0  # body z rate integrated over the interval (rad)
    rotation_rate_lowpass_rad_s: float = 0.0  # RMS body rate per interval, low-passed (ROTATION_RATE_TAU_S)
    pending_mag: tuple[float, Vec3] | None = None
    pending_baro: tuple[float, float] | None = None
    pending_gnss: tuple[float, gnss.GnssFix] | None = None
    pending_airspeed: tuple[float, float] | None = None  # time, equivalent airspeed (m/s)
    last_airspeed_s: float | None = None
    last_gnss_s: float | None = None
    gnss_position_reset: bool = False
    accel_ned_m_s2: Vec3 = (0.0, 0.0, 0.0)  # mean over the last filter interval, gravity removed
    # Horizontal acceleration that the aided (post-update) velocity shows, low-passed (m/s^2).
    motion_accel_m_s2: float = 0.0
    # The last filter step's velocity was air-relative (drag or airspeed aid, no GNSS).
    air_relative_velocity: bool = False
    last_aided_velocity: tuple[float, Vec3] | None = None
    last_mag_s: float | None = None
    sigma_cache: tuple[float, float, float] | None = None
    sigma_cache_step: int = -1
    last_baro_s: float | None = None
    earth: earth_model.LocalEarth | None = None
    origin_lat_rad: float = 0.0
    origin_lon_rad: float = 0.0
    power_on_height_m: float = 0.0
    ground_height_m: float | None = None  # while disarmed, the height; held from take-off (wind_shear)
    declination_rad: float = 0.0  # the WMM's (or the configured one): the prior
    declination_known: bool = False
    declination_correction_rad: float = 0.0  # learned in flight (the DECLINATION state's nominal)
    # A site learned after start (set_site): latitude, longitude (deg), altitude (m), decimal year.
    learned_site: tuple[float, float, float, float] | None = None
    gravity: gravity.GravityControl | None = None
    mag: mag_heading.MagHeadingControl | None = None
    baro: baro_height.BaroHeightControl | None = None
    gnss: gnss.GnssControl | None = None
    amsl: AmslDatum | None = None  # the pressure altitude's offset from GNSS MSL altitude
    vehicle: Vehicle | None = None  # shared by the drag and airspeed controls
    drag: drag.DragControl | None = None
    airspeed: airspeed.AirspeedControl | None = None
    horizontal: horizontal_constraint.HorizontalConstraintControl | None = None
    # The WMM's field strength (gauss) and inclination (rad) at the site, the learner's priors.
    wmm_field: tuple[float, float] | None = None
    status: dict[str, AidStatus] = field(default_factory=lambda: {n: AidStatus(n) for n in AID_NAMES})
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTER_NAMES, 0))
    last_bad_input_s: float = -math.inf
    last_time_jump_s: float = -math.inf
    last_clip_s: float = -math.inf
    covariance_reset_s: float = -math.inf
    disrupted_s: float = -math.inf  # last gap / reboot / near-full-scale IMU / covariance reset
    motor_change_s: float = -math.inf  # IMU time of the last arming change (the biases may shift)
    heading_sigma_ok_since_s: float | None = None
    tilt_confirm_s: float | None = None  # first tilt-aid fusion after the last disruption
    heading_confirm_s: float | None = None  # first agreeing compass fusion after it
    agreeing: dict[str, bool] = field(default_factory=dict)  # aid -> its last fusion agreed
    aligned_s: float = -math.inf
    aligned_with_mag_s: float = -math.inf
