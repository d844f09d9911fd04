"""Run SITL scenarios through the estimator offline and score the solution against truth.

Shared by ``scripts/evaluate.py``, the demo and the tests, so the figures always mean the same.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mav_ahrs.core.aid_sources.gnss import GnssFix
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray
from mav_ahrs.io.samples import AirspeedSample, GnssSample
from mav_ahrs.pipeline.batch import BatchResult, run_batch

# Targets from the foundation issue, for the default MEMS error levels.
TARGETS = {
    "roll_pitch_rmse_deg": {
        "maneuver": 0.5,
        "fixedwing": 1.5,
        "copter_wobble": 0.6,
        "copter_shear": 0.7,
        "copter_shear_log": 0.7,
        "copter_orbit_nognss": 0.6,
    },
    "heading_rmse_deg": {"maneuver": 2.0},
    "heading_max_deg": {"magdisturb": 5.0},
    "altitude_rmse_m": 0.5,
    "time_to_valid_s": 5.0,
    "consistency_2sigma": 0.90,
    # The MSL output on a day whose QNH puts the pressure altitude 64 m off (as log171's was): as
    # good as the GNSS's vertical (our SITL's: 1 m Gauss-Markov over 60 s, plus 1.4 m vAcc noise).
    "amsl_rmse_m": {"copter_qnh": 2.0},
}


# Calibration procedures (tumbling, uncalibrated sensors), not flights: left out of the flight table.
CALIBRATION_SCENARIOS = ("magcal", "sixpos")

# What a user would configure differently for a scenario: `hardiron` flies an uncalibrated compass.
# The airframe's rotor-drag coefficient, as a user configures it for a multirotor (the scenario's
# drag_k_per_s; our SITL's drag is linear).
_DRAG_035 = {"drag_linear_per_s": 0.35, "drag_quadratic_per_m": 0.0}
_DRAG_030 = {"drag_linear_per_s": 0.30, "drag_quadratic_per_m": 0.0}
SCENARIO_PARAMS: dict[str, dict[str, Any]] = {
    "hardiron": {"mag_bias_initial_sigma_gauss": 0.2},
    "copter_drag": _DRAG_035,
    "copter_drag_nognss": _DRAG_035,
    "copter_gnss_outage": _DRAG_035,
    "declination_off": _DRAG_035,
    "motor_bias": _DRAG_035,
    "copter_qnh": _DRAG_035,
    "copter_orbit_nognss": _DRAG_035,
    "copter_wobble": _DRAG_035,
    "copter_shear": _DRAG_035,
    "copter_shear_log": _DRAG_035,
    "compass_off": _DRAG_030,
    "vibe_motor": _DRAG_030,
    "handheld": {"vehicle_model": "handheld"},  # a user of a hand-held device configures it
}


@dataclass(frozen=True)
class Metrics:
    scenario: str
    seed: int
    label: str
    roll_pitch_rmse_deg: float
    roll_pitch_max_deg: float
    heading_rmse_deg: float
    heading_max_deg: float
    altitude_rmse_m: float
    climb_rate_rmse_m_s: float
    time_to_valid_s: float
    final_gyro_bias_error_deg_s: float
    consistency_2sigma: float
    """Mean over roll, pitch and yaw of the fraction of valid time with |error| < 2 sigma."""
    duration_s: float
    cpu_s: float = 0.0
    isa_altitude_rmse_m: float = math.nan
    """The plain ISA conversion of the same pressures against truth, over the same span: what the
    simulated barometer's own drift and noise leave, the floor a baro-referenced height can reach."""
    amsl_rmse_m: float = math.nan
    """altitude_amsl (on the GNSS-learned datum) against the truth, where AMSL_FROM_GNSS is set."""

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def params_for_site(run: Any, **overrides: Any) -> EstimatorParams:
    """Estimator params as a user would configure them for the SITL run's site."""
    site = run.site
    base: dict[str, Any] = {
        "latitude_deg": site.latitude_deg,
        "longitude_deg": site.longitude_deg,
        "altitude_m": site.altitude_m,
        "decimal_year": 2026.5,
    }
    base.update(overrides)
    return EstimatorParams(**base)


def pure_sins_params(run: Any) -> EstimatorParams:
    return params_for_site(
        run,
        enable_gravity_aid=False,
        enable_mag_aid=False,
        enable_baro_aid=False,
        enable_horizontal_constraint=False,
    )


def airspeed_samples(run: Any) -> list[AirspeedSample]:
    """The run's VFR_HUD airspeeds (equivalent airspeed) as the ingest makes them."""
    a = run.airspeed
    if a is None:
        return []
    return [AirspeedSample(float(t), float(v), "VFR_HUD") for t, v in zip(a.t_s, a.eas_m_s, strict=True)]


