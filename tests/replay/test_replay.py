"""Replay specs: every real log end to end, agreement with the autopilots' own estimators, SITL truth
gives the offline evaluation's figures, corrupt input is counted not fatal, the report renders."""

from __future__ import annotations

import math
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mav_ahrs.core.health import HealthFlags
from mav_ahrs.io.logs import detect_format
from mav_ahrs.io.logs.tlog import TlogReader
from mav_ahrs.replay.engine import ReplayOptions, ReplayResult, replay_log
from mav_ahrs.replay.metrics import find_row, format_table, sitl_metrics, summary_rows

REAL = Path(__file__).resolve().parents[3] / "shared/data/real"
needs_real = pytest.mark.skipif(
    not REAL.is_dir(), reason=f"real logs not present at {REAL} (shared/data/real)"
)
INTERVAL_S = 1.0 / 50.0

# file -> (format, records, skipped, references that must be found, inertial solution?)
EXPECTED = {
    "ardusub_bluerov2_small.tlog": (
        "tlog", 35916, 4,
        {"ATTITUDE", "AHRS2", "VFR_HUD.alt", "GLOBAL_POSITION_INT.alt", "GLOBAL_POSITION_INT.relative_alt"},
        False,
    ),
    "apm_copter_2013-10-13_18-50-10.tlog": (
        "tlog", 19359, 0, {"ATTITUDE", "VFR_HUD.alt", "GLOBAL_POSITION_INT.relative_alt"}, False,
    ),
    "pixhawk_copter33_log171.bin": (
        "bin", 91530, 0, {"ATT", "EKF1", "AHR2", "CTUN.Alt", "EKF1.PD", "BARO[0].Alt"}, True,
    ),
    "ardusub_bluerov2_small.BIN": (
        "bin", 7510, 0, {"ATT", "AHR2", "XKF1[0]", "XKQ[0]", "XKF1[0].PD", "CTUN.Alt"}, True,
    ),
    "px4_auav_x21_sample.ulg": ("ulg", 64599, 0, {"vehicle_attitude", "vehicle_local_position.z"}, True),
}  # fmt: skip

_cache: dict[str, ReplayResult] = {}


def replayed(name: str) -> ReplayResult:
    if name not in _cache:
        _cache[name] = replay_log(REAL / name, ReplayOptions())
    return _cache[name]


@needs_real
@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_real_log_replays_end_to_end(name: str) -> None:
    fmt, records, skipped, refs, inertial = EXPECTED[name]
    # GIVEN a real autopilot log WHEN it is replayed
    r = replayed(name)
    # THEN every record was read, the bad ones skipped and counted
    assert r.format == fmt == detect_format(REAL / name)
    assert r.stats.records == records
    assert r.stats.skipped == skipped
    # AND the autopilot's references were found automatically
    found = {s.name for s in r.references}
    assert refs <= found, f"missing {refs - found}"
    # AND the sparse-input verdict is the right one, said in plain words
    assert r.verdict.ok is inertial
    sol = r.solution
    if not inertial:
        assert "insufficient IMU rate" in r.verdict.reason and r.verdict.imu_rate_hz < 4.0
        assert sol.t_s.size == 0  # nothing printed as if it were valid
        return
    # AND the outputs are finite once aligned, with a unit quaternion
    aligned = (sol.flags & int(HealthFlags.ALIGNING)) == 0
    assert aligned.sum() > 100
    for a in (sol.quat_wxyz, sol.euler_rad, sol.altitude_relative_m, sol.sigma_rpy_rad):
        assert np.all(np.isfinite(a[aligned]))
    assert np.allclose(np.linalg.norm(sol.quat_wxyz[aligned], axis=1), 1.0, atol=1e-6)
    assert (sol.flags & int(HealthFlags.ATTITUDE_VALID) != 0).mean() > 0.8


@needs_real
def test_sparse_tlog_names_the_stream_and_rate() -> None:
    r = replayed("apm_copter_2013-10-13_18-50-10.tlog")
    assert r.stats.truncated_tail_bytes == 9  # the file ends inside a record
    assert "RAW_IMU[0]" in r.verdict.reason and "1.9 Hz" in r.verdict.reason
    imu = next(s for s in r.rates if s.name == "imu")
    assert imu.count == 791 and 1.5 < imu.rate_hz < 2.5


