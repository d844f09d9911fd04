"""ArduPilot SITL development tlogs (../shared/data/ardupilot-sitl): stream choice, HIGHRES_IMU mag
units, held values, loud all-rejected sensors, and the SIM_STATE scoring of scripts/evaluate.py.

Real files only: the logs themselves, and short cuts of them (records copied as they are, or with a
HIGHRES_IMU stream added the way ArduPilot 4.7-dev sends it). Skipped when shared/ is absent.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.io.held import HeldTracker
from mav_ahrs.io.logs.tlog import TlogReader, survey_tlog
from mav_ahrs.io.mavlink.decode import Ingest, IngestConfig
from mav_ahrs.io.samples import BaroSample, MagSample
from mav_ahrs.replay.ardupilot import ARDUPILOT_DIR, ardupilot_log
from mav_ahrs.replay.engine import ReplayOptions, replay_log
from mav_ahrs.replay.truth import (
    TruthCollector,
    euler_to_quat_array,
    rotation_angle_rad,
    score_ekf,
    tilt_angle_rad,
)

pytestmark = pytest.mark.skipif(
    not (ARDUPILOT_DIR / "compass.tlog.xz").exists(), reason=f"{ARDUPILOT_DIR} not present (shared/)"
)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("ardupilot")


def cut_tlog(
    src: Path,
    dst: Path,
    t_end_s: float,
    extra: Callable[[Any, mavlink2.MAVLink], list[Any]] | None = None,
    drop: frozenset[str] = frozenset(),
    component: int = 1,
    keep: Callable[[Any], bool] | None = None,
) -> Path:
    """The first ``t_end_s`` seconds (autopilot time) of a tlog, records as they were but for the
    ``drop`` types and those ``keep(msg)`` refuses; ``extra(msg)`` may add messages after each one
    (same wall stamp), sent from ``component`` of system 1."""
    codec = mavlink2.MAVLink(None, srcSystem=1, srcComponent=component)
    with open(dst, "wb") as out:
        for wall_us, msg in TlogReader(src):
            t = getattr(msg, "time_boot_ms", None)
            if t is not None and t * 1e-3 > t_end_s:
                break
            if msg.get_type() not in drop and (keep is None or keep(msg)):
                out.write(wall_us.to_bytes(8, "big") + bytes(msg.get_msgbuf()))
            for m in extra(msg, codec) if extra else ():
                out.write(wall_us.to_bytes(8, "big") + bytes(m.pack(codec)))
    return dst


def with_highres(msg: Any, codec: mavlink2.MAVLink) -> list[Any]:
    """A 100 Hz HIGHRES_IMU beside RAW_IMU, its mag 1e6x the spec's gauss (ArduPilot 4.7-dev)."""
    if msg.get_type() != "RAW_IMU" or (msg.time_usec // 5000) % 2:
        return []
    g = 9.80665e-3
    return [
        mavlink2.MAVLink_highres_imu_message(
            msg.time_usec,
            msg.xacc * g,
            msg.yacc * g,
            msg.zacc * g,
            msg.xgyro * 1e-3,
            msg.ygyro * 1e-3,
            msg.zgyro * 1e-3,
            msg.xmag * 1e3,
            msg.ymag * 1e3,
            msg.zmag * 1e3,
            1013.0,
            0.0,
            0.0,
            25.0,
            0x1FFF,
            0,
        )
    ]


# ---------------------------------------------------------------------------- streams
@pytest.mark.parametrize("name", ["cruise", "compass", "vibe", "plane"])
def test_survey_picks_raw_imu_with_its_mag(name: str) -> None:
    sv = survey_tlog(ardupilot_log(name), imu_span_s=5.0, wait_for_fix=False)
    cfg = sv.ingest_config()
    assert (cfg.imu_message, cfg.imu_instance) == ("RAW_IMU", 0)
    assert cfg.effective_mag_message == "RAW_IMU" and cfg.baro_message == "SCALED_PRESSURE"
    assert sv.autopilot == 3  # MAV_AUTOPILOT_ARDUPILOTMEGA


def test_raw_imu_with_mag_outranks_highres_and_highres_mag_unit_is_detected(cache: Path) -> None:
    # GIVEN RAW_IMU at 200 Hz with mag and HIGHRES_IMU at 100 Hz whose mag is 1e6x too large
    log = cut_tlog(ardupilot_log("cruise"), cache / "highres.tlog", 40.0, with_highres)
    sv = survey_tlog(log, imu_span_s=5.0, wait_for_fix=False)
    assert sv.counts["HIGHRES_IMU[0]"] > 0 and sv.nonzero_mag["HIGHRES_IMU[0]"] > 0
    # THEN the raw stream with the mag at the highest rate wins
    assert sv.imu_ranking()[:2] == ["RAW_IMU[0]", "HIGHRES_IMU[0]"]
    res = replay_log(log, ReplayOptions(rate_hz=10.0))
    assert res.streams["imu"] == "RAW_IMU[0]" and res.streams["mag"] == "RAW_IMU[0]"
    # AND the HIGHRES_IMU stream, asked for by name, is accepted and its mag converted, not rejected
    res = replay_log(log, ReplayOptions(rate_hz=10.0, imu="HIGHRES_IMU[0]", mag="HIGHRES_IMU"))
    assert res.streams == {"imu": "HIGHRES_IMU[0]", "mag": "HIGHRES_IMU[0]", "baro": "SCALED_PRESSURE"}
    mag = next(r for r in res.rates if r.name == "mag")
    # (the first few messages after boot carry an all-zero field: no compass yet, counted)
    assert mag.count > 1000 and res.reader_counters.get("mag_unit_suspect", 0) < 0.01 * mag.count
    assert res.reader_counters["mag_unit_rescaled"] == mag.count
    assert not res.warnings


def test_highres_mag_unit_from_magnitude_and_autopilot() -> None:
    codec = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def hr(mag: tuple[float, float, float], t_us: int) -> Any:
        m = mavlink2.MAVLink_highres_imu_message(
            t_us, 0, 0, -9.8, 0, 0, 0, *mag, 1013.0, 0, 0, 25.0, 0x1FFF, 0
        )
        return codec.decode(bytearray(m.pack(codec)))

    hb = codec.decode(bytearray(mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3).pack(codec)))
    for unit, scale in ((1.0, 1.0), (1e-3, 1e3), (1e-6, 1e6)):
        ing = Ingest(IngestConfig(imu_message="HIGHRES_IMU"))
        ing.feed(hb)
        out = [s for s in ing.feed(hr((0.2 * scale, 0.0, 0.45 * scale), 1000)) if isinstance(s, MagSample)]
        assert len(out) == 1, unit
        assert math.isclose(out[0].field_gauss[2], 0.45, rel_tol=1e-6)
        assert ing.counters["mag_unit_rescaled"] == (0 if unit == 1.0 else 1)
    # A configured unit is obeyed: the spec's gauss makes a 1e6x field a unit error, counted.
    ing = Ingest(IngestConfig(imu_message="HIGHRES_IMU", highres_mag_unit_gauss=1.0))
    assert not [s for s in ing.feed(hr((2e5, 0.0, 4.5e5), 1000)) if isinstance(s, MagSample)]
    assert ing.counters["mag_unit_suspect"] == 1


