"""The README's main job, end to end: SITL feeder subprocess -> real loopback UDP -> the service ->
a GCS socket, with the live view (plain lines when not on a terminal), then the accuracy table."""

from __future__ import annotations

import io
import os
import re
import signal
import threading

import numpy as np
from rich.console import Console

from mav_ahrs.core.estimator import Estimator
from mav_ahrs.demo.live import LiveInfo, LiveView, OutputLog, RateMeter, Truth
from mav_ahrs.demo.run import run_demo
from mav_ahrs.replay.sitl_eval import params_for_site
from sitl import simulate


def test_demo_over_udp_prints_plain_live_lines_and_accuracy_table() -> None:
    out = io.StringIO()
    # GIVEN 40 s of the manoeuvre at 10x real time, to a stream that is not a terminal
    metrics = run_demo("maneuver", seed=2, speed=10.0, out=out, duration_s=40.0)
    text = out.getvalue()
    # THEN the live view is plain lines (one per 5 s of flight), no terminal escape codes
    assert "\x1b" not in text
    live = [ln for ln in text.splitlines() if ln.startswith("t=")]
    assert len(live) >= 5, text
    assert all("roll " in ln and "alt " in ln and "in " in ln and "[" in ln for ln in live)
    # AND each names the mode, the calibration and the active faults (the demo runs uncalibrated)
    assert all("mode normal · uncalibrated (not_configured) · faults: " in ln for ln in live[1:])
    # AND it ends with the accuracy table of what came back over UDP
    assert "accuracy against SITL truth" in text
    row = next(ln for ln in text.splitlines() if ln.startswith("maneuver"))
    assert "live udp" in row
    assert "non-finite outputs: 0" in text
    assert re.search(r"service in : .*RAW_IMU \d+", text)
    assert metrics is not None
    # AND the errors are bounded (the offline evaluation's targets, with room for a loaded machine)
    assert metrics.time_to_valid_s < 5.0
    assert metrics.roll_pitch_rmse_deg < 1.5
    assert metrics.heading_rmse_deg < 5.0
    assert metrics.altitude_rmse_m < 1.5
    assert metrics.duration_s > 35.0


def test_ctrl_c_ends_the_demo_cleanly_with_the_table() -> None:
    out = io.StringIO()
    timer = threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        metrics = run_demo("hover", seed=1, speed=1.0, out=out, duration_s=60.0)
    finally:
        timer.cancel()
    text = out.getvalue()
    assert "interrupted at" in text
    assert "accuracy against SITL truth" in text
    assert metrics is not None and metrics.duration_s < 30.0


def test_live_view_scores_like_the_offline_evaluation_and_renders() -> None:
    run = simulate("maneuver", seed=1, duration_s=12.0)
    est = Estimator(params_for_site(run))
    log = OutputLog(Truth.from_run(run))
    k = 0
    for i, t in enumerate(run.imu.t_s):
        est.push_imu(float(t), run.imu.gyro_rad_s[i], run.imu.accel_m_s2[i])
        while k < len(run.baro.t_s) and run.baro.t_s[k] <= t:
            est.push_baro(float(run.baro.t_s[k]), float(run.baro.pressure_pa[k]))
            k += 1
        if i % 4 == 0:
            log(est.output())
    m = log.metrics("maneuver", 1)
    assert m is not None and m.time_to_valid_s < 5.0
    # The running RMSE in the view is the table's RMSE (same samples, same start).
    np.testing.assert_allclose(log.stats.rmse[3], m.altitude_rmse_m, rtol=1e-9)
    view = LiveView(
        LiveInfo("maneuver", 1, 1.0, 12.0, "route"),
        log,
        rx_counts=lambda: {"RAW_IMU": 2400},
        tx_counts=lambda: {"ATTITUDE_QUATERNION": 600},
    )
    view.sample(0.0)
    view.sample(1.0)
    console = Console(file=io.StringIO(), width=80, force_terminal=True)
    console.print(view.render())
    assert "ATTITUDE_QUATERNION" in view.line() or "roll" in view.line()


def test_rate_meter_uses_a_sliding_window() -> None:
    meter = RateMeter(window_s=2.0)
    for s in range(11):
        meter.update(s * 0.5, {"RAW_IMU": 100 * s})  # 200 per second
    assert abs(meter.rates()["RAW_IMU"] - 200.0) < 1e-9
    assert meter.totals["RAW_IMU"] == 1000