@needs_real
def test_pixhawk_bin_agrees_with_the_autopilot_ekf_before_the_crash() -> None:
    # GIVEN log171 (APM:Copter 3.3, Pixhawk, 50 Hz IMU), metrics over 0-227 s: before its flip and crash
    r = replay_log(REAL / "pixhawk_copter33_log171.bin", ReplayOptions(window_s=(0.0, 227.0)))
    rows = summary_rows(r, INTERVAL_S, (0.0, 227.0))
    print("\n" + format_table(rows, phases_too=True))
    roll, pitch, hdg = (find_row(rows, "EKF1", q) for q in ("roll", "pitch", "heading"))
    assert roll and pitch and hdg
    # THEN the first two IMUs are blended and the third, whose tilt reads 1.6 deg off, is left out
    assert any(n.startswith("IMU: IMU[0]+IMU[1] blended") and "IMU[2] reads 1.5" in n for n in r.notes)
    assert r.verdict.imu_source == "IMU[0]+IMU[1]"
    # AND every instant had both members (a blend note would name partial, late or non-finite ones)
    assert not any(n.startswith("IMU blend ") for n in r.notes)
    # AND roll and pitch agree with the autopilot's EKF1 within issue 11's 1.0 deg, our GNSS aid fed
    # by the log's GPS records, EKF1 with AHRS_TRIM added back (measured: roll RMSE 0.74 max 3.9,
    # pitch 0.92 / 4.7 deg). Before the horizontal accel bias froze in fast rotation it was 1.30 and
    # 0.94: the ACRO swings at 89-95 s taught x and y biases of 0.4 and -0.2 m/s^2 that stayed.
    assert roll.rmse < 1.0 and roll.max_abs < 5.0
    assert pitch.rmse < 1.0 and pitch.max_abs < 6.0
    # AND heading within these (measured: RMSE 7.7, max 21.5 deg at 142 s, 6.4 / 22.7 with IMU[0]
    # alone: the two disagree by up to 15 deg for tens of seconds, on the ground too, at 40-70 s)
    assert hdg.rmse < 9.0 and hdg.max_abs < 25.0
    # AND valid most of the time (measured 0.94 / 0.89): after the log's 2.0 s IMU gap in flight
    # the attitude is invalid until the gravity aid has agreed again for a second (issue 9), and in
    # ACRO at 99-105 s the heading re-confirms after a clipped sample (0.91 before the declination
    # state moved its compass innovations there)
    assert roll.coverage > 0.9 and hdg.coverage > 0.87
    # AND the height follows the barometric altitude the autopilot logged (measured RMSE 0.5 m)
    baro = find_row(rows, "BARO[0].Alt", "altitude")
    assert baro and baro.rmse < 1.0


@needs_real
def test_pixhawk_bin_without_gnss_agrees_with_the_autopilot_ekf() -> None:
    # GIVEN log171 replayed with our GNSS aid off (EKF1 still used the GPS)
    r = replay_log(
        REAL / "pixhawk_copter33_log171.bin",
        ReplayOptions(window_s=(0.0, 227.0), overrides=("estimator.enable_gnss_aid=false",)),
    )
    rows = summary_rows(r, INTERVAL_S, (0.0, 227.0))
    roll, pitch = (find_row(rows, "EKF1", q) for q in ("roll", "pitch"))
    assert roll and pitch
    # THEN roll and pitch are within issue 11's 1.5 deg of EKF1 (measured: 1.20 max 4.5, 1.29 / 3.9;
    # 1.94 and 1.30 before the accel-bias freeze), the drag and gravity aids carrying the tilt
    assert roll.rmse < 1.5 and roll.max_abs < 6.0
    assert pitch.rmse < 1.5 and pitch.max_abs < 6.0
    assert r.estimator_counters["accel_bias_frozen_steps"] > 0


@needs_real
def test_imu_blends_are_asked_for_by_label_and_checked() -> None:
    log = REAL / "pixhawk_copter33_log171.bin"
    # a blend the default would not choose is replayed when asked for, and one IMU replays alone
    r = replay_log(log, ReplayOptions(imu="IMU[0]+IMU[2]", window_s=(0.0, 30.0)))
    assert r.verdict.imu_source == "IMU[0]+IMU[2]" and any("blended, as asked" in n for n in r.notes)
    one = replay_log(log, ReplayOptions(imu="IMU[0]", window_s=(0.0, 30.0)))
    assert one.verdict.imu_source == "IMU[0]" and not any(n.startswith("IMU:") for n in one.notes)
    # a member the log lacks, or streams a tlog samples at instants of their own, are refused
    with pytest.raises(ValueError, match="not in the log"):
        replay_log(log, ReplayOptions(imu="IMU[0]+IMU[7]"))
    with pytest.raises(ValueError, match="sampled at the same instants"):
        replay_log(REAL / "ardusub_bluerov2_small.tlog", ReplayOptions(imu="RAW_IMU[0]+SCALED_IMU2"))


