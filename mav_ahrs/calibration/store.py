"""The calibration store: one versioned JSON file, checksummed, written atomically.

Layout::

    {"format": "mav-ahrs-calibration", "schema_version": 1, "sha256": "<hex>", "content": {...}}

``sha256`` is over the canonical JSON of ``content`` (``json.dumps(content, sort_keys=True,
separators=(",", ":"), ensure_ascii=True, allow_nan=False)``, UTF-8). ``content`` holds the sensor
identity, the calibration date (passed in: nothing here reads a clock), the temperature range, the
fitted models and their fit metrics.

Writing (:func:`mav_ahrs.io.atomic_file.atomic_write_bytes`): a temporary file in the same
directory, fsync, ``os.replace`` over the target, fsync of the directory, so a crash at any point
leaves either the old file or the new one, never a mix. A crash before the rename can leave a
``.NAME.*.tmp`` file beside it, which loading ignores.

Loading (:func:`load_calibration`) refuses, with :class:`CalibrationError` and its ``reason``:
``missing`` (no file), ``unreadable`` (I/O error), ``json`` (truncated or corrupted: not valid JSON),
``format`` (valid JSON but not a calibration file, or a field of the wrong type), ``schema_version``
(another version), ``checksum`` (content changed after writing: bit flip, hand edit), ``sensor_id``
(calibrated for another sensor), ``values`` (a model that does not parse: wrong shape, NaN).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.calibration.accel import AccelCalibration
from mav_ahrs.calibration.mag import MagCalibration
from mav_ahrs.calibration.thermal import ThermalBiasModel
from mav_ahrs.io.atomic_file import atomic_write_bytes

FORMAT = "mav-ahrs-calibration"
SCHEMA_VERSION = 1


class CalibrationError(Exception):
    """A calibration file is refused. ``reason`` is a short machine name (see the module docstring),
    the message says what is wrong and with which file."""

    def __init__(self, reason: str, message: str, path: str | Path | None = None) -> None:
        self.reason = reason
        self.path = None if path is None else Path(path)
        super().__init__(f"calibration file {path}: {message}" if path is not None else message)


@dataclass(frozen=True)
class CalibrationRecord:
    """Everything the store keeps. Every model is optional (a file may hold only a compass cal)."""

    sensor_id: str
    date: str  # ISO 8601, given by the caller
    temperature_range_c: tuple[float, float] | None = None
    mag: MagCalibration | None = None
    accel: AccelCalibration | None = None
    gyro_bias_rad_s: tuple[float, float, float] | None = None
    gyro_thermal: ThermalBiasModel | None = None
    accel_thermal: ThermalBiasModel | None = None
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)  # per section
    source: dict[str, str] = field(default_factory=dict)  # per section: where the data came from

    def to_content(self) -> dict[str, Any]:
        return {
            "sensor_id": self.sensor_id,
            "date": self.date,
            "temperature_range_c": None
            if self.temperature_range_c is None
            else list(self.temperature_range_c),
            "mag": None if self.mag is None else self.mag.to_dict(),
            "accel": None if self.accel is None else self.accel.to_dict(),
            "gyro_bias_rad_s": None if self.gyro_bias_rad_s is None else list(self.gyro_bias_rad_s),
            "gyro_thermal": None if self.gyro_thermal is None else self.gyro_thermal.to_dict(),
            "accel_thermal": None if self.accel_thermal is None else self.accel_thermal.to_dict(),
            "metrics": {  # a metric that is not finite (a failed fit's NaN) is stored as null
                k: {m: float(v) if math.isfinite(v) else None for m, v in d.items()}
                for k, d in self.metrics.items()
            },
            "source": dict(self.source),
        }

    @classmethod
    def from_content(cls, c: dict[str, Any]) -> CalibrationRecord:
        tr = c.get("temperature_range_c")
        gb = c.get("gyro_bias_rad_s")
        gb_t: tuple[float, float, float] | None = None
        if gb is not None:
            arr = np.array(gb, dtype=float)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError("gyro_bias_rad_s must be 3 finite numbers")
            gb_t = (float(arr[0]), float(arr[1]), float(arr[2]))
        return cls(
            sensor_id=str(c["sensor_id"]),
            date=str(c["date"]),
            temperature_range_c=None if tr is None else (float(tr[0]), float(tr[1])),
            mag=None if c.get("mag") is None else MagCalibration.from_dict(c["mag"]),
            accel=None if c.get("accel") is None else AccelCalibration.from_dict(c["accel"]),
            gyro_bias_rad_s=gb_t,
            gyro_thermal=None
            if c.get("gyro_thermal") is None
            else ThermalBiasModel.from_dict(c["gyro_thermal"]),
            accel_thermal=None
            if c.get("accel_thermal") is None
            else ThermalBiasModel.from_dict(c["accel_thermal"]),
            metrics={
                str(k): {str(m): math.nan if v is None else float(v) for m, v in d.items()}
                for k, d in c.get("metrics", {}).items()
            },
            source={str(k): str(v) for k, v in c.get("source", {}).items()},
        )


def canonical_json(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def checksum(content: dict[str, Any]) -> str:
    return hashlib.sha256(canonical_json(content)).hexdigest()


def encode_calibration(record: CalibrationRecord, schema_version: int = SCHEMA_VERSION) -> bytes:
    content = record.to_content()
    doc = {
        "format": FORMAT,
        "schema_version": schema_version,
        "sha256": checksum(content),
        "content": content,
    }
    return (json.dumps(doc, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


def save_calibration(path: str | Path, record: CalibrationRecord) -> None:
    atomic_write_bytes(path, encode_calibration(record))


def load_calibration(path: str | Path, expected_sensor_id: str | None = None) -> CalibrationRecord:
    """Read and verify a calibration file; raise :class:`CalibrationError` naming the problem."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise CalibrationError("missing", "no such file", p) from None
    except OSError as exc:
        raise CalibrationError("unreadable", f"cannot read: {exc.strerror}", p) from exc
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(
            "json", f"not valid JSON ({exc}): the file is truncated or corrupted", p
        ) from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CalibrationError("format", f"not a {FORMAT} file (no 'format': '{FORMAT}')", p)
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise CalibrationError(
            "schema_version",
            f"schema version {version!r} is not supported (this build reads {SCHEMA_VERSION})",
            p,
        )
    content = doc.get("content")
    stored = doc.get("sha256")
    if not isinstance(content, dict) or not isinstance(stored, str):
        raise CalibrationError("format", "'content' (object) and 'sha256' (string) are required", p)
    try:
        actual = checksum(content)
    except ValueError as exc:  # NaN / Infinity in the content
        raise CalibrationError("values", f"content is not canonical JSON: {exc}", p) from exc
    if actual != stored:
        raise CalibrationError(
            "checksum",
            f"checksum mismatch (stored {stored[:12]}..., content {actual[:12]}...): "
            "the file was corrupted or edited after it was written",
            p,
        )
    try:
        record = CalibrationRecord.from_content(content)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise CalibrationError("values", f"a calibration value does not parse: {exc}", p) from exc
    if expected_sensor_id is not None and record.sensor_id != expected_sensor_id:
        raise CalibrationError(
            "sensor_id", f"calibrated for sensor {record.sensor_id!r}, not {expected_sensor_id!r}", p
        )
    return record
