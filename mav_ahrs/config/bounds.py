"""The one error type of the config, and the sane ranges of its numeric knobs (``BOUNDS``)."""

from __future__ import annotations

import math
from dataclasses import fields


class ConfigError(ValueError):
    """A bad config file, key or value. ``key`` is the dotted key (None for file-level errors)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


# ---------------------------------------------------------------------------- bounds
# Sane ranges of the numeric knobs (issue 9: 1e6 Hz heartbeats, a 1e-9 rad/s gyro range, year 3000
# were accepted). (low, high, low_open, what): low_open excludes the low end. A tuple value is
# checked element by element. Keys not listed are checked by their dataclass only (> 0, finite, ...).
_G = 9.80665
_WMM_FROM, _WMM_UNTIL = 2025.0, 2030.0  # WMM2025 validity (mav_ahrs/core/wmm.py)
BOUNDS: dict[str, tuple[float, float, bool, str]] = {
    "rates.attitude_hz": (0.0, 1000.0, True, "Hz"),
    "rates.altitude_hz": (0.0, 1000.0, True, "Hz"),
    "rates.health_hz": (0.0, 100.0, True, "Hz"),
    "rates.ahrs2_hz": (0.0, 1000.0, False, "Hz (0: not sent)"),
    "rates.heartbeat_hz": (0.1, 10.0, False, "Hz (MAVLink: 1 Hz; a GCS drops a link after ~5 s)"),
    "faults.flush_hz": (0.0, 100.0, True, "Hz"),
    "faults.max_rows": (1, 100_000_000, False, "rows"),
    "selftest.window_s": (0.0, 600.0, True, "s"),
    "selftest.imu_rate_hz": (0.0, 10_000.0, True, "Hz"),
    "selftest.mag_rate_hz": (0.0, 10_000.0, True, "Hz"),
    "selftest.baro_rate_hz": (0.0, 10_000.0, True, "Hz"),
    "streams.imu_hz": (0.0, 1000.0, True, "Hz (ArduPilot and PX4 send IMU messages at up to ~400 Hz)"),
    "streams.baro_hz": (0.0, 200.0, True, "Hz"),
    "streams.gps_hz": (0.0, 50.0, False, "Hz (0: not asked for)"),
    "streams.airspeed_hz": (0.0, 50.0, False, "Hz (0: not asked for)"),
    "streams.attitude_hz": (0.0, 400.0, False, "Hz (0: not asked for)"),
    "streams.check_after_s": (0.0, 600.0, True, "s"),
    "streams.ack_timeout_s": (0.0, 30.0, True, "s"),
    "input_queue": (1, 1_000_000, False, "messages"),
    "record_max_mb": (0.0, 1_000_000.0, True, "MB"),
    "mqtt.queue_size": (1, 1_000_000, False, "messages"),
    "estimator.decimal_year": (_WMM_FROM, _WMM_UNTIL, False, "(the WMM2025 model's validity window)"),
    "estimator.altitude_m": (-1000.0, 30_000.0, False, "m AMSL"),
    "estimator.declination_deg": (-180.0, 180.0, False, "deg"),
    "estimator.mag_field_gauss": (0.05, 2.0, False, "gauss (the Earth's field: 0.22..0.67)"),
    "estimator.gyro_range_rad_s": (0.5, 200.0, False, "rad/s (a MEMS gyro: 125..4000 deg/s = 2.2..70)"),
    "estimator.accel_range_m_s2": (2.0 * _G - 0.5, 400.0 * _G, False, "m/s^2 (2 g..400 g)"),
    "estimator.filter_rate_hz": (0.0, 1000.0, True, "Hz"),
    "estimator.imu_max_dt_s": (0.0, 10.0, True, "s"),
    "estimator.alignment_duration_s": (0.0, 600.0, True, "s"),
    "estimator.alignment_timeout_s": (0.0, 3600.0, True, "s"),
    "estimator.baro_timeout_s": (0.0, 600.0, True, "s"),
    "estimator.gravity_gate_sigma": (0.0, 100.0, True, "sigma"),
    "estimator.mag_gate_sigma": (0.0, 100.0, True, "sigma"),
    "estimator.baro_gate_sigma": (0.0, 100.0, True, "sigma"),
    "estimator.mag_norm_tolerance": (0.0, 10.0, True, "(fraction)"),
    "estimator.mag_inclination_tolerance_deg": (0.0, 90.0, True, "deg"),
    "estimator.attitude_valid_sigma_rad": (0.0, math.pi, True, "rad"),
    "estimator.heading_valid_sigma_rad": (0.0, math.pi, True, "rad"),
    "estimator.horizontal_constraint_rate_hz": (0.0, 1000.0, True, "Hz"),
    "estimator.gravity_error_correlation_s": (0.0, 3600.0, False, "s"),
    "estimator.mag_error_correlation_s": (0.0, 3600.0, False, "s"),
    "estimator.gyro_bias_tau_s": (0.0, 1.0e7, True, "s"),
    "estimator.accel_bias_tau_s": (0.0, 1.0e7, True, "s"),
    "ingest.time_jump_s": (0.0, 60.0, True, "s"),
    "ingest.reboot_threshold_s": (0.0, 3600.0, True, "s"),
    "ingest.source_silent_s": (0.0, 3600.0, True, "s"),
    "ingest.mag_expected_gauss": (0.05, 2.0, False, "gauss"),
    "ingest.raw_imu_accel_lsb_m_s2": (0.0, 1.0, True, "m/s^2 per LSB"),
    "ingest.raw_imu_gyro_lsb_rad_s": (0.0, 1.0, True, "rad/s per LSB"),
    "ingest.raw_imu_mag_lsb_gauss": (0.0, 1.0, True, "gauss per LSB"),
}


def _num(x: float) -> str:
    return f"{x:g}" if abs(x) < 1e6 else f"{x:.0f}"


def _range_text(lo: float, hi: float, lo_open: bool) -> str:
    return f"{'(' if lo_open else '['}{_num(lo)}, {_num(hi)}]"


def check_bounds(prefix: str, obj: object) -> None:
    """Raise ValueError ``"name: value is outside [lo, hi] unit"`` for a knob of ``obj`` out of range.

    ``prefix``: the section ("rates") or "" for the top level; the message starts with the bare
    field name, as the dataclasses' own messages do.
    """
    for f in fields(obj):  # type: ignore[arg-type]
        bound = BOUNDS.get(f"{prefix}.{f.name}" if prefix else f.name)
        value = getattr(obj, f.name)
        if bound is None or value is None:
            continue
        lo, hi, lo_open, what = bound
        for v in value if isinstance(value, tuple) else (value,):
            above_lo = lo < v if lo_open else lo <= v
            if not (isinstance(v, int | float) and math.isfinite(v) and above_lo and v <= hi):
                raise ValueError(f"{f.name}: {v!r} is outside {_range_text(lo, hi, lo_open)} {what}")


__all__ = ["BOUNDS", "ConfigError", "check_bounds"]