def test_every_stream_of_the_log_is_accepted_by_label_and_a_missing_one_is_named(cache: Path) -> None:
    log = cut_tlog(ardupilot_log("cruise"), cache / "cruise40.tlog", 40.0)
    res = replay_log(
        log, ReplayOptions(rate_hz=10.0, imu="RAW_IMU[0]", mag="RAW_IMU[0]", baro="SCALED_PRESSURE")
    )
    assert res.streams == {"imu": "RAW_IMU[0]", "mag": "RAW_IMU[0]", "baro": "SCALED_PRESSURE"}
    with pytest.raises(ValueError, match=r"'RAW_IMU\[1\]' is not in the log \(it has RAW_IMU\[0\]\)"):
        replay_log(log, ReplayOptions(imu="RAW_IMU[1]"))
    with pytest.raises(ValueError, match=r"SCALED_PRESSURE2.*it has SCALED_PRESSURE"):
        replay_log(log, ReplayOptions(baro="SCALED_PRESSURE2"))


def test_a_sensor_rejected_throughout_is_a_loud_named_fault(cache: Path, tmp_path: Path) -> None:
    from mav_ahrs.replay.fleet import Settings, replay_to_dir

    log = cut_tlog(ardupilot_log("cruise"), cache / "cruise40b.tlog", 40.0)
    # WHEN the RAW_IMU mag scale is wrong by 1000x: ingest's unit check refuses every sample
    settings = Settings(rate_hz=10.0, plots=False, overrides=("ingest.raw_imu_mag_lsb_gauss=1.0",))
    row = replay_to_dir(str(log), str(tmp_path), settings)
    assert row.status == "ok"
    text = "\n".join(row.console)
    assert "WARNING    magnetometer: every sample rejected (RAW_IMU[0]: mag_unit_suspect" in text
    assert "input      mag  NONE USED (see WARNING)" in text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["sensor_faults"]["MAG_ALL_REJECTED"] >= 30  # one per reading (repeats are not readings)
    assert any("magnetometer" in w for w in summary["warnings"])
    with sqlite3.connect(tmp_path / "faults.sqlite") as db:
        names = [r[0] for r in db.execute("SELECT name FROM fault_events")]
    assert names == ["MAG_ALL_REJECTED"]
    # AND with the right scale there is no such fault (and no stale faults.sqlite left behind)
    row = replay_to_dir(str(log), str(tmp_path), Settings(rate_hz=10.0, plots=False))
    assert "every sample rejected" not in "\n".join(row.console)
    assert not (tmp_path / "faults.sqlite").exists()


