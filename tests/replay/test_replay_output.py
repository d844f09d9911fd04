"""Replay output for a user (issue #12): progress on a pipe, and the bad records by message."""

from __future__ import annotations

import io
import itertools
import json
import re
import struct
import subprocess
from pathlib import Path

import pytest
from conftest import MAV_AHRS
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.io.logs.tlog import TlogReader
from mav_ahrs.replay.cli import pipe_progress

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="shared real logs not present")


def test_pipe_progress_one_line_per_tenth_or_ten_seconds() -> None:
    now = [0.0]
    out = io.StringIO()
    show = pipe_progress("x.bin", plots=True, out=out, clock=lambda: now[0])
    for t, frac in ((0.1, 0.01), (0.2, 0.05), (0.3, 0.12), (0.4, 0.15), (0.5, 0.19), (0.6, 0.31)):
        now[0] = t
        show(frac)
    assert out.getvalue().splitlines() == ["x.bin:  12% replayed, 0 s", "x.bin:  31% replayed, 1 s"]
    # A slow stretch inside one tenth: a line every 10 s all the same.
    for t in (5.0, 10.7, 15.0, 21.0):  # the last line was at 0.6 s
        now[0] = t
        show(0.35)
    assert out.getvalue().splitlines()[2:] == ["x.bin:  35% replayed, 11 s", "x.bin:  35% replayed, 21 s"]
    now[0] = 30.0
    show(1.0)
    assert out.getvalue().splitlines()[-1] == "x.bin: 100% replayed, 30 s; writing the report and plots"


@needs_real
def test_replay_on_a_pipe_prints_progress_as_it_goes(tmp_path: Path) -> None:
    log = REAL / "pixhawk_copter33_log171.bin"
    proc = subprocess.run(
        [MAV_AHRS, "replay", str(log), "--out", str(tmp_path), "--no-plots"],
        capture_output=True, text=True, timeout=600,  # stderr is a pipe, not a terminal
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0] == f"{log.name}: reading (3.0 MB)", lines
    percents = [int(m.group(1)) for ln in lines if (m := re.search(r": +(\d+)% replayed", ln))]
    assert len(percents) >= 5 and percents == sorted(percents) and percents[-1] == 100, lines
    assert lines[-1].endswith("; writing the report"), lines  # --no-plots: no "and plots"
    assert "\r" not in proc.stderr  # no terminal bar on a pipe
    assert "report:" in proc.stdout


SMALL_LOGS = (
    ("apm_copter_2013-10-13_18-50-10.tlog", 3),  # 0.7 MB, IMU at 1.9 Hz: NO SOLUTION, exit 3
    ("ardusub_bluerov2_small.BIN", 0),  # 0.3 MB
    ("px4_auav_x21_sample.ulg", 0),  # 4.1 MB
)


