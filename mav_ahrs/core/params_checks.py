"""Validation of :class:`~mav_ahrs.core.params.EstimatorParams`: types, signs and ranges, each with
a message that names the parameter (a bad config is a clear error, never a filter that diverges)."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

# Parameters that must be > 0.
_POSITIVE = (
    "gyro_noise_rad_s_sqrt_hz",
    "accel_noise_m_s2_sqrt_hz",
    "gyro_bias_tau_s",
    "gyro_bias_sigma_rad_s",
    "accel_bias_tau_s",
    "accel_bias_sigma_m_s2",
    "gyro_bias_initial_sigma_rad_s",
    "accel_bias_initial_sigma_m_s2",
    "gyro_scale_z_initial_sigma",
    "gyro_scale_z_noise_per_sqrt_s",
    "gyro_scale_z_learn_max_rate_rad_s",
    "filter_rate_hz",
    "alignment_duration_s",
    "attitude_valid_confirm_s",
    "alignment_timeout_s",
    "alignment_gyro_std_max_rad_s",
    "alignment_accel_std_max_m_s2",
    "gravity_noise_m_s2",
    "drag_noise_m_s2",
    "drag_gate_sigma",
    "drag_wind_sigma_m_s",
    "air_velocity_noise_m_s2_sqrt_hz",
    "wind_shear_sigma_per_s",
    "wind_shear_height_scale_m",
    "airspeed_noise_m_s",
    "airspeed_sideslip_sigma_rad",
    "airspeed_gate_sigma",
    "airspeed_timeout_s",
    "gravity_norm_tolerance_m_s2",
    "gravity_gate_sigma",
    "gravity_recovery_s",
    "mag_heading_noise_rad",
    "mag_gate_sigma",
    "mag_norm_tolerance",
    "mag_inclination_tolerance_deg",
    "mag_bias_initial_sigma_gauss",
    "mag_reference_learn_s",
    "mag_reference_new_s",
    "mag_reference_first_s",
    "mag_bias_noise_gauss_sqrt_s",
    "mag_declination_sigma_deg",
    "mag_declination_noise_rad_sqrt_s",
    "mag_learner_max_sigma_gauss",
    "mag_learner_max_rms_gauss",
    "mag_learner_field_prior_fraction",
    "mag_hard_iron_suspect_fraction",
    "mag_hard_iron_suspect_horizontal_fraction",
    "baro_noise_m",
    "baro_gate_sigma",
    "baro_timeout_s",
    "horizontal_velocity_sigma_m_s",
    "horizontal_constraint_rate_hz",
    "horizontal_position_sigma_m",
    "gnss_velocity_noise_m_s",
    "gnss_position_noise_m",
    "gnss_gate_sigma",
    "gnss_max_horizontal_accuracy_m",
    "gnss_max_speed_accuracy_m_s",
    "gnss_timeout_s",
    "gnss_altitude_noise_m",
    "amsl_datum_drift_m_s_sqrt_hz",
    "amsl_datum_gate_sigma",
    "imu_max_dt_s",
    "gyro_range_rad_s",
    "accel_range_m_s2",
    "attitude_valid_sigma_rad",
    "heading_valid_sigma_rad",
    "heading_valid_confirm_s",
    "heading_gyro_only_max_s",
)


def check_params(params: Any, vehicle_models: tuple[str, ...], mag_units: dict[str, float]) -> None:
    """Raise ValueError naming the first parameter that is of the wrong type or out of range."""
    _check_types(params, vehicle_models, mag_units)
    _require_positive(params, list(_POSITIVE))
    _check_ranges(params)


def _check_types(params: Any, vehicle_models: tuple[str, ...], mag_units: dict[str, float]) -> None:
    for f in fields(params):
        value = getattr(params, f.name)
        if f.name.startswith("enable_"):
            if not isinstance(value, bool):
                raise ValueError(f"{f.name}: {value!r} is not true/false")
            continue
        if f.name == "vehicle_model":
            if value not in vehicle_models:
                raise ValueError(f"vehicle_model: {value!r} is not one of {list(vehicle_models)}")
            continue
        if f.name == "mag_unit":
            if value not in mag_units:
                raise ValueError(f"mag_unit: {value!r} is not one of {sorted(mag_units)}")
            continue
        values = value if isinstance(value, tuple) else (value,)
        if isinstance(value, tuple) and len(value) != 3:
            raise ValueError(f"{f.name}: expected 3 values (x, y, z), got {len(value)}")
        for v in values:
            if v is None:
                continue
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{f.name}: {value!r} is not a finite number")


def _check_ranges(params: Any) -> None:
    for name in ("drag_linear_per_s", "drag_quadratic_per_m", "gravity_motion_inflation"):
        if not 0.0 <= getattr(params, name) <= 10.0:
            raise ValueError(f"{name}: {getattr(params, name)} is outside [0, 10]")
    if not 0.0 <= params.drag_thrust_exponent <= 2.0:
        raise ValueError(f"drag_thrust_exponent: {params.drag_thrust_exponent} is outside [0, 2]")
    if not 1.0 <= params.airspeed_min_m_s <= 100.0:
        raise ValueError(f"airspeed_min_m_s: {params.airspeed_min_m_s} is outside [1, 100]")
    if params.gyro_scale_z_initial_sigma > 0.1:
        raise ValueError(f"gyro_scale_z_initial_sigma: {params.gyro_scale_z_initial_sigma} is above 0.1")
    if not 0.0 <= params.gravity_lowpass_tau_s <= 60.0:
        raise ValueError(f"gravity_lowpass_tau_s: {params.gravity_lowpass_tau_s} is outside [0, 60]")
    if not 0.0 <= params.mag_delay_s <= 0.5:
        raise ValueError(f"mag_delay_s: {params.mag_delay_s} is outside [0, 0.5]")
    if not 0.0 <= params.baro_delay_s <= 0.5:
        raise ValueError(f"baro_delay_s: {params.baro_delay_s} is outside [0, 0.5]")
    if not 0.0 <= params.gnss_delay_s <= 1.0:
        raise ValueError(f"gnss_delay_s: {params.gnss_delay_s} is outside [0, 1]")
    if params.gnss_min_satellites < 0:
        raise ValueError("gnss_min_satellites: must be >= 0")
    if params.mag_learner_sample_interval_s <= 0 or params.mag_learner_fit_interval_s <= 0:
        raise ValueError("mag_learner_sample_interval_s, mag_learner_fit_interval_s: must be > 0")
    if params.mag_learner_window_s < 10 * params.mag_learner_sample_interval_s:
        raise ValueError("mag_learner_window_s: must hold at least 10 samples")
    if not 1 <= params.mag_learner_min_heading_sectors <= 8:
        raise ValueError("mag_learner_min_heading_sectors: must be within [1, 8]")
    if params.accel_bias_learn_max_rate_rad_s < 0:
        raise ValueError("accel_bias_learn_max_rate_rad_s: must be >= 0 (0: never inhibited)")
    if params.mag_bias_learn_min_rate_rad_s < 0:
        raise ValueError("mag_bias_learn_min_rate_rad_s: must be >= 0")
    if params.latitude_deg is not None and not -90.0 <= params.latitude_deg <= 90.0:
        raise ValueError(f"latitude_deg: {params.latitude_deg} is outside [-90, 90]")
    if params.longitude_deg is not None and not -180.0 <= params.longitude_deg <= 360.0:
        raise ValueError(f"longitude_deg: {params.longitude_deg} is outside [-180, 360]")
    if params.mag_field_gauss is not None and params.mag_field_gauss <= 0:
        raise ValueError("mag_field_gauss: must be > 0")
    if params.mag_inclination_deg is not None and not -90.0 <= params.mag_inclination_deg <= 90.0:
        raise ValueError("mag_inclination_deg: must be within [-90, 90]")
    for name in ("motor_gyro_bias_shift_sigma_rad_s", "motor_accel_bias_shift_sigma_m_s2"):
        if getattr(params, name) < 0:
            raise ValueError(f"{name}: must be >= 0")
    if not 1.0 <= params.motor_bias_shift_window_s <= 600.0:
        raise ValueError(f"motor_bias_shift_window_s: {params.motor_bias_shift_window_s} is outside [1, 600]")
    if not 0.0 <= params.wind_shear_profile_exponent <= 1.0:
        beta = params.wind_shear_profile_exponent
        raise ValueError(f"wind_shear_profile_exponent: {beta} is outside [0, 1]")
    if params.alignment_timeout_s < params.alignment_duration_s:
        raise ValueError("alignment_timeout_s: must be >= alignment_duration_s")


def _require_positive(params: Any, names: list[str]) -> None:
    for name in names:
        value = getattr(params, name)
        values = value if isinstance(value, tuple) else (value,)
        if any(v <= 0 for v in values):
            raise ValueError(f"{name}: {value!r} must be > 0")