# ---------------------------------------------------------------------------- held values
def test_held_tracker_keeps_the_true_rate_and_genuine_unchanged_readings() -> None:
    # A 10 Hz sensor in a 50 Hz carrier; it reads the same value for 3 s in the middle (still).
    tr = HeldTracker()
    emitted: list[tuple[float, bool]] = []
    for k in range(500):  # 10 s at 50 Hz
        t = k * 0.02
        upd = k // 5
        value = (1.0 if 100 <= k < 250 else float(upd),)
        emit, held = tr.update(value, t)
        if emit:
            emitted.append((t, held))
    assert tr.interval_s == pytest.approx(0.1)
    assert tr.rate_hz == pytest.approx(10.0)
    n_held = sum(h for _, h in emitted)
    assert 15 <= n_held <= 21  # the 3 s still hold: genuine readings at ~1 per 0.15 s, not 150 repeats
    gaps = np.diff([t for t, _ in emitted])
    assert gaps.max() <= 0.16 + 1e-9
    assert len(emitted) <= 10 * 10 + 1  # never more than the sensor's own rate


def test_held_baro_and_mag_on_the_real_log() -> None:
    log = ardupilot_log("compass")
    cfg = survey_tlog(log, imu_span_s=5.0, wait_for_fix=False).ingest_config()
    ing = Ingest(cfg)
    baro: list[BaroSample] = []
    mag: list[MagSample] = []
    for _, msg in TlogReader(log):
        for s in ing.feed(msg):
            if isinstance(s, BaroSample):
                baro.append(s)
            elif isinstance(s, MagSample):
                mag.append(s)
    tb = np.array([s.t_s for s in baro])
    span = tb[-1] - tb[0]
    # Issue 11: gaps up to 5 s before (genuine unchanged readings dropped); now none over 0.2 s
    assert np.diff(tb).max() < 0.2
    assert len(baro) <= 10.5 * span  # the SITL baro's true 10 Hz: repeats are not counted
    assert baro[-1].rate_hz == pytest.approx(10.0, rel=0.05) and any(s.held for s in baro)
    assert mag[-1].rate_hz == pytest.approx(10.0, rel=0.05)
    assert np.diff([s.t_s for s in mag]).max() < 1.05
    assert ing.counters["baro_stale"] > 3 * len(baro)  # the 50 Hz repeats are still dropped