@needs_real
def test_px4_ulog_agrees_with_vehicle_attitude() -> None:
    r = replayed("px4_auav_x21_sample.ulg")
    rows = summary_rows(r, INTERVAL_S)
    print("\n" + format_table(rows, phases_too=False))
    roll, pitch, hdg = (find_row(rows, "vehicle_attitude", q) for q in ("roll", "pitch", "heading"))
    assert roll and pitch and hdg
    # measured: roll 0.13 / 1.21, pitch 0.08 / 0.59, heading 0.40 / 0.80 deg (RMSE / max); issue 11's
    # bound for this log is 0.3 deg. The vehicle is disarmed throughout: no rotor-drag aid.
    assert roll.rmse < 0.3 and roll.max_abs < 2.0
    assert pitch.rmse < 0.3 and pitch.max_abs < 1.5
    assert hdg.rmse < 1.0 and hdg.max_abs < 2.0
    # no baro in this log: altitude is never claimed valid
    assert not any(s.name == "baro" and s.count for s in r.rates)
    assert find_row(rows, "vehicle_local_position.z", "altitude").n == 0  # type: ignore[union-attr]


@needs_real
def test_ardusub_bin_imu_frame_matches_xkq_and_trim_is_explained() -> None:
    r = replayed("ardusub_bluerov2_small.BIN")
    rows = summary_rows(r, INTERVAL_S)
    xkq_roll, att_roll = find_row(rows, "XKQ[0]", "roll"), find_row(rows, "ATT", "roll")
    assert xkq_roll and att_roll
    assert xkq_roll.rmse < 0.3  # the EKF's own (untrimmed) quaternion
    # ATT is logged minus AHRS_TRIM_X = 1.54 deg (its bias against us was 1.54); with the trim added
    # back it agrees as XKQ does
    assert abs(att_roll.bias) < 0.3 and abs(att_roll.bias - xkq_roll.bias) < 0.05
    assert any("AHRS_TRIM_X/Y = 1.54 / 1.55" in n and "added back" in n for n in r.notes)


def test_sitl_tlog_replays_to_the_offline_evaluation_figures(tmp_path: Path) -> None:
    from mav_ahrs.replay.sitl_eval import params_for_site, run_scenario, score
    from sitl import simulate

    # GIVEN a SITL-written tlog with its truth file
    tlog = tmp_path / "maneuver.tlog"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl",
            "--scenario",
            "maneuver",
            "--duration",
            "60",
            "--tlog",
            str(tlog),
            "--quiet",
        ],
        check=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    # WHEN it is replayed, recording after every IMU sample
    r = replay_log(tlog, ReplayOptions(rate_hz=0))
    assert "truth" in {s.name for s in r.references} and "truth file" in r.site
    replayed_metrics = sitl_metrics(r, tmp_path / "maneuver.truth.csv")
    # AND the same scenario is evaluated offline, arrays straight into the estimator
    run = simulate("maneuver", seed=1, duration_s=60.0)
    offline = score(run, run_scenario(run, params_for_site(run)))
    print(f"\nreplay : {replayed_metrics}\noffline: {offline}")
    # THEN the figures agree (the tlog's RAW_IMU is quantised to mg / mrad/s / mgauss on the wire)
    assert replayed_metrics.time_to_valid_s == pytest.approx(offline.time_to_valid_s, abs=0.011)
    assert replayed_metrics.roll_pitch_rmse_deg == pytest.approx(offline.roll_pitch_rmse_deg, rel=0.05)
    assert replayed_metrics.heading_rmse_deg == pytest.approx(offline.heading_rmse_deg, rel=0.10)
    assert replayed_metrics.altitude_rmse_m == pytest.approx(offline.altitude_rmse_m, rel=0.05)
    assert replayed_metrics.consistency_2sigma == pytest.approx(offline.consistency_2sigma, abs=0.03)
    # AND our own summary table tells the same story
    rows = summary_rows(r, 0.005)
    truth_roll = find_row(rows, "truth", "roll")
    assert truth_roll and truth_roll.rmse < 2 * offline.roll_pitch_rmse_deg


@needs_real
def test_corrupt_tlog_is_counted_not_fatal(tmp_path: Path) -> None:
    # GIVEN a real tlog with 20 stretches of garbage and a torn tail
    data = bytearray((REAL / "apm_copter_2013-10-13_18-50-10.tlog").read_bytes())
    rng = random.Random(1)
    for _ in range(20):
        i = rng.randrange(len(data) - 40)
        data[i : i + 30] = bytes(rng.randrange(256) for _ in range(30))
    bad = tmp_path / "corrupt.tlog"
    bad.write_bytes(bytes(data[:-1234]))
    # WHEN it is read
    reader = TlogReader(bad)
    n = sum(1 for _ in reader)
    st = reader.stats
    # THEN the damage is skipped and counted, and the rest is read
    assert st.bad["bad_frame"] >= 10 and st.bytes_skipped > 300
    assert n > 0.98 * 19359
    # AND a replay of it still finishes with its references
    r = replay_log(bad)
    assert "ATTITUDE" in {s.name for s in r.references} and r.stats.skipped == st.skipped


