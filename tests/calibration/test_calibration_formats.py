"""``mav-ahrs calibrate`` reads every format replay reads, through replay's readers (issue #12), and a
failed fit names its real reasons."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import MAV_AHRS

from mav_ahrs.calibration import mag as magmod

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="shared real logs not present")


def _calibrate(*args: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [MAV_AHRS, "calibrate", *args, "--out", str(tmp_path / "cal.json"), "--new"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


@needs_real
def test_mag_from_a_dataflash_bin_reads_its_compass(tmp_path: Path) -> None:
    proc = _calibrate("mag", "--from", str(REAL / "pixhawk_copter33_log171.bin"), tmp_path=tmp_path)
    assert "no magnetometer samples" not in proc.stderr
    assert "(bin: IMU[0] " in proc.stdout and "MAG[0] 2384)" in proc.stdout, proc.stdout  # as replay reads
    assert "magnetometer ellipsoid fit: 2384 samples" in proc.stdout
    # A flight does not tumble through every orientation: an honest FAIL, for that reason.
    assert proc.returncode == 1 and "poor coverage" in proc.stdout, proc.stdout
    assert not (tmp_path / "cal.json").exists()


@needs_real
def test_accel_from_the_ardusub_bin_names_the_missing_poses(tmp_path: Path) -> None:
    proc = _calibrate("accel", "--from", str(REAL / "ardusub_bluerov2_small.BIN"), tmp_path=tmp_path)
    assert proc.returncode == 1, proc.stderr
    assert "1/6 poses" in proc.stdout and "missing pose(s) +X, -X, +Y, -Y, +Z" in proc.stdout, proc.stdout


@needs_real
def test_a_stream_the_log_lacks_is_refused_with_the_list(tmp_path: Path) -> None:
    log = str(REAL / "pixhawk_copter33_log171.bin")
    proc = _calibrate("mag", "--from", log, "--mag", "MAG[7]", tmp_path=tmp_path)
    assert proc.returncode == 2
    assert "no magnetometer stream 'MAG[7]' in the log (it has: MAG[0], MAG[1], MAG[2])" in proc.stderr
    other = _calibrate("mag", "--from", log, "--mag", "MAG[1]", tmp_path=tmp_path)
    assert "MAG[1] " in other.stdout, other.stdout


def test_enough_coverage_is_not_given_as_a_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fit that fails for another reason must not list '24/30 sectors (need 24)' as one."""
    rng = np.random.default_rng(1)
    v = rng.normal(size=(3000, 3))
    sphere = 0.5 * v / np.linalg.norm(v, axis=1, keepdims=True)
    monkeypatch.setattr(magmod, "_algebraic_fit", lambda u: None)  # as degenerate data would
    rep = magmod.fit_mag(sphere, 0.5)
    assert not rep.passed and rep.sectors_hit == 30
    assert not any("coverage" in r for r in rep.reasons), rep.reasons
    assert any("ellipsoid" in r for r in rep.reasons)
    assert magmod._sectors_needed(magmod.MagAcceptance()) == 24  # 0.8 of 30, not 25 from rounding