# ---------------------------------------------------------------------------- scoring
def test_geometry() -> None:
    e = np.radians([[10.0, -5.0, 30.0], [0.0, 0.0, 0.0], [20.0, 30.0, -170.0]])
    q = euler_to_quat_array(e)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    # a pure yaw error: no tilt, all of it in the rotation angle
    e2 = e.copy()
    e2[:, 2] += np.radians(7.0)
    q2 = euler_to_quat_array(e2)
    assert np.allclose(np.degrees(tilt_angle_rad(q, q2)), 0.0, atol=1e-9)
    assert np.allclose(np.degrees(rotation_angle_rad(q, q2)), 7.0)
    # a roll error of 3 deg when level is a tilt error of 3 deg, sign-invariant quaternions
    e3 = e.copy()
    e3[1, 0] += np.radians(3.0)
    assert np.degrees(tilt_angle_rad(q, euler_to_quat_array(e3)))[1] == pytest.approx(3.0)
    assert np.degrees(rotation_angle_rad(-q, euler_to_quat_array(e3)))[1] == pytest.approx(3.0)


def test_truth_pairing_and_ekf3_figures_match_the_data_readme() -> None:
    # The README's checks (EKF3 minus truth, armed segment): compass roll 0.21, pitch 0.34, yaw 26.7 deg
    # over 9249 pairs, all within 12 ms. Ours are scored the same way, so this checks the scorer.
    col = TruthCollector()
    for wall_us, msg in TlogReader(ardupilot_log("compass")):
        col.on_message(wall_us, msg)
    truth = col.finish()
    assert truth.pairs_dropped == 0 and truth.mav_type == 2 and truth.autopilot == 3
    assert truth.armed_s is not None
    assert truth.armed_s[0] == pytest.approx(48.3, abs=1.1) and truth.armed_s[1] == pytest.approx(
        233.3, abs=1.1
    )
    sc = score_ekf(truth, "compass")
    assert abs(sc.n - 9249) <= 60
    assert sc.roll_rmse_deg == pytest.approx(0.21, abs=0.02)
    assert sc.pitch_rmse_deg == pytest.approx(0.34, abs=0.02)
    assert sc.yaw_rmse_deg == pytest.approx(26.7, abs=0.3)
    assert sc.tilt_rmse_deg < math.hypot(sc.roll_rmse_deg, sc.pitch_rmse_deg) + 0.01
    assert sc.yaw_rmse_after60_deg < 2.7  # EKF3 is within 2.7 deg after its 59 s reset


def test_evaluate_ardupilot_row_for_one_log() -> None:
    from mav_ahrs.replay.ardupilot import (
        NO_GNSS_LABEL,
        ardupilot_target_lines,
        evaluate_ardupilot,
        format_ardupilot_table,
    )

    rows = evaluate_ardupilot("compass", label="t")
    ours, ekf = rows
    assert ours.estimator == "mav-ahrs" and ekf.estimator.startswith("EKF3")
    assert ours.n == ekf.n or abs(ours.n - ekf.n) < 10
    for v in (
        ours.total_rmse_deg,
        ours.tilt_rmse_deg,
        ours.nees,
        ours.altitude_rmse_m,
        ours.isa_altitude_rmse_m,
    ):
        assert math.isfinite(v) and v >= 0
    assert ours.tilt_rmse_deg <= ours.total_rmse_deg + 1e-9
    assert all(0.0 <= f <= 1.0 for f in ours.within_2sigma)
    assert ours.isa_altitude_rmse_m < 0.2  # a noise-free SITL baro: the plain conversion is near truth
    table = format_ardupilot_table(rows)
    assert "compass mav-ahrs" in table.replace("  ", " ") or "compass" in table
    lines = ardupilot_target_lines(rows)
    assert any("<= EKF3's" in ln for ln in lines) and not any("GNSS aid off" in ln for ln in lines)
    assert all(("met" in ln) for ln in lines[1:])
    # a no-GNSS row is held to the GNSS-off targets instead of EKF3's figure
    off = ardupilot_target_lines([dataclasses.replace(ours, label=NO_GNSS_LABEL), ekf])
    assert any("heading RMSE deg after 60 s armed" in ln for ln in off)
    assert not any("EKF3" in ln for ln in off)
    # AND accuracy (measured: total 19.7 against EKF3's 26.7, tilt 0.58, yaw after 60 s armed 1.8 deg)
    assert ours.total_rmse_deg < ekf.total_rmse_deg
    assert ours.tilt_rmse_deg < 0.8 and ours.yaw_rmse_after60_deg < 3.0


