"""The MAVLink parameter table and its stores (pure: tables, validation and files, no I/O to links).

Two kinds of parameter share one index space (:data:`TABLE`, the MAVLink param_index order):

* the estimator tunables (:data:`PARAMS`, a subset of EstimatorParams). A write changes the *pending*
  set, written atomically to ``params_file`` and applied to the estimator at the next power-on;
* the calibration values (:data:`CAL_PARAMS`, elements of the store's mag/accel/gyro models). A write
  changes the calibration record, saved atomically to ``calibration_file`` (the calibration store)
  and, like the tunables, applied at the next power-on, when the store is loaded.

Every parameter is a float sent as MAV_PARAM_TYPE_REAL32; writes are factory mode only and signed (see
docs/params.md). PARAM_VALUE reports the value that will be in effect after the next power-on.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.calibration.accel import AccelCalibration
from mav_ahrs.calibration.mag import MagAcceptance, MagCalibration
from mav_ahrs.calibration.store import CalibrationRecord
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.io.atomic_file import atomic_write_bytes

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


# ------------------------------------------------------------------------------------ calibration values
@dataclass(frozen=True)
class CalParamSpec:
    """One element of a stored calibration model: ``index`` into ``section``.``attr`` of the record."""

    name: str  # MAVLink param_id, <= 16 characters
    section: str  # CalibrationRecord field: "mag", "accel" or "gyro_bias_rad_s"
    attr: str  # the model's array ("offset_gauss", "matrix", "bias_m_s2"; "" for the gyro tuple)
    index: tuple[int, ...]  # (i,) of a vector, (i, j) of a 3x3 matrix
    unit: str
    description: str
    default: float  # the value when nothing is stored (no correction)
    lo: float  # per-element sanity range; whole-model checks are in cal_set
    hi: float

    @property
    def field(self) -> str:
        """Where the value lives in the store, e.g. ``mag.matrix[0][1]``."""
        where = ".".join(x for x in (self.section, self.attr) if x)
        return where + "".join(f"[{i}]" for i in self.index)


_AX = "XYZ"
DEFAULT_SENSOR_ID = "imu0"  # for a record a CAL_* write creates (as `mav-ahrs calibrate`'s default)
_MAG = MagAcceptance()
MAG_SCALE_RANGE = (_MAG.min_scale, _MAG.max_scale)  # eigenvalues of S, as the fit accepts them
MAG_OFFSET_MAX_GAUSS = _MAG.max_offset_gauss  # |h|, as the fit accepts it (ArduPilot COMPASS_OFFS_MAX)
ACCEL_BIAS_MAX_M_S2 = 3.0  # fit_six_position's max_bias_m_s2
ACCEL_SCALE_RANGE = (0.8, 1.25)  # diagonal of C: a +-20 % scale error; our own bound
ACCEL_MISALIGN_MAX = 0.1  # off-diagonal of C: ~6 deg; with the diagonal >= 0.8, C stays invertible
GYRO_BIAS_MAX_RAD_S = 0.35  # 20 deg/s, far beyond any MEMS turn-on bias; our own bound

CAL_PARAMS: tuple[CalParamSpec, ...] = (
    *(
        CalParamSpec(
            f"CAL_MAG_OFS_{a}",
            "mag",
            "offset_gauss",
            (i,),
            "gauss",
            f"mag hard-iron offset h_{a.lower()} (m = S (u - h))",
            0.0,
            -MAG_OFFSET_MAX_GAUSS,
            MAG_OFFSET_MAX_GAUSS,
        )
        for i, a in enumerate(_AX)
    ),
    *(
        CalParamSpec(
            f"CAL_MAG_DIA_{a}",
            "mag",
            "matrix",
            (i, i),
            "1",
            f"mag soft-iron correction S_{a.lower()}{a.lower()}",
            1.0,
            *MAG_SCALE_RANGE,
        )
        for i, a in enumerate(_AX)
    ),
    *(
        CalParamSpec(
            f"CAL_MAG_ODI_{a}",
            "mag",
            "matrix",
            ij,
            "1",
            f"mag soft-iron correction S_{_AX[ij[0]].lower()}{_AX[ij[1]].lower()} (symmetric)",
            0.0,
            -0.5,
            0.5,
        )
        for a, ij in zip(_AX, ((0, 1), (0, 2), (1, 2)), strict=True)  # ArduPilot's COMPASS_ODI_X/Y/Z order
    ),
    *(
        CalParamSpec(
            f"CAL_ACC_OFS_{a}",
            "accel",
            "bias_m_s2",
            (i,),
            "m/s²",
            f"accel bias b_{a.lower()} (a = C (y - b))",
            0.0,
            -ACCEL_BIAS_MAX_M_S2,
            ACCEL_BIAS_MAX_M_S2,
        )
        for i, a in enumerate(_AX)
    ),
    *(
        CalParamSpec(
            f"CAL_ACC_SCL_{a}",
            "accel",
            "matrix",
            (i, i),
            "1",
            f"accel correction C_{a.lower()}{a.lower()} (scale)",
            1.0,
            *ACCEL_SCALE_RANGE,
        )
        for i, a in enumerate(_AX)
    ),
    *(
        CalParamSpec(
            f"CAL_ACC_MIS_{_AX[i]}{_AX[j]}",
            "accel",
            "matrix",
            (i, j),
            "1",
            f"accel correction C_{_AX[i].lower()}{_AX[j].lower()} (misalignment)",
            0.0,
            -ACCEL_MISALIGN_MAX,
            ACCEL_MISALIGN_MAX,
        )
        for i in range(3)
        for j in range(3)
        if i != j
    ),
    *(
        CalParamSpec(
            f"CAL_GYR_OFS_{a}",
            "gyro_bias_rad_s",
            "",
            (i,),
            "rad/s",
            f"gyro bias at rest b_{a.lower()} (w = y - b)",
            0.0,
            -GYRO_BIAS_MAX_RAD_S,
            GYRO_BIAS_MAX_RAD_S,
        )
        for i, a in enumerate(_AX)
    ),
)
CAL_BY_NAME: dict[str, int] = {p.name: i for i, p in enumerate(CAL_PARAMS)}

# The MAVLink table: param_index is the position here; param_count is its length.
TABLE: tuple[ParamSpec | CalParamSpec, ...] = PARAMS + CAL_PARAMS
INDEX: dict[str, int] = {p.name: i for i, p in enumerate(TABLE)}


def _arrays(record: CalibrationRecord | None) -> dict[str, np.ndarray]:
    """The record's models as arrays (copies), identity/zero for a model that is not stored."""
    mag, acc, gyro = (
        (None, None, None) if record is None else (record.mag, record.accel, record.gyro_bias_rad_s)
    )
    return {
        "mag.offset_gauss": np.zeros(3) if mag is None else np.array(mag.offset_gauss, dtype=float),
        "mag.matrix": np.eye(3) if mag is None else np.array(mag.matrix, dtype=float),
        "accel.bias_m_s2": np.zeros(3) if acc is None else np.array(acc.bias_m_s2, dtype=float),
        "accel.matrix": np.eye(3) if acc is None else np.array(acc.matrix, dtype=float),
        "gyro_bias_rad_s": np.zeros(3) if gyro is None else np.array(gyro, dtype=float),
    }


