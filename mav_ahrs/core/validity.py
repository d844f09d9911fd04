"""The health flags of a solution: recent events, missing sensors, and whether the attitude, the
heading and the altitude are valid (honest sigma small enough and confirmed by an aid)."""

from __future__ import annotations

import math

from mav_ahrs.core.estimator_state import EstimatorState
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.kalman import AidStatus
from mav_ahrs.core.params import EstimatorParams


class _F:
    """HealthFlags as plain ints, for the hot path (IntFlag arithmetic is slow)."""

    ALIGNING = int(HealthFlags.ALIGNING)
    ATTITUDE_VALID = int(HealthFlags.ATTITUDE_VALID)
    HEADING_VALID = int(HealthFlags.HEADING_VALID)
    ALTITUDE_VALID = int(HealthFlags.ALTITUDE_VALID)
    HEADING_MAGNETIC = int(HealthFlags.HEADING_MAGNETIC)
    HEADING_GYRO_ONLY = int(HealthFlags.HEADING_GYRO_ONLY)
    MAG_DISTURBED = int(HealthFlags.MAG_DISTURBED)
    ACCEL_DYNAMIC = int(HealthFlags.ACCEL_DYNAMIC)
    MAG_BIAS_LEARNING = int(HealthFlags.MAG_BIAS_LEARNING)
    ALIGNED_IN_MOTION = int(HealthFlags.ALIGNED_IN_MOTION)
    SITE_UNKNOWN = int(HealthFlags.SITE_UNKNOWN)
    BAD_INPUT = int(HealthFlags.BAD_INPUT)
    TIME_JUMP = int(HealthFlags.TIME_JUMP)
    IMU_CLIPPING = int(HealthFlags.IMU_CLIPPING)
    NO_MAG = int(HealthFlags.NO_MAG)
    NO_BARO = int(HealthFlags.NO_BARO)
    COVARIANCE_RESET = int(HealthFlags.COVARIANCE_RESET)
    GNSS_AIDING = int(HealthFlags.GNSS_AIDING)
    AMSL_FROM_GNSS = int(HealthFlags.AMSL_FROM_GNSS)


_NOT_A_DISTURBANCE = ("pitch too steep for heading", "disabled")
RECENT_EVENT_S = 1.0
_FLAG_OBJECTS: dict[int, HealthFlags] = {}  # HealthFlags(int) costs ~2 us: one object per value seen


def _as_flags(f: int) -> HealthFlags:
    flags = _FLAG_OBJECTS.get(f)
    if flags is None:
        flags = HealthFlags(f)
        if len(_FLAG_OBJECTS) < 4096:
            _FLAG_OBJECTS[f] = flags
    return flags


def flags(
    s: EstimatorState, p: EstimatorParams, sigmas: tuple[float, float, float], gnss_in_use: bool
) -> HealthFlags:
    """The flags now; ``sigmas``: roll, pitch, yaw 1-sigma. Updates the confirmation timers."""
    t = s.imu_time_s if s.imu_time_s is not None else 0.0
    f = _event_flags(s, p, t)  # plain int: IntFlag arithmetic is slow on the per-sample path
    if not s.aligned:
        return _as_flags(f | _F.ALIGNING)
    if s.alignment is not None and not s.alignment.stationary:
        f |= _F.ALIGNED_IN_MOTION
    f |= _attitude_flag(s, p, t, sigmas)
    f |= _heading_flags(s, p, t, sigmas[2])
    gravity_status = s.status["gravity"]
    if gravity_status.rejected and gravity_status.reject_reason != "disabled":
        f |= _F.ACCEL_DYNAMIC
    if gnss_in_use:
        f |= _F.GNSS_AIDING
    assert s.baro is not None
    if s.baro.within_timeout(t, s.status["baro_height"].time_last_fused_s):
        f |= _F.ALTITUDE_VALID
    if s.amsl is not None and s.amsl.offset_m is not None:
        f |= _F.AMSL_FROM_GNSS
    return _as_flags(f)