def test_plane_turns_with_the_learned_gnss_and_compass_lags() -> None:
    # GIVEN ArduPlane's 37 deg-bank loiters, GPS_RAW_INT 0.17-0.30 s and the compass 0.1 s behind
    # their stamps. WHEN replayed with default options: THEN the lags learned from the data keep the
    # heading (measured: total 0.63, yaw 0.59 deg, 99 % within 2 sigma; earlier 3.66 and 9 % with a
    # fixed 0.1 s GNSS lag and no compass lag, and 0.93 and 85 % when the baro was taken as of its
    # filter step's time without its latency)
    from mav_ahrs.replay.ardupilot import evaluate_ardupilot

    ours, _ekf = evaluate_ardupilot("plane")
    assert ours.total_rmse_deg < 1.0 and ours.tilt_rmse_deg < 0.4
    assert min(ours.within_2sigma) > 0.9


def test_copter_without_gnss_holds_tilt_by_rotor_drag() -> None:
    # GIVEN the cruise log's 40 m orbits at 10-12 m/s (20 deg of bank for a minute at a time) and
    # WHEN replayed with the GNSS aid off: THEN the rotor-drag aid keeps the tilt (measured: tilt
    # 0.32, heading 1.09 deg, roll within 2 sigma 1.00; 0.46 with a drag that does not grow with the
    # thrust, 5.5 and 4.7 deg without the drag aid, the gravity aid reading the orbit's centripetal
    # acceleration as tilt; roll 2 sigma 0.88 while the drag offset was learned at speed too)
    from mav_ahrs.replay.ardupilot import evaluate_ardupilot

    ours, _ = evaluate_ardupilot("cruise", overrides=("estimator.enable_gnss_aid=false",))
    assert ours.tilt_rmse_deg < 0.42 and ours.yaw_rmse_deg < 2.0
    assert min(ours.within_2sigma) > 0.92


def test_copter_without_gnss_lifts_off_into_the_wind() -> None:
    # GIVEN the vibe log: a 7 m/s wind with turbulence, IMU1 vibration and an uncalibrated gyro and
    # accelerometer. WHEN replayed with the GNSS aid off: THEN the take-off does not read the wind's
    # drag as tilt, because the wind's variance joins the velocity at lift-off (measured: tilt 0.75,
    # heading 1.29 deg; 0.97 and 2.12 without, pitch 3.8 deg off at sigma 0.6 deg in the climb), and
    # the wind's growth with height is learned as a shear that grows toward the ground (tilt 0.66,
    # heading 1.20 deg; 0.71 and 1.29 with a shear that does not depend on the height)
    from mav_ahrs.replay.ardupilot import evaluate_ardupilot

    ours, _ = evaluate_ardupilot("vibe", overrides=("estimator.enable_gnss_aid=false",))
    assert ours.tilt_rmse_deg < 0.78 and ours.yaw_rmse_deg < 1.6


# ---------------------------------------------------------------------------- GPS_INPUT
def as_gps_input(msg: Any, codec: mavlink2.MAVLink) -> list[Any]:
    """A GPS_RAW_INT's fix as a companion computer's GPS_INPUT: NED velocity from speed and course,
    no vertical velocity (ignore flag 16), the receiver's accuracies."""
    if msg.get_type() != "GPS_RAW_INT":
        return []
    speed, cog = msg.vel * 0.01, math.radians(msg.cog * 0.01)
    return [
        mavlink2.MAVLink_gps_input_message(
            msg.time_usec, 0, 16, 0, 0, msg.fix_type, msg.lat, msg.lon, msg.alt * 1e-3, msg.eph * 0.01,
            msg.epv * 0.01, speed * math.cos(cog), speed * math.sin(cog), 0.0, msg.vel_acc * 1e-3,
            msg.h_acc * 1e-3, msg.v_acc * 1e-3, msg.satellites_visible,
        )
    ]  # fmt: skip


