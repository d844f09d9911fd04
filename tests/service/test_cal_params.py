"""Calibration values as MAVLink parameters (CAL_*): read in every mode, signed factory writes into the
calibration store, effective at the next power-on (in-process, pymavlink codec)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_modes import KEY, CaptureLink, _gcs, _power_on, _send

from mav_ahrs.calibration.accel import AccelCalibration
from mav_ahrs.calibration.mag import MagCalibration
from mav_ahrs.calibration.store import CalibrationRecord, load_calibration, save_calibration
from mav_ahrs.calibration.thermal import ThermalBiasModel
from mav_ahrs.config import load_config
from mav_ahrs.service import Service, param_table
from mav_ahrs.service.mode_machine import Mode

SENSOR = "imu7"
F32 = {"rel": 1e-6, "abs": 1e-7}  # PARAM_VALUE carries a float32


def _record() -> CalibrationRecord:
    s = np.array([[1.05, 0.02, -0.01], [0.02, 0.97, 0.03], [-0.01, 0.03, 1.01]])
    c = np.array([[1.01, 0.002, -0.003], [0.001, 0.99, 0.004], [-0.002, 0.003, 1.02]])
    return CalibrationRecord(
        sensor_id=SENSOR,
        date="2026-12-01",
        mag=MagCalibration(np.array([0.12, -0.25, 0.07]), s),
        accel=AccelCalibration(np.array([0.05, -0.08, 0.11]), c),
        gyro_bias_rad_s=(0.004, -0.002, 0.001),
        gyro_thermal=ThermalBiasModel(np.array([[0.0, 1e-4], [0.0, -2e-4], [0.0, 5e-5]]), 40.0, 20.0, 60.0),
        metrics={"accel": {"temperature_c": 25.0}},
        source={"mag": "sitl:magcal", "accel": "sitl:sixpos"},
    )


def _service(tmp_path: Path, *extra: str, cal: str | None = "cal.json") -> tuple[Service, CaptureLink]:
    overrides = ["system_id=1", f"params_file={json.dumps(str(tmp_path / 'params.json'))}", *extra]
    if cal is not None:
        overrides += [f"calibration_file={json.dumps(str(tmp_path / cal))}", f'sensor_id="{SENSOR}"']
    service = Service(load_config(None, overrides))
    capture = CaptureLink()
    service._outputs.append(capture)  # type: ignore[arg-type]
    return service, capture


def _factory(tmp_path: Path, **kw: Any) -> tuple[Service, CaptureLink]:
    service, capture = _service(tmp_path, "factory=true", f"factory_key_hex={KEY.hex()}", **kw)
    _power_on(service)
    assert service.modes.mode is Mode.FACTORY
    capture.messages.clear()
    return service, capture


def _set(service: Service, gcs: Any, name: str, value: float) -> None:
    _send(service, gcs, gcs.param_set_encode(1, 200, name.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32))


def _read(service: Service, capture: CaptureLink, name: str) -> float:
    capture.messages.clear()
    gcs = _gcs()
    _send(service, gcs, gcs.param_request_read_encode(1, 200, name.encode(), -1))
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_id == name
    return float(pv.param_value)


# ---------------------------------------------------------------------------- the table
def test_table_names_units_and_docs() -> None:
    names = [p.name for p in param_table.TABLE]
    assert len(set(names)) == len(names) == len(param_table.PARAMS) + len(param_table.CAL_PARAMS) == 41
    assert all(len(n) <= param_table.NAME_MAX for n in names)
    assert all(p.name.startswith("CAL_") for p in param_table.CAL_PARAMS)
    doc = (Path(__file__).parents[2] / "docs" / "params.md").read_text()
    for i, p in enumerate(param_table.CAL_PARAMS, start=len(param_table.PARAMS)):
        row = next((line for line in doc.splitlines() if line.startswith(f"| {i} | `{p.name}` |")), None)
        assert row is not None, f"{p.name} (index {i}) not in docs/params.md"
        assert f"`{p.field}`" in row and f"| {p.unit} |" in row, row


def test_cal_set_round_trips_every_parameter_and_keeps_the_rest() -> None:
    rec = _record()
    before = param_table.cal_values(rec)
    for p in param_table.CAL_PARAMS:
        value = before[p.name] + (0.01 if p.hi - before[p.name] > 0.01 else -0.01)
        out = param_table.cal_set(rec, p.name, value, sensor_id="other", date="2026-12-13")
        after = param_table.cal_values(out)
        assert after[p.name] == value
        assert {k: v for k, v in after.items() if k != p.name} == {
            k: v for k, v in before.items() if k != p.name
        }
        assert (out.sensor_id, out.date, out.gyro_thermal, out.metrics) == (
            SENSOR,
            "2026-12-13",
            rec.gyro_thermal,
            rec.metrics,
        )
        assert out.source[p.section] == "MAVLink PARAM_SET"
    s = param_table.cal_set(rec, "CAL_MAG_ODI_Z", 0.04, sensor_id="", date="").mag
    assert s is not None and s.matrix[1, 2] == s.matrix[2, 1] == 0.04  # S stays symmetric
    new = param_table.cal_set(None, "CAL_GYR_OFS_Z", 0.01, sensor_id="imu0", date="2026-12-13")
    assert (new.sensor_id, new.gyro_bias_rad_s, new.mag, new.accel) == ("imu0", (0.0, 0.0, 0.01), None, None)


# ---------------------------------------------------------------------------- reading, in every mode
def test_list_reports_identity_defaults_when_uncalibrated(tmp_path: Path) -> None:
    service, capture = _service(tmp_path, cal=None)  # still in power-on: reads work
    assert service.modes.mode is Mode.POWER_ON
    gcs = _gcs()
    _send(service, gcs, gcs.param_request_list_encode(1, 200))
    values = capture.of_type("PARAM_VALUE")
    assert [(v.param_index, v.param_count) for v in values] == [(i, 41) for i in range(41)]
    cal = {v.param_id: v.param_value for v in values if v.param_id.startswith("CAL_")}
    assert cal == {p.name: p.default for p in param_table.CAL_PARAMS}
    assert cal["CAL_MAG_DIA_X"] == cal["CAL_ACC_SCL_Z"] == 1.0 and cal["CAL_ACC_MIS_ZY"] == 0.0


def test_read_by_name_and_index_in_normal_mode_from_the_store(tmp_path: Path) -> None:
    save_calibration(tmp_path / "cal.json", _record())
    service, capture = _service(tmp_path)
    _power_on(service)
    assert service.modes.mode is Mode.NORMAL
    assert _read(service, capture, "CAL_MAG_OFS_Y") == pytest.approx(-0.25, **F32)
    assert _read(service, capture, "CAL_MAG_ODI_Z") == pytest.approx(0.03, **F32)  # S[1][2]
    assert _read(service, capture, "CAL_ACC_MIS_YX") == pytest.approx(0.001, **F32)  # C[1][0]
    assert _read(service, capture, "CAL_GYR_OFS_X") == pytest.approx(0.004, **F32)
    index = param_table.INDEX["CAL_ACC_OFS_Z"]
    capture.messages.clear()
    gcs = _gcs()
    _send(service, gcs, gcs.param_request_read_encode(1, 200, b"", index))
    (pv,) = capture.of_type("PARAM_VALUE")
    assert (pv.param_id, pv.param_index, pv.param_count) == ("CAL_ACC_OFS_Z", index, 41)
    assert pv.param_value == pytest.approx(0.11, **F32)
    capture.messages.clear()
    _send(service, gcs, gcs.param_request_list_encode(1, 0))  # broadcast to every component
    listed = {v.param_id: v.param_value for v in capture.of_type("PARAM_VALUE")}
    for name, value in param_table.cal_values(_record()).items():
        assert listed[name] == pytest.approx(value, **F32), name


# ---------------------------------------------------------------------------- factory writes
def test_factory_signed_set_is_persisted_to_the_store_and_applies_at_power_on(tmp_path: Path) -> None:
    save_calibration(tmp_path / "cal.json", _record())
    service, capture = _factory(tmp_path)
    in_use = service.corrector
    _set(service, _gcs(KEY), "CAL_MAG_ODI_X", 0.025)
    (pv,) = capture.of_type("PARAM_VALUE")
    assert (pv.param_id, pv.param_value) == ("CAL_MAG_ODI_X", pytest.approx(0.025, **F32))
    assert [t.text for t in capture.of_type("STATUSTEXT")] == ["AHRS: CAL_MAG_ODI_X set, applies at power-on"]
    assert service.stats.counters["param_set_accepted"] == 1
    # THEN the store holds it (both halves of the symmetric S), and every other value is untouched
    stored = load_calibration(tmp_path / "cal.json", SENSOR)
    assert stored.mag is not None
    assert stored.mag.matrix[0, 1] == stored.mag.matrix[1, 0] == pytest.approx(0.025, **F32)
    expected = {**param_table.cal_values(_record()), "CAL_MAG_ODI_X": stored.mag.matrix[0, 1]}
    assert param_table.cal_values(stored) == expected
    assert stored.to_content()["gyro_thermal"] == _record().to_content()["gyro_thermal"]  # kept
    assert stored.source["mag"] == "MAVLink PARAM_SET" and stored.sensor_id == SENSOR
    # AND the running service still uses what it loaded; a read reports the value to come
    assert service.corrector is in_use and service.calibration is not None
    assert service.calibration.to_content() == _record().to_content()
    assert _read(service, capture, "CAL_MAG_ODI_X") == pytest.approx(0.025, **F32)
    # AND a second write builds on the first
    _set(service, _gcs(KEY), "CAL_GYR_OFS_Y", -0.003)
    stored = load_calibration(tmp_path / "cal.json", SENSOR)
    assert stored.gyro_bias_rad_s is not None and stored.gyro_bias_rad_s[1] == pytest.approx(-0.003, **F32)
    assert stored.mag is not None and stored.mag.matrix[0, 1] == pytest.approx(0.025, **F32)
    # AND the next power-on loads it
    again, _ = _service(tmp_path)
    assert again.calibration is not None and again.calibration.to_content() == stored.to_content()
    assert again.corrector.mag is not None
    assert again.corrector.mag.matrix[1, 0] == pytest.approx(0.025, **F32)


def test_factory_set_creates_a_missing_store(tmp_path: Path) -> None:
    service, _capture = _factory(tmp_path, cal="new.json")
    assert service.calibration is None and service.calibration_error is not None  # reason "missing"
    _set(service, _gcs(KEY), "CAL_ACC_OFS_X", 0.2)
    stored = load_calibration(tmp_path / "new.json", SENSOR)
    assert stored.accel is not None and stored.mag is None and stored.gyro_bias_rad_s is None
    assert stored.accel.bias_m_s2[0] == pytest.approx(0.2, **F32)
    np.testing.assert_array_equal(stored.accel.matrix, np.eye(3))


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("CAL_MAG_OFS_X", math.nan, "finite"),
        ("CAL_GYR_OFS_Z", math.inf, "finite"),
        ("CAL_MAG_OFS_Z", 2.0, "outside"),
        ("CAL_MAG_DIA_Y", 0.5, "outside"),
        ("CAL_MAG_ODI_X", 0.45, "eigenvalues"),  # 1 +- 0.45 with the stored diagonal: beyond [2/3, 3/2]
        ("CAL_MAG_DIA_X", 1.5, "eigenvalues"),  # within the element range, but S's largest eigenvalue > 1.5
        ("CAL_ACC_OFS_Y", -3.5, "outside"),
        ("CAL_ACC_SCL_X", 1.3, "outside"),
        ("CAL_ACC_MIS_ZX", 0.2, "outside"),
        ("CAL_GYR_OFS_X", 0.5, "outside"),
    ],
)
def test_factory_invalid_values_are_refused_and_the_store_untouched(
    tmp_path: Path, name: str, value: float, why: str
) -> None:
    save_calibration(tmp_path / "cal.json", _record())
    before = (tmp_path / "cal.json").read_bytes()
    service, capture = _factory(tmp_path)
    _set(service, _gcs(KEY), name, value)
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_value == pytest.approx(param_table.cal_values(_record())[name], **F32)
    assert [t.text for t in capture.of_type("STATUSTEXT")] == [f"AHRS: {name} not set"]
    c = service.stats.counters
    assert (c["param_set_invalid"], c["param_set_accepted"]) == (1, 0)
    (event,) = [e for e in service.take_fault_batch() if e.name == "param_set_invalid"]
    assert event.detail["param"] == name and why in event.detail["error"]
    assert (tmp_path / "cal.json").read_bytes() == before


def test_offset_norm_is_checked_across_axes(tmp_path: Path) -> None:
    service, capture = _factory(tmp_path)
    _set(service, _gcs(KEY), "CAL_MAG_OFS_X", 1.5)
    _set(service, _gcs(KEY), "CAL_MAG_OFS_Y", 1.5)  # |h| = 2.1 G
    assert [v.param_value for v in capture.of_type("PARAM_VALUE")] == [1.5, 0.0]
    assert service.stats.counters["param_set_invalid"] == 1


def test_normal_mode_and_unsigned_writes_are_refused(tmp_path: Path) -> None:
    save_calibration(tmp_path / "cal.json", _record())
    before = (tmp_path / "cal.json").read_bytes()
    normal, capture = _service(tmp_path, f"factory_key_hex={KEY.hex()}")
    _power_on(normal)
    assert normal.modes.mode is Mode.NORMAL
    capture.messages.clear()
    _set(normal, _gcs(KEY), "CAL_MAG_OFS_X", 0.3)  # signed with the right key, but not in factory mode
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_value == pytest.approx(0.12, **F32)
    assert normal.stats.counters["param_set_locked"] == 1
    assert any(e.name == "lockout_locked" for e in normal.take_fault_batch())
    factory, capture = _factory(tmp_path)
    _set(factory, _gcs(), "CAL_MAG_OFS_X", 0.3)
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_value == pytest.approx(0.12, **F32)
    assert factory.stats.counters["param_set_unsigned"] == 1
    assert (tmp_path / "cal.json").read_bytes() == before
    assert normal.pending_calibration is None and factory.pending_calibration is None


def test_no_calibration_file_refuses_cal_writes(tmp_path: Path) -> None:
    service, capture = _factory(tmp_path, cal=None)
    _set(service, _gcs(KEY), "CAL_GYR_OFS_X", 0.01)
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_value == 0.0
    assert [t.text for t in capture.of_type("STATUSTEXT")] == [
        "AHRS: CAL_GYR_OFS_X not set: no calibration file"
    ]
    assert service.stats.counters["param_set_no_store"] == 1
    assert any(e.name == "param_set_no_store" for e in service.take_fault_batch())
    # the estimator tunables are still writable: they have their own file
    _set(service, _gcs(KEY), "AHRS_MAG_GATE", 4.0)
    assert service.stats.counters["param_set_accepted"] == 1


def test_a_refused_store_is_never_overwritten(tmp_path: Path) -> None:
    (tmp_path / "cal.json").write_text('{"format": "mav-ahrs-calibration", trunc')
    service, capture = _factory(tmp_path)
    assert service.calibration is None and service.calibration_error is not None
    _set(service, _gcs(KEY), "CAL_MAG_OFS_X", 0.1)
    assert [t.text for t in capture.of_type("STATUSTEXT")] == [
        "AHRS: CAL_MAG_OFS_X not set: file refused (json)"
    ]
    assert service.stats.counters["param_set_no_store"] == 1
    assert (tmp_path / "cal.json").read_text() == '{"format": "mav-ahrs-calibration", trunc'
