"""``mav-ahrs replay LOG --compare vqf,fusion``: the peers' frame conversion on a stationary segment of a
real ArduPilot SITL log, the comparison table and plot. Skipped when shared/ is absent."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import MAV_AHRS
from test_ardupilot_logs import cut_tlog

from mav_ahrs.replay.ardupilot import ARDUPILOT_DIR, ardupilot_log
from mav_ahrs.replay.compare import compare_rows, euler_at, parse_compare
from mav_ahrs.replay.engine import ReplayOptions, replay_log

pytestmark = pytest.mark.skipif(
    not (ARDUPILOT_DIR / "cruise.tlog.xz").exists(), reason=f"{ARDUPILOT_DIR} not present (shared/)"
)


@pytest.fixture(scope="module")
def still_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # cruise: on the ground, level, heading 90 deg true, a clean compass, until arming at 48 s
    return cut_tlog(ardupilot_log("cruise"), tmp_path_factory.mktemp("cmp") / "still.tlog", 45.0)


def test_parse_compare() -> None:
    assert parse_compare("vqf, fusion,vqf") == ("vqf", "fusion")
    assert parse_compare(None) == ()
    with pytest.raises(ValueError, match=r"unknown filter.*madgwick"):
        parse_compare("vqf,madgwick")


@pytest.mark.parametrize("name", ["vqf", "fusion"])
def test_peer_converges_to_a_tilted_attitude_from_level(name: str) -> None:
    # A sensor held still at roll 30, pitch -10 (FRD specific force = minus gravity in the body)
    from mav_ahrs.replay.compare import Peers

    phi, th = math.radians(30.0), math.radians(-10.0)
    gravity_body = 9.80665 * np.array(
        [-math.sin(th), math.sin(phi) * math.cos(th), math.cos(phi) * math.cos(th)]
    )
    mag_body = np.array([0.2, 0.0, 0.45])  # any; heading is not checked here
    peers = Peers([name], 0.005, 0.0)
    peers.mag(mag_body)
    for k in range(6000):  # 30 s
        peers.imu(k * 0.005, (0.0, 0.0, 0.0), tuple(-gravity_body))
    e = np.degrees(peers.series()[name].euler_rad[-1])
    assert e[0] == pytest.approx(30.0, abs=0.5) and e[1] == pytest.approx(-10.0, abs=0.5), e


def test_peer_frames_agree_with_ours_when_still(still_log: Path) -> None:
    res = replay_log(still_log, ReplayOptions(compare=("vqf", "fusion")))
    assert set(res.peers) == {"vqf", "fusion"}
    sol = res.solution
    truth = next(s for s in res.references if s.name == "SIM_STATE")
    for name, peer in res.peers.items():
        q = peer.quat_wxyz
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
        # from 20 s on (both settled), the same samples: roll / pitch within 1 deg of ours
        at = sol.t_s[(sol.t_s > 20.0) & (sol.t_s < 44.0)]
        theirs, ok = euler_at(peer.t_s, peer.euler_rad, at, 0.2)
        ours, ok2 = euler_at(sol.t_s, sol.euler_rad, at, 0.2)
        assert ok.all() and ok2.all() and at.size > 500
        d = theirs - ours
        d[:, 2] = (d[:, 2] + 180.0) % 360.0 - 180.0
        assert np.abs(d[:, :2]).max() < 1.0, name
        # and the heading (declination added) is the true heading: 90 deg on this ground, not 180 or -90
        tr, _ok3 = euler_at(truth.t_s, truth.values, at, 0.2)
        herr = (theirs[:, 2] - tr[:, 2] + 180.0) % 360.0 - 180.0
        assert np.abs(herr).max() < 5.0, (name, float(np.abs(herr).max()))
        assert abs(tr[0, 2] - 90.0) < 2.0


def test_compare_rows_and_cli_outputs(still_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run(
        [MAV_AHRS, "replay", str(still_log), "--out", str(out), "--compare", "vqf,fusion", "--rate", "25"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "estimator              vs reference" in proc.stdout
    d = out / "still_tlog"
    assert (d / "compare.png").stat().st_size > 10_000
    summary = json.loads((d / "summary.json").read_text())
    rows = summary["compare"]
    ests = {(r["estimator"], r["reference"]) for r in rows}
    for e in ("mav-ahrs", "vqf", "fusion", "ATTITUDE"):
        assert (e, "SIM_STATE") in ests
    assert ("ATTITUDE_QUATERNION", "SIM_STATE") not in ests  # the same EKF once
    for r in rows:
        assert r["n"] > 0 and all(math.isfinite(r[k]) for k in ("roll_rmse_deg", "pitch_rmse_deg"))
    assert "Beside the open filters" in (d / "report.html").read_text()
    # A bad name is refused with a one-line error, not a traceback
    bad = subprocess.run(
        [MAV_AHRS, "replay", str(still_log), "--out", str(out), "--compare", "ekf9"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert bad.returncode == 2 and "unknown filter" in bad.stderr and "Traceback" not in bad.stderr


def test_no_compare_no_peer_rows(still_log: Path) -> None:
    res = replay_log(still_log, ReplayOptions(rate_hz=10.0))
    assert res.peers == {}
    assert {r.estimator for r in compare_rows(res, {})} == {"mav-ahrs", "ATTITUDE"}
