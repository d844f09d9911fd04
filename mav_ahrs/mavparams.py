"""The MAVLink parameter table (a subset of EstimatorParams) and its pending store (pure table + file).

Every parameter is a float sent as MAV_PARAM_TYPE_REAL32. A write (factory mode only, signed; see
docs/params.md) changes the *pending* set, which is written atomically to ``params_file`` and applied to
the estimator at the next power-on. PARAM_VALUE reports the pending value when there is one.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mav_ahrs.calibration.store import atomic_write_bytes
from mav_ahrs.core.params import EstimatorParams

SCHEMA_VERSION = 1
NAME_MAX = 16  # MAVLink param_id is char[16]


@dataclass(frozen=True)
class ParamSpec:
    name: str  # MAVLink param_id, <= 16 characters
    field: str  # EstimatorParams field
    unit: str
    description: str


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("AHRS_GYR_NOISE", "gyro_noise_rad_s_sqrt_hz", "rad/s/√Hz", "gyro white-noise density"),
    ParamSpec("AHRS_ACC_NOISE", "accel_noise_m_s2_sqrt_hz", "m/s²/√Hz", "accel white-noise density"),
    ParamSpec("AHRS_GYR_SCALE", "gyro_scale_misalignment", "fraction", "unmodelled gyro scale/misalignment"),
    ParamSpec("AHRS_ALIGN_S", "alignment_duration_s", "s", "power-on alignment duration"),
    ParamSpec("AHRS_GRAV_NOISE", "gravity_noise_m_s2", "m/s²", "gravity observation 1-sigma"),
    ParamSpec("AHRS_GRAV_CORR", "gravity_error_correlation_s", "s", "gravity error correlation time"),
    ParamSpec("AHRS_GRAV_TOL", "gravity_norm_tolerance_m_s2", "m/s²", "reject gravity when ||f|-g| exceeds"),
    ParamSpec("AHRS_GRAV_GATE", "gravity_gate_sigma", "sigma", "gravity innovation gate"),
    ParamSpec("AHRS_MAG_NOISE", "mag_heading_noise_rad", "rad", "magnetic heading 1-sigma"),
    ParamSpec("AHRS_MAG_CORR", "mag_error_correlation_s", "s", "magnetic heading error correlation time"),
    ParamSpec("AHRS_MAG_GATE", "mag_gate_sigma", "sigma", "magnetic heading innovation gate"),
    ParamSpec("AHRS_MAG_NTOL", "mag_norm_tolerance", "fraction", "reject mag when its norm is off by"),
    ParamSpec("AHRS_MAG_INC_TOL", "mag_inclination_tolerance_deg", "deg", "reject mag when dip is off by"),
    ParamSpec("AHRS_BARO_NOISE", "baro_noise_m", "m", "barometric height 1-sigma"),
    ParamSpec("AHRS_BARO_GATE", "baro_gate_sigma", "sigma", "barometric height innovation gate"),
    ParamSpec("AHRS_ATT_VALID", "attitude_valid_sigma_rad", "rad", "roll/pitch valid below this 1-sigma"),
    ParamSpec("AHRS_HDG_VALID", "heading_valid_sigma_rad", "rad", "heading valid below this 1-sigma"),
)
BY_NAME: dict[str, int] = {p.name: i for i, p in enumerate(PARAMS)}


class ParamStoreError(Exception):
    """A params file that cannot be used (unreadable, not JSON, wrong schema, unknown name, bad value)."""


def validate(base: EstimatorParams, values: dict[str, float]) -> EstimatorParams:
    """``base`` with ``values`` (by param name) applied; ValueError names the bad parameter."""
    changes: dict[str, Any] = {}
    for name, value in values.items():
        if name not in BY_NAME:
            raise ValueError(f"{name}: unknown parameter")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"{name}: {value!r} is not a finite number")
        changes[PARAMS[BY_NAME[name]].field] = float(value)
    try:
        return dataclasses.replace(base, **changes)  # EstimatorParams validates ranges itself
    except ValueError as e:
        raise ValueError(f"{_name_for(str(e).partition(':')[0])}: {e}") from None


def _name_for(field: str) -> str:
    return next((p.name for p in PARAMS if p.field == field), field)


def encode(values: dict[str, float]) -> bytes:
    return (
        json.dumps({"schema_version": SCHEMA_VERSION, "params": values}, indent=1, sort_keys=True) + "\n"
    ).encode()


def save(path: str | Path, values: dict[str, float]) -> None:
    """Atomically (temp file, fsync, rename) write the pending set."""
    atomic_write_bytes(path, encode(values))


def load(path: str | Path, base: EstimatorParams) -> dict[str, float]:
    """The pending set from ``path`` ({} if the file does not exist), validated against ``base``."""
    p = Path(path)
    if not p.exists():
        return {}
    try:
        data: Any = json.loads(p.read_bytes())
    except (OSError, ValueError) as e:
        raise ParamStoreError(f"{p}: cannot read: {e}") from None
    if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
        raise ParamStoreError(f"{p}: not a schema {SCHEMA_VERSION} params file")
    values = data.get("params")
    if not isinstance(values, dict):
        raise ParamStoreError(f"{p}: no 'params' table")
    try:
        validate(base, values)
    except ValueError as e:
        raise ParamStoreError(f"{p}: {e}") from None
    return {str(k): float(v) for k, v in values.items()}