@needs_real
def test_report_renders(tmp_path: Path) -> None:
    from mav_ahrs.replay.report import COMPARE_PLOT, PLOTS, write_all

    r = replayed("ardusub_bluerov2_small.BIN")
    rows = summary_rows(r, INTERVAL_S)
    files = write_all(r, rows, tmp_path, INTERVAL_S, None)
    page = files["report"].read_text()
    for name in PLOTS:
        png = tmp_path / name
        assert png.stat().st_size > 15_000, name  # a real picture, not an empty canvas
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f'src="{name}"' in page
    # AND no comparison plot without --compare (tests/replay/test_compare.py has it with peers)
    assert COMPARE_PLOT not in files and not (tmp_path / COMPARE_PLOT).exists()
    assert COMPARE_PLOT not in page
    assert "XKQ[0]" in page and "<table>" in page
    est = (tmp_path / "estimate.csv").read_text().splitlines()
    assert est[0].startswith("t_s,qw,qx,qy,qz,roll_deg") and len(est) > 500
    assert math.isfinite(float(est[-1].split(",")[5]))
    # AND with pyarrow installed (the test extra has it), the same table as Parquet
    pq = pytest.importorskip("pyarrow.parquet")
    table = pq.read_table(tmp_path / "estimate.parquet")
    assert table.num_rows == len(est) - 1 and table.column_names == est[0].split(",")
    assert table.column("roll_deg")[-1].as_py() == pytest.approx(float(est[-1].split(",")[5]))


@needs_real
def test_sparse_report_says_so(tmp_path: Path) -> None:
    from mav_ahrs.replay.report import write_all

    r = replayed("ardusub_bluerov2_small.tlog")
    page = write_all(r, summary_rows(r, INTERVAL_S), tmp_path, INTERVAL_S, None, plots=False)[
        "report"
    ].read_text()
    assert "No solution." in page and "insufficient IMU rate" in page and "2.0 Hz" in page


@needs_real
def test_dataflash_reader_counts_match_dfreader() -> None:
    from pymavlink import DFReader  # type: ignore[import-untyped]

    from mav_ahrs.io.logs.dataflash import DataflashReader

    for name in ("pixhawk_copter33_log171.bin", "ardusub_bluerov2_small.BIN"):
        ours = DataflashReader(REAL / name, wanted=())
        for _ in ours:  # only FMT records come out when nothing is wanted
            pass
        theirs = DFReader.DFReader_binary(str(REAL / name))
        assert ours.stats.records == theirs._count
        for t, n in ours.stats.by_type.items():
            assert theirs.counts[theirs.name_to_id[t]] == n, t


@needs_real
def test_cli_single_log_quiet(tmp_path: Path) -> None:
    from mav_ahrs.cli import main

    assert (
        main(
            [
                "replay",
                str(REAL / "ardusub_bluerov2_small.BIN"),
                "--out",
                str(tmp_path),
                "--quiet",
                "--no-plots",
            ]
        )
        == 0
    )
    out = tmp_path / "ardusub_bluerov2_small_BIN"
    assert (
        (out / "report.html").exists() and (out / "estimate.csv").exists() and (out / "summary.csv").exists()
    )


@needs_real
def test_realtime_rebroadcast_on_loopback_udp() -> None:
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped]

    from mav_ahrs.replay.fleet import Settings
    from mav_ahrs.replay.realtime import rebroadcast

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.05)
    port = rx.getsockname()[1]
    # GIVEN the ArduSub .BIN (23.7 s) re-broadcast at 40x
    t0 = __import__("time").monotonic()
    stats = rebroadcast(
        str(REAL / "ardusub_bluerov2_small.BIN"), f"127.0.0.1:{port}", 40.0, Settings(rate_hz=10)
    )
    wall = __import__("time").monotonic() - t0
    # THEN it is paced (about 0.6 s) and a ground station hears our attitude from component 200
    assert 0.4 < wall < 5.0 and stats.sent_estimates > 100
    parser = mavlink2.MAVLink(None)
    types: dict[str, int] = {}
    try:
        while True:
            for m in parser.parse_buffer(rx.recv(4096)) or []:
                types[m.get_type()] = types.get(m.get_type(), 0) + 1
                if m.get_type() == "ATTITUDE_QUATERNION":
                    assert m.get_srcComponent() == 200
    except TimeoutError:
        pass
    rx.close()
    assert types.get("ATTITUDE_QUATERNION", 0) > 100 and types.get("HEARTBEAT", 0) >= 1