def _event_flags(s: EstimatorState, p: EstimatorParams, t: float) -> int:
    f = 0
    if not p.site_known:
        f |= _F.SITE_UNKNOWN
    if not s.declination_known:
        f |= _F.HEADING_MAGNETIC
    if t - s.last_bad_input_s < RECENT_EVENT_S:
        f |= _F.BAD_INPUT
    if t - s.last_time_jump_s < RECENT_EVENT_S:
        f |= _F.TIME_JUMP
    if t - s.last_clip_s < RECENT_EVENT_S:
        f |= _F.IMU_CLIPPING
    if t - s.covariance_reset_s < RECENT_EVENT_S:
        f |= _F.COVARIANCE_RESET
    if s.last_mag_s is None or t - s.last_mag_s > 2.0:
        f |= _F.NO_MAG
    assert s.baro is not None
    if not s.baro.within_timeout(t, s.last_baro_s):
        f |= _F.NO_BARO
    return f


def _attitude_flag(
    s: EstimatorState, p: EstimatorParams, t: float, sigmas: tuple[float, float, float]
) -> int:
    """Valid = honest sigma small enough AND an aid has confirmed the solution since the last
    disruption (gap, reboot, near-full-scale IMU, covariance reset): sigma alone can be small while
    the state is wrong."""
    sig_roll, sig_pitch, _ = sigmas
    since = s.disrupted_s
    tilt_aid_s = max(
        _or_neg_inf(s.status["gravity"].time_last_fused_s),
        _or_neg_inf(s.status["gnss"].time_last_fused_s),
        s.aligned_s,  # the alignment's levelling is a gravity measurement too
    )
    # After a disruption one fusion is not enough: a widened P lets a wrong tilt's first
    # innovations through, and a linearised update shrinks P faster than a large error. The
    # aid must have agreed (small innovations, no gate trips) for the confirmation time.
    s.tilt_confirm_s = _agreeing_since(
        s.tilt_confirm_s, tilt_aid_s, since, s.status["gravity"], s.agreeing.get("gravity", True)
    )
    confirmed = s.aligned_s > since or (
        s.tilt_confirm_s is not None and t - s.tilt_confirm_s >= p.attitude_valid_confirm_s
    )
    if max(sig_roll, sig_pitch) < p.attitude_valid_sigma_rad and tilt_aid_s > since and confirmed:
        return _F.ATTITUDE_VALID
    return 0


def _heading_flags(s: EstimatorState, p: EstimatorParams, t: float, sig_yaw: float) -> int:
    f = 0
    since = s.disrupted_s
    mag_status = s.status["mag_heading"]
    mag_fused_s = max(_or_neg_inf(mag_status.time_last_fused_s), s.aligned_with_mag_s)
    if sig_yaw < p.heading_valid_sigma_rad:
        if s.heading_sigma_ok_since_s is None:
            s.heading_sigma_ok_since_s = t
    else:
        s.heading_sigma_ok_since_s = None
    # (a compass's gate trips are common near motors: only its fused disagreements count)
    s.heading_confirm_s = _agreeing_since(
        s.heading_confirm_s, mag_fused_s, since, mag_status, s.agreeing.get("mag_heading", True), False
    )
    heading_confirmed = s.aligned_with_mag_s > since or (
        s.heading_confirm_s is not None and t - s.heading_confirm_s >= p.heading_valid_confirm_s
    )
    if (
        s.heading_sigma_ok_since_s is not None
        and t - s.heading_sigma_ok_since_s >= p.heading_valid_confirm_s
        and mag_fused_s > since
        and heading_confirmed
        and t - mag_fused_s <= p.heading_gyro_only_max_s
    ):
        f |= _F.HEADING_VALID
    if mag_status.time_last_fused_s is None or t - mag_status.time_last_fused_s > 5.0:
        f |= _F.HEADING_GYRO_ONLY
    if mag_status.rejected and mag_status.reject_reason not in _NOT_A_DISTURBANCE:
        f |= _F.MAG_DISTURBED
    if s.mag is not None and s.mag.bias_observable and mag_status.fused:
        f |= _F.MAG_BIAS_LEARNING
    return f


def _agreeing_since(
    start_s: float | None,
    fused_s: float,
    since_s: float,
    status: AidStatus,
    agreed: bool,
    gate_trips_count: bool = True,
) -> float | None:
    """Since when an aid has agreed with the solution after the disruption at ``since_s`` (None:
    not fused since, or its last fusion disagreed or its gate tripped)."""
    gated = gate_trips_count and status.rejected and status.reject_reason == "innovation gate"
    big = status.fused and not agreed
    if fused_s <= since_s or gated or big:
        return None
    return fused_s if start_s is None else start_s


def _or_neg_inf(t: float | None) -> float:
    return -math.inf if t is None else t