@needs_real
@pytest.mark.parametrize(("name", "status"), SMALL_LOGS)
def test_a_small_log_on_a_pipe_prints_a_line_per_tenth(tmp_path: Path, name: str, status: int) -> None:
    """GIVEN a small real log (read in a second or less, in one or four 1 MiB chunks) WHEN `mav-ahrs replay
    LOG 2>&1 | cat` THEN a progress line at each 10 % of its bytes, in order, then the report."""
    log = REAL / name
    proc = subprocess.run(
        f"'{MAV_AHRS}' replay '{log}' --out '{tmp_path}' --no-plots 2>&1 | cat; exit ${{PIPESTATUS[0]}}",
        shell=True, executable="/bin/bash", capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == status, proc.stdout
    lines = proc.stdout.splitlines()
    assert lines[0] == f"{name}: reading ({log.stat().st_size / 1e6:.1f} MB)", lines
    progress = [ln for ln in lines if re.match(rf"{re.escape(name)}: +\d+% replayed, \d+ s", ln)]
    percents = [int(re.findall(r"(\d+)% replayed", ln)[0]) for ln in progress]
    assert len(percents) >= 5, lines
    assert all(a < b for a, b in itertools.pairwise(percents)), percents  # increasing
    assert percents[-1] == 100 and progress[-1].endswith("; writing the report"), progress
    # a line per tenth: no tenth skipped past the first item (a .bin/.ulg header holds no samples)
    assert all(b - a <= 11 for a, b in itertools.pairwise(percents)), percents
    assert sum(ln.endswith("writing the report") for ln in lines) == 1, lines
    assert "\r" not in proc.stdout and "Traceback" not in proc.stdout


@needs_real
@pytest.mark.parametrize("background", [False, True])
def test_replay_reports_progress_by_bytes_at_each_percent(background: bool) -> None:
    """The engine calls progress at each 1 % of the file's bytes, whether the log is decoded in this
    process or in the background reader, and 1.0 exactly once, at the end."""
    from mav_ahrs.replay.engine import ReplayOptions, replay_log

    seen: list[float] = []
    replay_log(
        REAL / "ardusub_bluerov2_small.BIN", ReplayOptions(progress=seen.append, background=background)
    )
    assert seen[-1] == 1.0 and seen.count(1.0) == 1
    assert seen == sorted(seen)
    steps = [b - a for a, b in itertools.pairwise(seen)]
    assert max(steps) < 0.02, max(steps)  # 1 % plus one record
    assert len(seen) >= 50


def _tlog_with_bad_records(path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    records, t = [], 1_700_000_000_000_000

    def add(packet: bytes) -> None:
        nonlocal t
        t += 10_000
        records.append(struct.pack(">Q", t) + packet)

    add(bytes(mav.heartbeat_encode(2, 3, 0, 0, 3).pack(mav)))
    for i in range(3):  # a definition mismatch: the CRC of every DISTANCE_SENSOR fails
        packet = bytearray(mav.distance_sensor_encode(i, 10, 400, 100, 0, 0, 25, 0).pack(mav))
        packet[-1] ^= 0xFF
        add(bytes(packet))
    payload = b"\x01\x02\x03"  # a message id no dialect knows
    add(bytes((0xFD, len(payload), 0, 0, 0, 1, 1)) + (60000).to_bytes(3, "little") + payload + b"\0\0")
    add(bytes(mav.heartbeat_encode(2, 3, 0, 0, 3).pack(mav)))
    path.write_bytes(b"".join(records))


def test_bad_records_are_counted_by_message(tmp_path: Path) -> None:
    path = tmp_path / "bad.tlog"
    _tlog_with_bad_records(path)
    reader = TlogReader(path)
    assert [m.get_type() for _, m in reader] == ["HEARTBEAT", "HEARTBEAT"]
    assert reader.stats.bad == {"crc": 3, "unknown_message": 1}
    assert reader.stats.bad_by_message == {"DISTANCE_SENSOR (132)": 3, "id 60000": 1}


@needs_real
def test_replay_report_names_the_bad_records(tmp_path: Path) -> None:
    log = REAL / "ardusub_bluerov2_small.tlog"  # 4 CRC failures, one each of 4 camera messages
    proc = subprocess.run(
        [MAV_AHRS, "replay", str(log), "--out", str(tmp_path), "--no-plots"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("bad by msg")), "")
    assert line == (
        "bad by msg CAMERA_CAPTURE_STATUS (262) 1, CAMERA_INFORMATION (259) 1, CAMERA_SETTINGS (260) 1, "
        "VIDEO_STREAM_INFORMATION (269) 1"
    ), proc.stdout[:2000]
    (summary,) = tmp_path.rglob("summary.json")
    read = json.loads(summary.read_text())["read"]
    assert read["bad_by_message"] == {
        "CAMERA_CAPTURE_STATUS (262)": 1,
        "CAMERA_INFORMATION (259)": 1,
        "CAMERA_SETTINGS (260)": 1,
        "VIDEO_STREAM_INFORMATION (269)": 1,
    }


def test_phases_keep_a_repeated_label_apart() -> None:
    """Armed in STABILIZE, disarmed, armed in STABILIZE again: two phases, not one hiding the other."""
    from types import SimpleNamespace

    from mav_ahrs.io.logs.records import Event
    from mav_ahrs.replay.metrics import phases

    events = [
        Event(10.0, "mode", "STABILIZE"),
        Event(12.0, "armed"),
        Event(95.0, "disarmed"),
        Event(100.0, "armed"),
        Event(104.0, "mode", "STABILIZE"),  # the same label again: merged into the span before
    ]
    result = SimpleNamespace(t0_s=0.0, t_end_s=140.0, events=events)
    assert phases(result) == [  # type: ignore[arg-type]
        ("before disarmed STABILIZE", 0.0, 10.0),
        ("disarmed STABILIZE #1", 10.0, 12.0),
        ("armed STABILIZE #1", 12.0, 95.0),
        ("disarmed STABILIZE #2", 95.0, 100.0),
        ("armed STABILIZE #2", 100.0, 140.0),
    ]


def test_heading_is_plotted_unwrapped() -> None:
    import numpy as np

    from mav_ahrs.replay.report import unwrapped_deg

    y = unwrapped_deg(np.array([350.0, 355.0, np.nan, 2.0, 8.0]))
    assert np.allclose(y[[0, 1, 3, 4]], [350.0, 355.0, 362.0, 368.0]) and np.isnan(y[2])
    # A reference starting near ours (-10 deg) is put on the same turn.
    assert np.allclose(unwrapped_deg(np.array([350.0, 2.0]), near=-10.0), [-10.0, 2.0])
    # Or, sample by sample, on the turn of our unwrapped heading at its time.
    from mav_ahrs.replay.report import on_turn_of

    ours_t, ours = np.array([0.0, 10.0]), np.array([-370.0, -350.0])
    assert np.allclose(on_turn_of(np.array([352.0, 5.0, 170.0]), np.array([0.0, 5.0, 10.0]), ours_t, ours),
                       [-368.0, -355.0, -190.0])  # fmt: skip


@needs_real
def test_no_solution_report_has_no_empty_plots(tmp_path: Path) -> None:
    log = REAL / "apm_copter_2013-10-13_18-50-10.tlog"  # 1.9 Hz RAW_IMU: NO SOLUTION
    proc = subprocess.run(
        [MAV_AHRS, "replay", str(log), "--out", str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 3, proc.stderr
    (out,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert sorted(p.name for p in out.glob("*.png")) == ["attitude.png", "inputs.png"]
    page = (out / "report.html").read_text()
    assert 'src="attitude.png"' in page and 'src="inputs.png"' in page and "errors.png" not in page


@needs_real
def test_estimate_csv_has_the_plots_time_axis_and_the_references(tmp_path: Path) -> None:
    import csv

    import numpy as np

    log = REAL / "ardusub_bluerov2_small.BIN"
    proc = subprocess.run(
        [MAV_AHRS, "replay", str(log), "--out", str(tmp_path), "--no-plots", "--quiet"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (path,) = tmp_path.rglob("estimate.csv")
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    header = list(rows[0])
    assert header[:2] == ["t_s", "qw"] and "t_rel_s" in header  # the old columns first, as before
    for col in ("XKQ_0_roll_deg", "ATT_pitch_deg", "AHR2_yaw_deg", "BARO_0_Alt_alt_m"):
        assert col in header, header
    t = np.array([float(r["t_s"]) for r in rows])
    t_rel = np.array([float(r["t_rel_s"]) for r in rows])
    offset = t - t_rel
    assert np.ptp(offset) < 2e-6 and t_rel.min() >= -1e-6  # one origin: the first IMU sample
    valid = [r for r in rows if "ATTITUDE_VALID" in r["flag_names"] and r["ATT_roll_deg"]]
    assert len(valid) > 100
    diff = np.array([float(r["roll_deg"]) - float(r["ATT_roll_deg"]) for r in valid])
    assert np.median(np.abs(diff)) < 3.0  # the reference column is the autopilot's roll at that row