def _with_fixes(tlog: Path, out: Path, fixes: list[tuple[float, float, float, float]]) -> None:
    """``tlog`` with the autopilot's GLOBAL_POSITION_INT added: (from t s, lat deg, lon deg, alt m), one
    a second from each start time until the next one's."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    sent = -math.inf
    with open(out, "wb") as fh:
        for wall_us, msg in TlogReader(tlog):
            fh.write(wall_us.to_bytes(8, "big") + bytes(msg.get_msgbuf()))
            t = msg.time_usec * 1e-6 if msg.get_type() == "RAW_IMU" else -math.inf
            now = [f for f in fixes if t >= f[0]]
            if now and t - sent >= 1.0:
                sent = t
                _, lat, lon, alt = now[-1]
                fix = mavlink2.MAVLink_global_position_int_message(
                    int(t * 1e3), int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), 0, 0, 0, 0, 0
                )
                fh.write((wall_us + 1).to_bytes(8, "big") + fix.pack(mav))


CANBERRA = (-35.3632, 149.1652, 584.0)
SYDNEY = (-33.8688, 151.2093, 50.0)  # ~250 km away: past the re-learning distance


@pytest.mark.parametrize(
    "case", ["raw", "calibrated", "late_fix", "fix_moves"], ids=["raw", "calibrated", "late_fix", "fix_moves"]
)
def test_service_stream_replayed_reproduces_its_live_outputs(tmp_path: Path, case: str) -> None:
    import dataclasses

    from mav_ahrs.calibration.mag import MagCalibration
    from mav_ahrs.calibration.store import CalibrationRecord, save_calibration
    from mav_ahrs.config import load_config
    from mav_ahrs.core.estimator import EstimatorOutput
    from mav_ahrs.core.wmm import decimal_year
    from mav_ahrs.io.logs.tlog import survey_tlog
    from mav_ahrs.service import Service

    # GIVEN the stream an autopilot sends (SITL, with jitter, drops and duplicates), recorded as a tlog
    tlog = tmp_path / "hover.tlog"
    subprocess.run(
        [sys.executable, "-m", "sitl", "--scenario", "hover", "--duration", "30", "--tlog", str(tlog),
         "--jitter-ms", "2", "--drop-prob", "0.01", "--dup-prob", "0.01", "--quiet"],
        check=True, cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    # (and, in one case, a calibration file: gyro rest bias and a hard/soft-iron model)
    cal_file = None
    if case == "calibrated":
        cal_file = tmp_path / "cal.json"
        soft = np.array([[1.02, 0.01, 0.0], [0.01, 0.98, 0.0], [0.0, 0.0, 1.0]])
        mag = MagCalibration(offset_gauss=np.array([0.05, -0.02, 0.01]), matrix=soft)
        save_calibration(
            cal_file, CalibrationRecord("imu0", "2026-12-13", mag=mag, gyro_bias_rad_s=(0.001, -0.002, 0.0))
        )
    # (in two, the autopilot's position: its first fix 12 s in, after alignment; or a first fix at 8 s
    # and, from 18 s on, one more than 50 km away: the site is learned again)
    fixes = {"late_fix": [(12.0, *CANBERRA)], "fix_moves": [(8.0, *CANBERRA), (18.0, *SYDNEY)]}.get(case)
    if fixes is not None:
        _with_fixes(tlog, tmp_path / "gps.tlog", fixes)
        tlog = tmp_path / "gps.tlog"
    # WHEN the replay runs it, recording at the service's attitude rate (the site, if any, from the
    # fixes as they come: the truth file's is not used)
    replay_out: list[EstimatorOutput] = []
    opts = ReplayOptions(
        rate_hz=50.0, calibration=None if cal_file is None else str(cal_file), truth=fixes is None
    )
    r = replay_log(tlog, opts, on_output=replay_out.append)
    assert r.params is not None and len(replay_out) > 1000
    assert (case == "calibrated") == any("calibration" in n for n in r.notes)
    # AND the live service is fed the same bytes, with the same estimator and ingest configuration
    # (with fixes: no site configured, and the receiver's clock the tlog's, for the date of the site)
    ingest = survey_tlog(tlog).ingest_config()
    params = r.params
    wall_s = next(iter(TlogReader(tlog)))[0] * 1e-6
    if fixes is not None:
        params = dataclasses.replace(
            params, latitude_deg=None, longitude_deg=None, altitude_m=None, decimal_year=decimal_year(wall_s)
        )
    cfg = dataclasses.replace(
        load_config(None, []), estimator=params, ingest=ingest,
        calibration_file=None if cal_file is None else str(cal_file),
    )  # fmt: skip
    live: list[EstimatorOutput] = []
    svc = Service(cfg, on_output=live.append)
    svc.pipeline.wall_clock = lambda: wall_s
    for _, msg in TlogReader(tlog):
        svc.feed_bytes(bytes(msg.get_msgbuf()))
    # THEN every replayed output equals the live output at the same sample, bit for bit
    by_time = {o.time_s: o for o in live}
    assert all(o.time_s in by_time for o in replay_out)
    for o in replay_out:
        s = by_time[o.time_s]
        assert (o.quaternion_wxyz, o.altitude_amsl_m, o.sigma_roll_rad, o.flags) == (
            s.quaternion_wxyz, s.altitude_amsl_m, s.sigma_roll_rad, s.flags,
        )  # fmt: skip
    if fixes is None:
        return
    # AND both learned the same site, by the same rule, when the fix came (and again past 50 km)
    site = fixes[-1][1:]
    for p in (r.params, svc.estimator.params):
        assert p.latitude_deg == pytest.approx(site[0], abs=1e-6)
        assert p.longitude_deg == pytest.approx(site[1], abs=1e-6)
    assert svc.stats.counters["site_learned"] == len(fixes)
    assert f"learned at {fixes[-1][0]:.0f}" in r.site
    assert any("re-learned" in n for n in r.notes) == (len(fixes) > 1)
    unknown = [bool(o.flags & HealthFlags.SITE_UNKNOWN) for o in replay_out]
    t = np.array([o.time_s for o in replay_out])
    assert all(unknown[i] for i in np.flatnonzero(t < fixes[0][0] - 0.1))
    assert not any(unknown[i] for i in np.flatnonzero(t > fixes[0][0] + 0.1))


@needs_real
def test_tlog_out_interleaves_our_estimate_with_the_original_stream(tmp_path: Path) -> None:
    from mav_ahrs.replay.fleet import Settings, replay_to_dir

    # GIVEN a real tlog is replayed with --tlog-out (it is sparse: no estimate, a plain copy)
    row = replay_to_dir(
        str(REAL / "ardusub_bluerov2_small.tlog"), str(tmp_path / "a"), Settings(plots=False, tlog_out=True)
    )
    assert row.status == "no solution"
    copy = TlogReader(tmp_path / "a" / "with_estimate.tlog")
    assert sum(1 for _ in copy) == 35912 and copy.stats.skipped == 0  # the 4 CRC failures are not copied
    # AND a SITL tlog (inertial): our ATTITUDE_QUATERNION from component 200 is inserted in time order
    tlog = tmp_path / "m.tlog"
    subprocess.run(
        [sys.executable, "-m", "sitl", "--scenario", "static", "--duration", "20", "--tlog", str(tlog),
         "--quiet"],
        check=True, cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    replay_to_dir(str(tlog), str(tmp_path / "b"), Settings(plots=False, tlog_out=True, rate_hz=10))
    walls, ours = [], 0
    for wall, msg in TlogReader(tmp_path / "b" / "with_estimate.tlog"):
        walls.append(wall)
        ours += msg.get_type() == "ATTITUDE_QUATERNION" and msg.get_srcComponent() == 200
    assert ours > 150 and walls == sorted(walls)


@needs_real
@pytest.mark.parametrize("name", ["ardusub_bluerov2_small.BIN", "px4_auav_x21_sample.ulg"])
def test_corrupt_bin_and_ulog_are_counted_not_fatal(tmp_path: Path, name: str) -> None:
    from mav_ahrs.replay.engine import iter_items

    # GIVEN an on-board log with garbage in the middle and a torn last record
    data = bytearray((REAL / name).read_bytes())
    mid = len(data) // 2
    data[mid : mid + 200] = bytes(random.Random(2).randrange(256) for _ in range(200))
    bad = tmp_path / ("corrupt" + Path(name).suffix)
    bad.write_bytes(bytes(data[:-7]))
    # WHEN it is read to the end
    items = sum(1 for _ in iter_items(bad))
    r = replay_log(bad)
    # THEN the garbage and the torn tail are counted, and the rest still replays
    st = r.stats
    assert st.bytes_skipped > 0 and st.bad["bad_frame"] >= 1
    assert st.truncated_tail_bytes > 0
    assert st.records > 0.95 * EXPECTED[name][1] and items > 0
    assert r.verdict.ok and r.solution.t_s.size > 100


@needs_real
@pytest.mark.parametrize("name", ["pixhawk_copter33_log171.bin", "px4_auav_x21_sample.ulg", "corrupt.tlog"])
def test_two_process_replay_gives_the_same_result_as_one(tmp_path: Path, name: str) -> None:
    # GIVEN a real log (for the tlog: the 2013 APM one with garbage in it and a torn tail)
    path = REAL / name
    if name == "corrupt.tlog":
        data = bytearray((REAL / "apm_copter_2013-10-13_18-50-10.tlog").read_bytes())
        data[5000:5040] = bytes(range(40))
        path = tmp_path / name
        path.write_bytes(bytes(data[:-777]))
    # WHEN it is replayed with the decoding in a child process, and all in this one
    two = replay_log(path, ReplayOptions(background=True))
    one = replay_log(path, ReplayOptions(background=False))
    # THEN everything read, counted and estimated is the same, to the bit
    assert two.stats.as_dict() == one.stats.as_dict() and two.stats.records > 1000
    assert two.reader_counters == one.reader_counters
    assert two.estimator_counters == one.estimator_counters
    assert two.notes == one.notes and two.site == one.site and two.verdict == one.verdict
    np.testing.assert_array_equal(two.solution.quat_wxyz, one.solution.quat_wxyz)
    assert two.rates == one.rates and two.rates[0].count > 0
    assert [s.name for s in two.references] == [s.name for s in one.references]
    for a, b in zip(two.references, one.references, strict=True):
        np.testing.assert_array_equal(a.values, b.values)


def test_reader_process_error_reaches_the_caller(tmp_path: Path) -> None:
    # GIVEN a file that the reader cannot open once the replay has started (a directory by that name)
    from mav_ahrs.replay.background import BackgroundSource

    missing = tmp_path / "gone.bin"
    # WHEN its items are read through the child process
    src = BackgroundSource(missing, "bin", None)
    # THEN the child's exception is raised here, not a silently empty replay
    with pytest.raises(Exception, match=r"gone\.bin|No such file"):
        list(src)


def test_stream_timing_matches_numpy_over_the_whole_stream_in_bounded_memory() -> None:
    from mav_ahrs.replay import timing as tm

    # GIVEN 300k stamps at a jittery 200 Hz with duplicates, dropouts and a reboot (time going back)
    rng = np.random.default_rng(3)
    steps = [0.005, 0.005, 0.0049, 0.0051, 0.0, 0.25]
    dt = rng.choice(steps, size=300_000, p=[0.6, 0.2, 0.08, 0.08, 0.02, 0.02])
    t = 100.0 + np.cumsum(np.round(dt * 1e6) / 1e6)
    t[200_000:] -= t[200_000] - 1.0  # reboot
    # WHEN they are fed one by one
    st = tm.StreamTiming(0.1, t0_s=float(t[0]))
    for x in t.tolist():
        st.add(x)
    st.finish()
    # THEN count, median, p99, gaps and the longest interval are numpy's over positive intervals
    d = np.diff(t)
    d = d[d > 0]
    assert st.count == t.size and st.intervals == d.size
    assert st.percentile_dt_s(50) == pytest.approx(np.median(d), abs=1e-6)
    assert st.percentile_dt_s(99) == pytest.approx(np.percentile(d, 99), abs=1e-6)
    assert st.gaps == int((d > 0.1).sum()) and st.gap_time_s == pytest.approx(d[d > 0.1].sum())
    assert st.max_dt_s == pytest.approx(d.max())
    # AND the per-second counts are a histogram of the stamps (the reboot's early ones fall before t0)
    counts, _ = st.per_second()
    h, _ = np.histogram(t - t[0], np.arange(0.0, counts.size + 1.0))
    np.testing.assert_array_equal(counts, h)
    # AND the state is a few tables, not the stamps
    assert len(st._dt_counts) < 20 and counts.size < 2000


def test_recorder_thins_in_place_to_every_other_row() -> None:
    import dataclasses

    from mav_ahrs.core.estimator import Estimator
    from mav_ahrs.core.params import EstimatorParams
    from mav_ahrs.replay.series import SolutionRecorder

    # GIVEN a recorder bounded to 1000 rows, fed 3001 outputs (after every sample: rate 0)
    base = Estimator(EstimatorParams()).output()
    rec = SolutionRecorder(0.0, max_rows=1000)
    expected: list[float] = []
    for i in range(3001):
        t = i * 0.01
        rec.record(dataclasses.replace(base, time_s=t, altitude_amsl_m=float(i)))
        expected.append(t)
        if len(expected) > 1000:  # the rule: past the bound, every other row is dropped
            expected = expected[::2]
    # THEN the kept rows are exactly the rule's, each row intact
    sol = rec.solution()
    np.testing.assert_array_equal(sol.t_s, expected)
    np.testing.assert_array_equal(sol.altitude_amsl_m, np.rint(np.array(expected) / 0.01))
    # (recording interval: from "every sample" to the kept spacing, 0.02 s, then doubled four times)
    assert rec.decimations == 5 and rec.interval == pytest.approx(0.02 * 2**4)


def test_samples_pickle_every_field() -> None:
    import dataclasses
    import pickle

    from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample

    # GIVEN one of each sample with no field at its default
    for sample in (
        ImuSample(1.5, (0.1, 0.2, 0.3), (1.0, 2.0, -9.8), 31.25, "RAW_IMU[1]"),
        MagSample(2.5, (0.2, 0.0, 0.4), "MAG[1]"),
        BaroSample(3.5, 99_000.0, 29.5, "BARO[1]"),
    ):
        # THEN its positional pickle names every field (a new field must be added to __reduce__)
        assert len(sample.__reduce__()[1]) == len(dataclasses.fields(sample))
        assert pickle.loads(pickle.dumps(sample)) == sample


def test_a_fix_after_the_survey_is_learned_on_the_way(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from mav_ahrs.replay.engine import load_truth

    # GIVEN a SITL tlog (no GNSS) into which the autopilot's GLOBAL_POSITION_INT starts at 70 s,
    # after the survey's first minute (the truth file is not used for the site)
    tlog = tmp_path / "m.tlog"
    subprocess.run(
        [sys.executable, "-m", "sitl", "--scenario", "maneuver", "--duration", "90", "--tlog", str(tlog),
         "--quiet"],
        check=True, cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    att, _, site = load_truth(tmp_path / "m.truth.csv")
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    late = tmp_path / "late.tlog"
    sent = -math.inf
    with open(late, "wb") as fh:
        for wall_us, msg in TlogReader(tlog):
            fh.write(wall_us.to_bytes(8, "big") + bytes(msg.get_msgbuf()))
            t = msg.time_usec * 1e-6 if msg.get_type() == "RAW_IMU" else -math.inf
            if t > 70.0 and t - sent >= 1.0:
                sent = t
                fix = mavlink2.MAVLink_global_position_int_message(
                    int(t * 1e3), int(site[0] * 1e7), int(site[1] * 1e7), int(site[2] * 1e3), 0, 0, 0, 0, 0
                )
                fh.write((wall_us + 1).to_bytes(8, "big") + fix.pack(mav))
    # WHEN it is replayed
    r = replay_log(late, ReplayOptions(truth=False))
    # THEN the site is learned at the first fix, as the live service learns it
    assert "learned at 70" in r.site and r.params is not None
    assert r.params.latitude_deg == pytest.approx(site[0], abs=1e-6)
    sol = r.solution
    yaw_truth = np.interp(sol.t_s, att.t_s, np.unwrap(att.values[:, 2]))
    err = np.abs(np.degrees(np.angle(np.exp(1j * (sol.euler_rad[:, 2] - yaw_truth)))))
    before, after = (sol.t_s > 40) & (sol.t_s < 69), sol.t_s > 80
    magnetic = (sol.flags & int(HealthFlags.HEADING_MAGNETIC)) != 0
    # AND the heading goes from magnetic (off by the ~12 deg declination there) to true north
    assert magnetic[before].all() and not magnetic[after].any()
    print(f"\nheading error: {err[before].mean():.2f} deg before, {err[after].mean():.2f} after the fix")
    assert err[before].mean() > 8.0 and err[after].mean() < 2.0


@needs_real
def test_two_process_replay_with_other_threads_running_spawns_and_agrees() -> None:
    import threading

    # GIVEN another thread alive in this process (forking now could inherit a held lock)
    stop = threading.Event()
    t = threading.Thread(target=stop.wait, daemon=True)
    t.start()
    try:
        # WHEN a log is replayed with the background reader (spawned, not forked)
        two = replay_log(REAL / "px4_auav_x21_sample.ulg", ReplayOptions(background=True))
    finally:
        stop.set()
        t.join()
    # THEN it gives what the one-process replay gives
    one = replay_log(REAL / "px4_auav_x21_sample.ulg", ReplayOptions(background=False))
    np.testing.assert_array_equal(two.solution.quat_wxyz, one.solution.quat_wxyz)
    assert two.stats.as_dict() == one.stats.as_dict()