def gnss_samples(run: Any) -> list[GnssSample]:
    """The run's GPS_RAW_INT fixes as the ingest makes them (no vertical velocity: GPS_RAW_INT has none)."""
    g = run.gnss
    if g is None:
        return []
    return [
        GnssSample(
            float(g.t_s[k]),
            GnssFix(
                fix_type=int(g.fix_type[k]),
                latitude_deg=math.degrees(float(g.lat_rad[k])),
                longitude_deg=math.degrees(float(g.lon_rad[k])),
                altitude_m=float(g.alt_m[k]),
                velocity_ned_m_s=(float(g.vel_ned_m_s[k, 0]), float(g.vel_ned_m_s[k, 1]), None),
                satellites=int(g.satellites[k]),
                horizontal_accuracy_m=float(g.h_acc_m[k]),
                vertical_accuracy_m=float(g.v_acc_m[k]),
                speed_accuracy_m_s=float(g.vel_acc_m_s[k]),
            ),
            "GPS_RAW_INT",
        )
        for k in range(len(g.t_s))
    ]


def run_scenario(
    run: Any,
    params: EstimatorParams,
    on_sample: Callable[[int, EstimatorOutput], None] | None = None,
    estimator: Estimator | None = None,
) -> BatchResult:
    """The run's streams as the service gets them from the SITL feeder: IMU, mag, baro, GNSS where
    the scenario has it, and the vehicle type and arming of its HEARTBEAT. ``estimator``: a fresh one
    made from ``params`` to run them through (None: one is made here)."""
    from sitl.mavlink_out import heartbeat_type

    est = estimator if estimator is not None else Estimator(params)
    est.set_vehicle_type(heartbeat_type(run))
    stationary = [(a, b) for lab, a, b in run.windows if lab == "stationary" and a == 0.0]
    return run_batch(
        params,
        run.imu.t_s,
        run.imu.gyro_rad_s,
        run.imu.accel_m_s2,
        run.mag.t_s,
        run.mag.field_gauss,
        run.baro.t_s,
        run.baro.pressure_pa,
        estimator=est,
        on_sample=on_sample,
        gnss=sorted([*gnss_samples(run), *airspeed_samples(run)], key=lambda s: s.t_s),
        armed_from_s=stationary[0][1] if stationary else None,
    )


def _wrap_deg(a: FloatArray) -> FloatArray:
    out: FloatArray = (a + 180.0) % 360.0 - 180.0
    return out


def score(run: Any, result: BatchResult, label: str = "aided", cpu_s: float = 0.0) -> Metrics:
    truth = run.truth
    flags = result.flags
    att_valid = (flags & int(HealthFlags.ATTITUDE_VALID)) != 0
    valid_idx = np.flatnonzero(att_valid)
    t = result.t_s
    time_to_valid = float(t[valid_idx[0]]) if valid_idx.size else math.inf
    # Score from the first valid sample on (even if validity later drops: that counts against us).
    start = int(valid_idx[0]) if valid_idx.size else len(t)
    sl = slice(start, None)
    est = np.degrees(result.euler_rad[sl])
    tru = np.degrees(np.asarray(truth.euler_rad)[sl])
    err = _wrap_deg(est - tru)
    rp = err[:, :2]
    yaw = err[:, 2]
    # The baro-inertial channel against the true pressure altitude (the AMSL height on a standard
    # day), and the MSL output, whose datum the GNSS altitude sets where a fix came.
    alt_err = result.pressure_altitude_m[sl] - true_pressure_altitude(run)[sl]
    datumed = (flags[sl] & int(HealthFlags.AMSL_FROM_GNSS)) != 0  # before a fix, AMSL is the baro's
    amsl_err = (result.altitude_amsl_m[sl] - np.asarray(truth.alt_m)[sl])[datumed]
    isa_err = isa_altitude_error(run, float(t[start]) if start < len(t) else math.inf)
    climb_err = result.climb_rate_m_s[sl] + np.asarray(truth.vel_ned_m_s)[sl, 2]
    sig = np.degrees(result.sigma_rpy_rad[sl])
    inside = np.abs(err) < 2.0 * sig
    bg_err = result.gyro_bias_rad_s[-1] - np.asarray(truth.gyro_bias_rad_s)[-1]

    def rms(a: FloatArray) -> float:
        return float(np.sqrt(np.mean(a**2))) if a.size else math.nan

    return Metrics(
        scenario=run.scenario,
        seed=run.seed,
        label=label,
        roll_pitch_rmse_deg=rms(rp),
        roll_pitch_max_deg=float(np.max(np.abs(rp))) if rp.size else math.nan,
        heading_rmse_deg=rms(yaw),
        heading_max_deg=float(np.max(np.abs(yaw))) if yaw.size else math.nan,
        altitude_rmse_m=rms(alt_err),
        climb_rate_rmse_m_s=rms(climb_err),
        time_to_valid_s=time_to_valid,
        final_gyro_bias_error_deg_s=float(np.degrees(np.linalg.norm(bg_err))),
        consistency_2sigma=float(np.mean(inside)) if inside.size else math.nan,
        duration_s=float(t[-1] - t[0]),
        cpu_s=cpu_s,
        isa_altitude_rmse_m=rms(isa_err),
        amsl_rmse_m=rms(amsl_err),
    )


