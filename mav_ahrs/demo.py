"""The demo: the built-in SITL flies a scenario, the estimator runs on its sensor stream in-process,
and a live line shows attitude and altitude with the error against truth; an accuracy table ends it."""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO

import numpy as np

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.evaluation import Metrics, params_for_site, run_scenario, score


def _flag_names(flags: HealthFlags) -> str:
    names = [f.name for f in HealthFlags if f and f in flags and f.name]
    return ",".join(n for n in names if n)


def format_table(rows: list[Metrics]) -> str:
    head = (
        f"{'scenario':<11}{'run':<10}{'rp rmse':>8}{'rp max':>8}{'hdg rmse':>9}{'hdg max':>8}"
        f"{'alt rmse':>9}{'climb':>7}{'valid':>7}{'bg err':>8}{'2σ':>6}"
    )
    units = (
        f"{'':<21}{'deg':>8}{'deg':>8}{'deg':>9}{'deg':>8}{'m':>9}{'m/s':>7}{'s':>7}{'deg/s':>8}{'frac':>6}"
    )
    lines = [head, units, "-" * len(head)]
    for m in rows:
        lines.append(
            f"{m.scenario:<11}{m.label:<10}{m.roll_pitch_rmse_deg:8.2f}{m.roll_pitch_max_deg:8.2f}"
            f"{m.heading_rmse_deg:9.2f}{m.heading_max_deg:8.2f}{m.altitude_rmse_m:9.2f}"
            f"{m.climb_rate_rmse_m_s:7.2f}{m.time_to_valid_s:7.2f}{m.final_gyro_bias_error_deg_s:8.3f}"
            f"{m.consistency_2sigma:6.2f}"
        )
    return "\n".join(lines)


def run_demo(
    scenario: str = "maneuver",
    seed: int = 1,
    speed: float = 20.0,
    out: TextIO = sys.stdout,
    duration_s: float | None = None,
) -> Metrics:
    from sitl import simulate

    run = simulate(scenario, seed=seed, duration_s=duration_s)
    params = params_for_site(run)
    truth = run.truth
    t0_wall = time.monotonic()
    t0_sim = float(run.imu.t_s[0])
    next_print = [t0_sim]
    period = 0.5
    tty = out.isatty()
    prefix = "\r" if tty else ""
    if not tty:
        period = 5.0  # a log, not a live line: fewer rows

    def on_sample(i: int, o: EstimatorOutput) -> None:
        if o.time_s < next_print[0]:
            return
        next_print[0] += period
        if speed > 0:
            lag = (o.time_s - t0_sim) / speed - (time.monotonic() - t0_wall)
            if lag > 0:
                time.sleep(lag)
        err = [
            math.degrees(math.remainder(o.euler_rad[k] - float(truth.euler_rad[i, k]), 2 * math.pi))
            for k in range(3)
        ]
        r, p, y = (math.degrees(v) for v in o.euler_rad)
        alt_err = o.altitude_amsl_m - float(truth.alt_m[i])
        out.write(
            f"{prefix}t={o.time_s:6.1f}s  roll {r:6.1f}°({err[0]:+5.2f})  pitch {p:6.1f}°({err[1]:+5.2f})  "
            f"yaw {y:7.1f}°({err[2]:+5.2f})  alt {o.altitude_amsl_m:7.1f}m({alt_err:+5.2f})  "
            f"climb {o.climb_rate_m_s:+5.1f}m/s  [{_flag_names(o.flags)[:48]:<48}]" + ("" if tty else "\n")
        )
        out.flush()

    out.write(
        f"mav-ahrs demo: SITL scenario '{scenario}' (seed {seed}, {run.imu.t_s[-1]:.0f} s at {speed:g}x), "
        f"site {run.site.latitude_deg:.4f}, {run.site.longitude_deg:.4f}\n"
        "live: estimate (error vs truth)\n"
    )
    result = run_scenario(run, params, on_sample=on_sample)
    metrics = score(run, result)
    out.write("\n\naccuracy against SITL truth (from the first valid sample):\n")
    out.write(format_table([metrics]) + "\n")
    bad = int(np.sum(~np.isfinite(result.quat_wxyz)))
    out.write(f"non-finite outputs: {bad}; input counters: {result.counters}\n")
    return metrics