def cal_values(record: CalibrationRecord | None) -> dict[str, float]:
    """Every calibration parameter's value in ``record`` (the defaults where nothing is stored)."""
    arrays = _arrays(record)
    return {p.name: float(arrays[".".join(x for x in (p.section, p.attr) if x)][p.index]) for p in CAL_PARAMS}


def cal_set(
    record: CalibrationRecord | None, name: str, value: float, *, sensor_id: str, date: str
) -> CalibrationRecord:
    """``record`` with one calibration parameter changed (a new record if None), validated as a whole.

    ValueError names the parameter. The changed model's ``source`` becomes "MAVLink PARAM_SET" and the
    record's ``date`` becomes ``date`` (its metrics, e.g. the accel cal temperature, are kept)."""
    spec = CAL_PARAMS[CAL_BY_NAME[name]]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name}: {value!r} is not a finite number")
    if not spec.lo <= value <= spec.hi:
        raise ValueError(f"{name}: {value:g} outside [{spec.lo:g}, {spec.hi:g}] {spec.unit}")
    arrays = _arrays(record)
    key = ".".join(x for x in (spec.section, spec.attr) if x)
    arrays[key][spec.index] = value
    if spec.section == "mag" and spec.attr == "matrix":
        arrays[key][spec.index[::-1]] = value  # S is symmetric: one parameter per off-diagonal pair
    base = record if record is not None else CalibrationRecord(sensor_id=sensor_id, date=date)
    changes: dict[str, Any] = {"date": date, "source": {**base.source, spec.section: "MAVLink PARAM_SET"}}
    if spec.section == "mag":
        h, s = arrays["mag.offset_gauss"], arrays["mag.matrix"]
        if np.linalg.norm(h) > MAG_OFFSET_MAX_GAUSS:
            raise ValueError(f"{name}: |offset| {np.linalg.norm(h):.3f} G > {MAG_OFFSET_MAX_GAUSS} G")
        eig = np.linalg.eigvalsh(0.5 * (s + s.T))
        if not (MAG_SCALE_RANGE[0] <= eig.min() and eig.max() <= MAG_SCALE_RANGE[1]):
            # positive definite, and no axis scaled beyond what the fit itself would accept
            raise ValueError(
                f"{name}: soft-iron eigenvalues {eig.min():.3f}..{eig.max():.3f} outside "
                f"[{MAG_SCALE_RANGE[0]:.3f}, {MAG_SCALE_RANGE[1]:.3f}]"
            )
        changes["mag"] = MagCalibration(h, s)
    elif spec.section == "accel":
        b, c = arrays["accel.bias_m_s2"], arrays["accel.matrix"]
        if np.linalg.det(c) <= 0.0:  # unreachable inside the element ranges; cheap to keep honest
            raise ValueError(f"{name}: accel correction matrix is singular or a reflection")
        changes["accel"] = AccelCalibration(b, c)
    else:
        g = arrays["gyro_bias_rad_s"]
        changes["gyro_bias_rad_s"] = (float(g[0]), float(g[1]), float(g[2]))
    return dataclasses.replace(base, **changes)