def true_pressure_altitude(run: Any) -> FloatArray:
    """The ISA pressure altitude of the true static pressure at each truth sample: the AMSL height
    itself on a day of standard sea-level pressure, and off it by ~8 m a hPa on another."""
    from mav_ahrs.core.baro import SEA_LEVEL_PRESSURE_PA, altitude_from_pressure, pressure_from_altitude

    alt: FloatArray = np.asarray(run.truth.alt_m, dtype=float)
    qnh_pa = float(getattr(getattr(run, "site", None), "sea_level_pressure_pa", SEA_LEVEL_PRESSURE_PA))
    if qnh_pa == SEA_LEVEL_PRESSURE_PA:
        return alt
    scale = qnh_pa / SEA_LEVEL_PRESSURE_PA  # the same pressure ratio at every height (ISA temperatures)
    out: FloatArray = np.array(
        [altitude_from_pressure(pressure_from_altitude(float(h)) * scale) for h in alt]
    )
    return out


def isa_altitude_error(run: Any, from_s: float) -> FloatArray:
    """The plain ISA altitude of each baro sample from ``from_s`` on, less the true pressure altitude.
    Empty for a run without its baro stream or truth times (a replayed truth CSV, the live demo)."""
    from mav_ahrs.core.baro import altitude_from_pressure

    if getattr(run, "baro", None) is None or getattr(run.truth, "t_s", None) is None:
        return np.empty(0)
    baro_t = np.asarray(run.baro.t_s, dtype=float)
    keep = baro_t >= from_s
    isa = np.array([altitude_from_pressure(float(p)) for p in np.asarray(run.baro.pressure_pa)[keep]])
    true_alt = np.interp(baro_t[keep], np.asarray(run.truth.t_s, dtype=float), true_pressure_altitude(run))
    out: FloatArray = isa - true_alt
    return out


def evaluate(
    scenario: str, seed: int = 1, pure_sins: bool = False, **param_overrides: Any
) -> tuple[Metrics, Any, BatchResult]:
    import time

    from sitl import simulate

    run = simulate(scenario, seed=seed)
    overrides = {**SCENARIO_PARAMS.get(scenario, {}), **param_overrides}
    params = pure_sins_params(run) if pure_sins else params_for_site(run, **overrides)
    t0 = time.process_time()
    result = run_scenario(run, params)
    cpu = time.process_time() - t0
    return score(run, result, "pure SINS" if pure_sins else "aided", cpu), run, result


def format_table(rows: list[Metrics]) -> str:
    """The evaluation table: one row per scored run, units on the second line."""
    w = max([len("scenario")] + [len(m.scenario) for m in rows]) + 1  # the longest name, then a space
    head = (
        f"{'scenario':<{w}}{'run':<10}{'rp rmse':>8}{'rp max':>8}{'hdg rmse':>9}{'hdg max':>8}"
        f"{'alt rmse':>9}{'ISA alt':>8}{'AMSL':>7}{'climb':>7}{'valid':>7}{'bg err':>8}{'2σ':>6}"
    )
    units = (
        f"{'':<{w + 10}}{'deg':>8}{'deg':>8}{'deg':>9}{'deg':>8}{'m':>9}{'m':>8}{'m':>7}{'m/s':>7}{'s':>7}"
        f"{'deg/s':>8}{'frac':>6}"
    )
    lines = [head, units, "-" * len(head)]
    for m in rows:
        lines.append(
            f"{m.scenario:<{w}}{m.label:<10}{m.roll_pitch_rmse_deg:8.2f}{m.roll_pitch_max_deg:8.2f}"
            f"{m.heading_rmse_deg:9.2f}{m.heading_max_deg:8.2f}{m.altitude_rmse_m:9.2f}"
            f"{_or_dash(m.isa_altitude_rmse_m, 8)}{_or_dash(m.amsl_rmse_m, 7)}{m.climb_rate_rmse_m_s:7.2f}"
            f"{m.time_to_valid_s:7.2f}"
            f"{m.final_gyro_bias_error_deg_s:8.3f}"
            f"{m.consistency_2sigma:6.2f}"
        )
    return "\n".join(lines)


def _or_dash(value: float, width: int) -> str:
    return f"{value:{width}.2f}" if math.isfinite(value) else f"{'-':>{width}}"