def test_a_companions_gps_input_aids_as_the_autopilots_gps_raw_int_does(cache: Path) -> None:
    from mav_ahrs.core.health import HealthFlags
    from mav_ahrs.replay.truth import score_attitude

    # GIVEN the cruise log's first 120 s (armed at 47 s), and the same with its fixes as GPS_INPUT
    raw = cut_tlog(ardupilot_log("cruise"), cache / "gps_raw.tlog", 120.0)
    companion = cut_tlog(
        ardupilot_log("cruise"), cache / "gps_input.tlog", 120.0, as_gps_input, frozenset({"GPS_RAW_INT"}),
        component=191,
    )
    scores, results = [], []
    for log in (raw, companion):
        col = TruthCollector()
        res = replay_log(log, ReplayOptions(), on_message=col.on_message)
        truth, sol = col.finish(), res.solution
        scores.append(score_attitude(truth, sol.t_s, sol.quat_wxyz, sol.sigma_rpy_rad))
        results.append(res)
    via_raw, via_input = results
    # THEN the companion's fixes are taken (another component of the autopilot's system), all of them
    assert via_input.reader_counters["gnss"] == via_raw.reader_counters["gnss"] > 400
    assert via_input.reader_counters["wrong_component"] == 0
    armed = via_input.solution.t_s > 50.0
    aiding = (via_input.solution.flags[armed] & int(HealthFlags.GNSS_AIDING)) != 0
    assert aiding.mean() > 0.99
    # AND the attitude is as good as with GPS_RAW_INT (stamped on arrival, the lag is learned)
    # (measured: total 0.58 / tilt 0.15 deg with GPS_RAW_INT, 0.68 / 0.22 with GPS_INPUT, whose
    # companion clock cannot be trusted, so its fixes are stamped on arrival, 0.08 s later)
    raw_score, input_score = scores
    assert input_score.total_rmse_deg < 1.0 and input_score.tilt_rmse_deg < 0.3
    assert abs(input_score.total_rmse_deg - raw_score.total_rmse_deg) < 0.15
    assert abs(input_score.tilt_rmse_deg - raw_score.tilt_rmse_deg) < 0.1


def test_gps_input_takes_over_when_the_autopilots_gps_raw_int_stops(cache: Path) -> None:
    from mav_ahrs.core.health import HealthFlags

    # GIVEN the cruise log's first 120 s with a companion's GPS_INPUT beside each GPS_RAW_INT, and the
    # GPS_RAW_INT gone after 80 s (armed at 48 s, in the air from about 55 s)
    def raw_until_80_s(msg: Any) -> bool:
        return msg.get_type() != "GPS_RAW_INT" or msg.time_usec < 80_000_000

    log = cut_tlog(
        ardupilot_log("cruise"), cache / "gps_switch.tlog", 120.0, as_gps_input, component=191,
        keep=raw_until_80_s,
    )
    res = replay_log(log, ReplayOptions())
    c = res.reader_counters
    # THEN GPS_RAW_INT was used first, and GPS_INPUT once GPS_RAW_INT had been silent for the timeout
    assert c["gnss_source_switches"] == 1
    assert c["gnss_other_source"] > 100  # the GPS_INPUT copies while GPS_RAW_INT was in use
    sol = res.solution
    aiding = (sol.flags & int(HealthFlags.GNSS_AIDING)) != 0
    # AND the GNSS aid went on: it lapsed 2 s after the last GPS_RAW_INT (gnss_timeout_s) and resumed
    # within a second of the switch at 3 s (measured: off 82.0-83.06 s)
    assert aiding[(sol.t_s > 60.0) & (sol.t_s < 80.0)].mean() > 0.99
    assert not aiding[(sol.t_s > 82.2) & (sol.t_s < 82.9)].any()
    assert aiding[sol.t_s > 84.0].mean() > 0.99
