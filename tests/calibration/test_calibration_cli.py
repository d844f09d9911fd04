"""Specs for ``mav-ahrs calibrate``: from SITL and from a .tlog to a verified calibration file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import sitl
from mav_ahrs.calibration import load_calibration
from mav_ahrs.calibration.cli import main as cal_main
from mav_ahrs.cli import main as mav_ahrs_main


def test_mag_accel_thermal_from_sitl_build_one_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.json"
    common = ["--out", str(out), "--sensor-id", "imu-7", "--date", "2026-12-13"]
    assert mav_ahrs_main(["calibrate", "mag", "--sitl", "magcal", "--seed", "2", *common]) == 0
    text = capsys.readouterr().out
    assert "fitness (RMS)" in text and "coverage" in text and "PASS" in text
    assert cal_main(["accel", "--from", "sitl:sixpos", *common]) == 0
    assert "misalignment (mrad)" in capsys.readouterr().out
    assert cal_main(["thermal", "--sitl", "thermal", "--duration", "300", "--order", "1", *common]) == 0
    rec = load_calibration(out, expected_sensor_id="imu-7")
    assert rec.mag is not None and rec.accel is not None and rec.gyro_thermal is not None
    assert rec.accel_thermal is not None and rec.date == "2026-12-13"
    run = sitl.simulate("magcal", seed=2)
    assert np.allclose(rec.mag.offset_gauss, run.truth.mag_hard_iron_gauss, atol=0.005)
    assert rec.temperature_range_c is not None and rec.temperature_range_c[1] > 39.0
    assert set(rec.metrics) == {"mag", "accel", "thermal"}
    assert cal_main(["show", str(out), "--sensor-id", "imu-7"]) == 0
    assert cal_main(["show", str(out), "--sensor-id", "other"]) == 2
    assert "REFUSED (sensor_id)" in capsys.readouterr().err


def test_poor_coverage_fails_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.json"
    rc = cal_main(
        ["mag", "--sitl", "maneuver", "--duration", "60", "--out", str(out), "--date", "2026-12-13"]
    )
    assert rc == 1
    text = capsys.readouterr().out
    assert "FAIL" in text and "poor coverage" in text and "not written" in text
    assert not out.exists()


def test_refused_existing_file_is_not_overwritten(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.json"
    out.write_text('{"format": "mav-ahrs-calibration", "schema_version": 1, "sha256": "00", "content": {}}')
    assert cal_main(["gyro", "--sitl", "static", "--duration", "20", "--out", str(out)]) == 2
    assert "refused (checksum)" in capsys.readouterr().err
    assert cal_main(["gyro", "--sitl", "static", "--duration", "20", "--out", str(out), "--new"]) == 0
    assert load_calibration(out).gyro_bias_rad_s is not None


def test_mag_from_a_tlog(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # GIVEN the magcal flight recorded as a .tlog (RAW_IMU in mgauss, ArduPilot's stale mag repeats)
    from sitl.cli import main as sitl_main

    tlog = tmp_path / "magcal.tlog"
    assert (
        sitl_main(["--scenario", "magcal", "--seed", "1", "--tlog", str(tlog), "--speed", "0", "--quiet"])
        == 0
    )
    out = tmp_path / "cal.json"
    # WHEN calibrated from it, the field strength from the WMM at the SITL site
    rc = cal_main(
        [
            "mag",
            "--from",
            str(tlog),
            "--location=-35.3632621,149.1652374,584,2026.5",
            "--out",
            str(out),
            "--date",
            "2026-12-13",
        ]
    )
    assert rc == 0, capsys.readouterr().out
    # THEN the hard iron matches the truth within 2 % of the field
    run = sitl.simulate("magcal", seed=1)
    rec = load_calibration(out)
    assert rec.mag is not None
    err = np.linalg.norm(rec.mag.offset_gauss - run.truth.mag_hard_iron_gauss) / run.site.field_strength_gauss
    assert err < 0.02
    assert np.max(np.abs(rec.mag.soft_iron - run.truth.mag_soft_iron)) < 0.02


def test_stored_calibration_applied_at_run_time_from_the_imu_temperature(tmp_path: Path) -> None:
    # GIVEN a thermal calibration written by the CLI on the `thermal` run (seed 1)
    from mav_ahrs.calibration.apply import Corrector
    from mav_ahrs.calibration.thermal import block_means

    out = tmp_path / "cal.json"
    assert cal_main(["thermal", "--sitl", "thermal", "--out", str(out), "--date", "2026-12-13"]) == 0
    corr = Corrector.from_record(load_calibration(out))
    # WHEN the same IMU is run cooling 55 -> 25 degC and corrected sample by sample from its temperature
    run = sitl.simulate("thermal", seed=1, overrides={"temperature": {"knots": [[0, 55.0], [600, 25.0]]}})
    ref = run.truth.gyro_rad_s
    w = np.array(
        [
            corr.correct_gyro(g, T)
            for g, T in zip(run.imu.gyro_rad_s[::20], run.imu.temperature_c[::20], strict=True)
        ]
    )
    _, before = block_means(run.imu.t_s[::20], run.imu.gyro_rad_s[::20] - ref[::20], 10.0)
    _, after = block_means(run.imu.t_s[::20], w - ref[::20], 10.0)
    # THEN the residual bias is far smaller
    assert np.sqrt(np.mean(before**2)) > 5 * np.sqrt(np.mean(after**2))
    a = corr.correct_accel(run.imu.accel_m_s2, run.imu.temperature_c)
    _, ab = block_means(run.imu.t_s, run.imu.accel_m_s2 - run.truth.accel_m_s2, 10.0)
    _, aa = block_means(run.imu.t_s, a - run.truth.accel_m_s2, 10.0)
    assert np.sqrt(np.mean(ab**2)) > 2 * np.sqrt(np.mean(aa**2))
    assert np.array_equal(corr.correct_mag(np.ones(3)), np.ones(3))  # no mag section: unchanged
