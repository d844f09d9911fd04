"""Specs for the calibration store: round trip, every refusal with its reason and message, and a
writer killed mid-write leaving the old file intact."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mav_ahrs.calibration import (
    AccelCalibration,
    CalibrationError,
    CalibrationRecord,
    MagCalibration,
    ThermalBiasModel,
    load_calibration,
    save_calibration,
)
from mav_ahrs.calibration.store import SCHEMA_VERSION, encode_calibration


def _record(sensor_id: str = "imu-0001") -> CalibrationRecord:
    return CalibrationRecord(
        sensor_id=sensor_id,
        date="2026-12-13",
        temperature_range_c=(20.0, 60.0),
        mag=MagCalibration(
            np.array([0.1, -0.2, 0.05]), np.array([[1.1, 0.01, 0], [0.01, 0.9, 0], [0, 0, 1.0]])
        ),
        accel=AccelCalibration(np.array([0.1, 0.2, -0.3]), np.eye(3) * 1.01),
        gyro_bias_rad_s=(0.001, -0.002, 0.0005),
        gyro_thermal=ThermalBiasModel(np.arange(9, dtype=float).reshape(3, 3) * 1e-5, 40.0, 20.0, 60.0),
        metrics={"mag": {"fitness_gauss": 0.0025, "coverage": 0.93}},
        source={"mag": "sitl:magcal seed 1"},
    )


def test_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    rec = _record()
    save_calibration(p, rec)
    back = load_calibration(p, expected_sensor_id="imu-0001")
    assert back.to_content() == rec.to_content()
    assert back.mag is not None and np.allclose(back.mag.matrix, rec.mag.matrix)  # type: ignore[union-attr]
    doc = json.loads(p.read_text())
    assert doc["schema_version"] == SCHEMA_VERSION and len(doc["sha256"]) == 64
    assert not [f for f in tmp_path.iterdir() if f.name.endswith(".tmp")]  # no temp file left


def _refused(p: Path, expected_sensor_id: str | None = None) -> CalibrationError:
    with pytest.raises(CalibrationError) as ei:
        load_calibration(p, expected_sensor_id=expected_sensor_id)
    assert str(p) in str(ei.value)
    return ei.value


def test_missing_file_is_refused(tmp_path: Path) -> None:
    e = _refused(tmp_path / "nope.json")
    assert e.reason == "missing" and "no such file" in str(e)


def test_truncated_file_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    save_calibration(p, _record())
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    e = _refused(p)
    assert e.reason == "json" and "truncated or corrupted" in str(e)


@pytest.mark.parametrize("where", ["content", "value"])
def test_bit_flipped_file_is_refused_on_the_checksum(tmp_path: Path, where: str) -> None:
    p = tmp_path / "cal.json"
    save_calibration(p, _record())
    data = bytearray(p.read_bytes())
    # flip one bit in a digit of a calibration value (still valid JSON, so only the checksum sees it)
    i = data.index(b'"offset_gauss"') + len(b'"offset_gauss": [\n        0.') if where == "content" else None
    if i is None:
        i = data.index(b'"sensor_id": "imu-0001"') + len(b'"sensor_id": "imu-000')
    data[i] ^= 0x01
    p.write_bytes(bytes(data))
    json.loads(p.read_text())  # still JSON
    e = _refused(p)
    assert e.reason == "checksum" and "checksum mismatch" in str(e)


def test_bit_flip_anywhere_never_loads_garbage(tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    save_calibration(p, _record())
    good = p.read_bytes()
    rng = np.random.default_rng(5)
    reasons = set()
    for _ in range(200):
        data = bytearray(good)
        data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        p.write_bytes(bytes(data))
        try:
            rec = load_calibration(p)
        except CalibrationError as exc:
            reasons.add(exc.reason)
            continue
        # only a flip in JSON whitespace (or the non-checksummed envelope's formatting) may still load,
        # and then the content is identical
        assert rec.to_content() == _record().to_content()
    assert {"json", "checksum"} <= reasons


def test_other_schema_version_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    p.write_bytes(encode_calibration(_record(), schema_version=SCHEMA_VERSION + 1))
    e = _refused(p)
    assert e.reason == "schema_version" and f"schema version {SCHEMA_VERSION + 1} is not supported" in str(e)


def test_other_sensor_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    save_calibration(p, _record("imu-0002"))
    e = _refused(p, expected_sensor_id="imu-0001")
    assert e.reason == "sensor_id" and "calibrated for sensor 'imu-0002', not 'imu-0001'" in str(e)


def test_not_a_calibration_file_and_bad_values_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    p.write_text('{"hello": 1}')
    assert _refused(p).reason == "format"
    doc = json.loads(encode_calibration(_record()))
    doc["content"]["mag"]["matrix"] = [[1, 0], [0, 1]]
    from mav_ahrs.calibration.store import checksum

    doc["sha256"] = checksum(doc["content"])  # a consistent file with a malformed value
    p.write_text(json.dumps(doc))
    e = _refused(p)
    assert e.reason == "values" and "matrix 3x3" in str(e)


_WRITER = r"""
import sys, time
import numpy as np
from mav_ahrs.io.atomic_file import atomic_write_bytes
def hook(n):
    if n >= 1 << 16:
        print("PARTIAL", flush=True)
        time.sleep(60)
atomic_write_bytes(sys.argv[1], b"x" * (4 << 20), chunk_size=1 << 16, on_chunk=hook)
"""


def test_writer_killed_mid_write_leaves_the_old_file_intact(tmp_path: Path) -> None:
    # GIVEN a good calibration file
    p = tmp_path / "cal.json"
    save_calibration(p, _record())
    before = p.read_bytes()
    # WHEN a writer process replacing it is SIGKILLed after part of its temp file is on disk
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(p)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "PARTIAL"
        temps = [f for f in tmp_path.iterdir() if f.name.startswith(".cal.json.") and f.name.endswith(".tmp")]
        assert len(temps) == 1 and temps[0].stat().st_size >= 1 << 16  # the partial new file exists
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    # THEN the old file is byte-identical and still loads
    assert p.read_bytes() == before
    assert load_calibration(p).sensor_id == "imu-0001"
    # and the next save replaces it normally (the stale temp file is not in the way)
    save_calibration(p, _record("imu-0003"))
    assert load_calibration(p).sensor_id == "imu-0003"
