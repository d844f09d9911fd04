"""Top level: scenario -> truth trajectory -> sensor streams, packed into a :class:`SimulationRun`."""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from . import rotation as rot
from .atmosphere import pressure_from_altitude
from .earth import normal_gravity
from .scenario import Scenario, VibrationEvent, load_scenario
from .sensors.airspeed import AirspeedSamples, simulate_airspeed
from .sensors.baro import BaroConfig, ideal_baro_config, simulate_baro
from .sensors.common import spawn_rngs
from .sensors.environment import (
    Wind,
    battery_voltage,
    gyro_drift_rad_s,
    local_field,
    lpf2p,
    throttle_and_current,
)
from .sensors.gnss import GlobalPositionSamples, GnssSamples, simulate_global_position, simulate_gnss
from .sensors.imu import (
    ImuConfig,
    ImuErrors,
    draw_imu_errors,
    ideal_imu_config,
    lever_arm_specific_force,
    simulate_imu,
)
from .sensors.mag import (
    MagConfig,
    MagDisturbance,
    MagErrors,
    draw_mag_errors,
    earth_field,
    ideal_mag_config,
    realise_disturbances,
    simulate_mag,
)
from .sensors.thermal import TemperatureConfig, make_temperature_profile
from .sensors.vibration import vibration_step_means
from .trajectory import Trajectory, build_trajectory, kinematic_imu

Array = NDArray[np.float64]
C = TypeVar("C")


def _frozen(a: Any) -> Any:
    if isinstance(a, np.ndarray):
        a = a.copy()
        a.setflags(write=False)
    return a


class _ReadOnly:
    """Mixin: make every numpy field read-only after construction."""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            object.__setattr__(self, f.name, _frozen(getattr(self, f.name)))


@dataclass(frozen=True)
class SiteInfo(_ReadOnly):
    latitude_deg: float
    longitude_deg: float
    altitude_m: float  # ground altitude AMSL (= ellipsoidal height in this simulator)
    mag_field_ned_gauss: Array  # (3,)
    declination_deg: float
    inclination_deg: float
    field_strength_gauss: float
    name: str = ""
    # The field the vehicle really is in (differs from the WMM value above when a scenario sets
    # site.field_scale / site.dip_offset_deg).
    mag_field_true_ned_gauss: Array | None = None
    sea_level_pressure_pa: float = 101325.0  # the day's QNH: the baro reads pressure altitude off it


@dataclass(frozen=True)
class ImuData(_ReadOnly):
    t_s: Array  # (N,) sample times from power-on
    gyro_rad_s: Array  # (N, 3) body FRD, mean over (t_{k-1}, t_k] + errors
    accel_m_s2: Array  # (N, 3) specific force, body FRD
    temperature_c: Array  # (N,) reported die temperature


@dataclass(frozen=True)
class MagData(_ReadOnly):
    t_s: Array  # (M,)
    field_gauss: Array  # (M, 3) body frame, with iron errors, noise and disturbances
    field_true_gauss: Array  # (M, 3) body-frame field before sensor errors (disturbances included)


@dataclass(frozen=True)
class BaroData(_ReadOnly):
    t_s: Array  # (K,)
    pressure_pa: Array  # (K,)
    temperature_c: Array  # (K,)
    pressure_true_pa: Array  # (K,) ISA pressure at the true altitude
    alt_true_m: Array  # (K,)
    fresh: NDArray[np.bool_] | None = None  # (K,) False where the value repeats a held reading
    sample_t_s: Array | None = None  # (K,) when the reported reading was made


@dataclass(frozen=True)
class Truth(_ReadOnly):
    t_s: Array  # (N,) = imu.t_s
    quat_wxyz: Array  # (N, 4) body -> NED
    euler_rad: Array  # (N, 3) roll, pitch, yaw (ZYX)
    lat_rad: Array  # (N,)
    lon_rad: Array  # (N,)
    alt_m: Array  # (N,) geodetic height (~AMSL)
    vel_ned_m_s: Array  # (N, 3)
    gyro_bias_rad_s: Array  # (N, 3) total additive bias applied (turn-on + GM + tempco)
    accel_bias_m_s2: Array  # (N, 3)
    temperature_c: Array  # (N,) true board temperature
    mag_hard_iron_gauss: Array  # (3,)
    mag_soft_iron: Array  # (3, 3)
    mag_disturbed: NDArray[np.bool_]  # (N,)
    gyro_rad_s: Array  # (N, 3) error-free interval-mean angular rate (rigid body, no vibration)
    accel_m_s2: Array  # (N, 3) error-free interval-mean specific force (rigid body, no vibration)
    wind_ned_m_s: Array  # (N, 3) air-mass velocity (zeros in still air)
    airspeed_m_s: Array  # (N,) true airspeed |v - wind|
    throttle: Array  # (N,) 0..1 (zeros without a [power] model)
    current_a: Array  # (N,) battery current (zeros without a [power] model)
    gyro_drift_rad_s: Array  # (N, 3) the common-mode drift ramp (included in gyro_bias_rad_s)


@dataclass(frozen=True)
class SensorConfig:
    """Sensor error parameters used for a run: the configs and this seed's draws."""

    imu: ImuConfig
    mag: MagConfig
    baro: BaroConfig
    temperature: TemperatureConfig
    imu_errors: ImuErrors
    mag_errors: MagErrors
    ambient_temperature_c: float
    vibration: tuple[VibrationEvent, ...]
    mag_disturbances: tuple[MagDisturbance, ...]
    ideal: bool


@dataclass(frozen=True)
class SimulationRun:
    scenario: str
    seed: int
    vehicle: str
    description: str
    duration_s: float
    imu_rate_hz: float
    mag_rate_hz: float
    baro_rate_hz: float
    truth_rate_hz: float
    site: SiteInfo
    imu: ImuData
    mag: MagData
    baro: BaroData
    truth: Truth
    windows: list[tuple[str, float, float]]
    sensor_config: SensorConfig
    initial_heading_rad: float = field(default=0.0)
    gnss: GnssSamples | None = None  # GPS_RAW_INT fixes
    global_position: GlobalPositionSamples | None = None  # GLOBAL_POSITION_INT (autopilot EKF)
    airspeed: AirspeedSamples | None = None  # VFR_HUD / SCALED_PRESSURE2
    power_t_s: Array | None = None  # SYS_STATUS times
    power_current_a: Array | None = None
    power_voltage_v: Array | None = None
    power_throttle: Array | None = None
    new_models: tuple[str, ...] = ()  # opt-in models this scenario uses (README "Models")

    def windows_labelled(self, label: str) -> list[tuple[float, float]]:
        """(start, end) of every window with this label."""
        return [(a, b) for lab, a, b in self.windows if lab == label]


def _apply_overrides(cfg: C, values: Mapping[str, Any] | None, where: str) -> C:
    if not values:
        return cfg
    names = {f.name for f in fields(cfg)}  # type: ignore[arg-type]
    bad = set(values) - names
    if bad:
        raise ValueError(f"{where}: unknown parameter(s) {sorted(bad)}; known: {sorted(names)}")
    clean: dict[str, Any] = {}
    for k, v in values.items():
        if isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        clean[k] = v
    return replace(cfg, **clean)  # type: ignore[type-var]


def _interp_quat(tr: Trajectory, t: Array) -> Array:
    x = np.clip(t / tr.dt, 0.0, len(tr.t) - 1.0)
    i0 = np.minimum(np.floor(x).astype(int), len(tr.t) - 2)
    return rot.nlerp(tr.quat[i0], tr.quat[i0 + 1], x - i0)


def _sample_times(rate_hz: float, duration_s: float) -> Array:
    n = int(math.floor(duration_s * rate_hz + 1e-6))
    return np.arange(1, n + 1) / rate_hz


def simulate(
    scenario: str | Path = "maneuver",
    seed: int = 1,
    imu_rate_hz: float | None = None,
    mag_rate_hz: float | None = None,
    baro_rate_hz: float | None = None,
    duration_s: float | None = None,
    *,
    ideal: bool = False,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    truth_rate_hz: float = 1000.0,
) -> SimulationRun:
    """Run a scenario (built-in name or path to a TOML file) and return all sensor streams and truth.

    ``ideal=True`` switches every sensor error off (noise, biases, scale/misalignment, iron,
    quantisation, vibration) but keeps environmental effects (magnetic disturbances).
    ``overrides`` = {"imu": {...}, "mag": {...}, "baro": {...}, "temperature": {...}} replaces
    config fields after the scenario's own overrides. Deterministic in (scenario, seed).
    A rate left at None is the scenario's ``[rates]`` value, else 200 / 50 / 25 Hz.
    """
    sc: Scenario = load_scenario(scenario)
    imu_rate_hz = float(imu_rate_hz if imu_rate_hz is not None else sc.rates.get("imu_hz", 200.0))
    mag_rate_hz = float(mag_rate_hz if mag_rate_hz is not None else sc.rates.get("mag_hz", 50.0))
    baro_rate_hz = float(baro_rate_hz if baro_rate_hz is not None else sc.rates.get("baro_hz", 25.0))
    if seed < 0:
        raise ValueError("seed must be >= 0")
    for nm, r in (("imu", imu_rate_hz), ("mag", mag_rate_hz), ("baro", baro_rate_hz)):
        if not r > 0:
            raise ValueError(f"{nm} rate must be > 0")
    dur = float(sc.duration_s if duration_s is None else duration_s)
    if dur * imu_rate_hz < 1.0:
        raise ValueError("duration shorter than one IMU sample")
    ov = dict(overrides or {})
    extra = set(ov) - {"imu", "mag", "baro", "temperature"}
    if extra:
        raise ValueError(f"overrides: unknown section(s) {sorted(extra)}")

    imu_cfg = _apply_overrides(ImuConfig(), sc.sensors.get("imu"), f"{sc.name}.sensors.imu")
    mag_cfg = _apply_overrides(MagConfig(), sc.sensors.get("mag"), f"{sc.name}.sensors.mag")
    baro_cfg = _apply_overrides(BaroConfig(), sc.sensors.get("baro"), f"{sc.name}.sensors.baro")
    temp_cfg = _apply_overrides(TemperatureConfig(), sc.temperature, f"{sc.name}.temperature")
    imu_cfg = _apply_overrides(imu_cfg, ov.get("imu"), "overrides.imu")
    mag_cfg = _apply_overrides(mag_cfg, ov.get("mag"), "overrides.mag")
    baro_cfg = _apply_overrides(baro_cfg, ov.get("baro"), "overrides.baro")
    temp_cfg = _apply_overrides(temp_cfg, ov.get("temperature"), "overrides.temperature")
    if ideal:
        imu_cfg, mag_cfg, baro_cfg = (
            ideal_imu_config(imu_cfg),
            ideal_mag_config(mag_cfg),
            ideal_baro_config(baro_cfg),
        )

    # One root stream per (seed, scenario); a fixed child per consumer so e.g. the mag rate
    # cannot shift the IMU noise.
    root = np.random.SeedSequence([int(seed), zlib.crc32(sc.name.encode())])
    s_traj, s_imu_p, s_imu_s, s_mag_p, s_mag_s, s_baro, s_temp, s_vib, s_dist = root.spawn(9)
    (r_traj,) = spawn_rngs(s_traj, 1)
    (r_imu_p,) = spawn_rngs(s_imu_p, 1)
    (r_mag_p,) = spawn_rngs(s_mag_p, 1)
    (r_mag_s,) = spawn_rngs(s_mag_s, 1)
    (r_temp,) = spawn_rngs(s_temp, 1)
    (r_vib,) = spawn_rngs(s_vib, 1)
    (r_dist,) = spawn_rngs(s_dist, 1)
    # Streams of the opt-in models: spawned after the nine above, so those are unchanged.
    s_wind, s_gnss, s_gnss_w, s_glob, s_air = root.spawn(5)

    new_models = _new_models(sc, mag_cfg, baro_cfg, imu_cfg)
    m = max(1, math.ceil(truth_rate_hz / imu_rate_hz - 1e-9))
    grid_rate = imu_rate_hz * m
    t_imu = _sample_times(imu_rate_hz, dur)
    n_imu = len(t_imu)
    wind_fn = Wind(sc.wind, spawn_rngs(s_wind, 1)[0]) if sc.wind is not None else None
    tr = build_trajectory(sc, n_imu * m, grid_rate, r_traj, wind_fn)
    gi = np.arange(1, n_imu + 1) * m
    site = sc.site

    # Throttle and current on the grid (multirotor [power] model); armed after the first hold.
    thr_grid = cur_grid = None
    g_site = float(normal_gravity(math.radians(site.latitude_deg), site.altitude_m))
    t_arm = sc.segments[0].duration_s
    if sc.power is not None:
        if tr.thrust_m_s2 is None:
            raise ValueError(f"{sc.name}: a [power] model needs a multirotor")
        armed = (tr.t >= t_arm).astype(float)
        thr_grid, cur_grid = throttle_and_current(sc.power, tr.thrust_m_s2, tr.ground_weight, armed, g_site)

    gyro_sub, accel_sub = kinematic_imu(tr)
    if any(imu_cfg.lever_arm_m):
        accel_sub = accel_sub + lever_arm_specific_force(gyro_sub, grid_rate, imu_cfg.lever_arm_m)
    gyro_true = gyro_sub[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
    accel_true = accel_sub[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
    vib_events = () if ideal else sc.vibrations
    if imu_cfg.lpf_hz > 0.0:
        # The autopilot's filter at the truth rate, then a point sample at each output time.
        g_s, a_s = gyro_sub[: n_imu * m], accel_sub[: n_imu * m]
        if vib_events:
            rel = thr_grid / sc.power.hover_throttle if (thr_grid is not None and sc.power) else None
            vib_a, vib_g = vibration_step_means(vib_events, tr.t, r_vib, rel)
            g_s, a_s = g_s + vib_g[: n_imu * m], a_s + vib_a[: n_imu * m]
        gyro_in = lpf2p(g_s, imu_cfg.lpf_hz, grid_rate)[gi - 1]
        accel_in = lpf2p(a_s, imu_cfg.lpf_hz, grid_rate)[gi - 1]
    elif vib_events:
        rel = thr_grid / sc.power.hover_throttle if (thr_grid is not None and sc.power) else None
        vib_a, vib_g = vibration_step_means(vib_events, tr.t, r_vib, rel)
        gyro_in = gyro_true + vib_g[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
        accel_in = accel_true + vib_a[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
    else:
        gyro_in, accel_in = gyro_true, accel_true

    temp_profile = make_temperature_profile(temp_cfg, r_temp)
    temp_imu = temp_profile(t_imu)
    imu_err = draw_imu_errors(imu_cfg, r_imu_p)
    drift = (
        gyro_drift_rad_s(sc.gyro_drift, t_imu)
        if sc.gyro_drift is not None and not ideal
        else np.zeros((n_imu, 3))
    )
    motor_bias = any(imu_cfg.motor_accel_bias_mg) or any(imu_cfg.motor_gyro_bias_dps)
    if motor_bias and (thr_grid is None or sc.power is None):
        raise ValueError(f"{sc.name}: motor_accel_bias_mg / motor_gyro_bias_dps need a [power] model")
    imu_out = simulate_imu(
        imu_cfg, imu_err, imu_rate_hz, gyro_in, accel_in, temp_imu, s_imu_s,
        drift if sc.gyro_drift is not None else None,
        thr_grid[gi] / sc.power.hover_throttle if motor_bias and thr_grid is not None and sc.power else None,
    )  # fmt: skip

    field_true = site.mag_field_ned_gauss
    if sc.field_scale != 1.0 or sc.dip_offset_deg != 0.0:
        field_true = local_field(site.mag_field_ned_gauss, sc.field_scale, sc.dip_offset_deg)
    dist = realise_disturbances(sc.mag_disturbances, field_true, r_dist)
    t_mag = _sample_times(mag_rate_hz, dur)
    m_ned, _ = earth_field(t_mag, field_true, dist)
    m_body = rot.rotate_inverse(_interp_quat(tr, np.maximum(t_mag - mag_cfg.delay_s, tr.t[0])), m_ned)
    mag_err = draw_mag_errors(mag_cfg, r_mag_p)
    motor = np.asarray(mag_cfg.motor_mgauss_per_a, dtype=float) * 1e-3
    mag_extra = None
    if cur_grid is not None and np.any(motor != 0.0):
        mag_extra = np.interp(t_mag, tr.t, cur_grid)[:, None] * motor
    mag_meas = simulate_mag(mag_cfg, mag_err, m_body, r_mag_s, mag_extra)

    t_baro = _sample_times(baro_rate_hz, dur)
    baro_fresh = baro_when = None
    if baro_cfg.true_rate_hz > 0.0:
        # Readings at the sensor's own rate, each repeated until the next (zero-order hold).
        t_read = _sample_times(baro_cfg.true_rate_hz, dur)
        t_baro = t_baro[t_baro >= t_read[0] - 1e-9]
        read = simulate_baro(
            baro_cfg,
            baro_cfg.true_rate_hz,
            np.interp(t_read - baro_cfg.delay_s, tr.t, tr.alt_m),
            temp_profile(t_read),
            s_baro,
            site.sea_level_pressure_pa,
        )
        j = np.searchsorted(t_read, t_baro + 1e-9, side="right") - 1
        baro_fresh = np.concatenate([[True], j[1:] != j[:-1]])
        baro_when = t_read[j]
        alt_baro = np.interp(t_baro, tr.t, tr.alt_m)
        baro_p, baro_temp, baro_p_true = (
            read.pressure_pa[j],
            read.temperature_c[j],
            pressure_from_altitude(alt_baro, site.sea_level_pressure_pa),
        )
    else:
        alt_baro = np.interp(t_baro, tr.t, tr.alt_m)
        alt_sensed = np.interp(t_baro - baro_cfg.delay_s, tr.t, tr.alt_m) if baro_cfg.delay_s else alt_baro
        baro_out = simulate_baro(
            baro_cfg, baro_rate_hz, alt_sensed, temp_profile(t_baro), s_baro, site.sea_level_pressure_pa
        )
        baro_p, baro_temp = baro_out.pressure_pa, baro_out.temperature_c
        baro_p_true = pressure_from_altitude(alt_baro, site.sea_level_pressure_pa)  # truth: at the stamp

    wind_grid = tr.wind_ned if tr.wind_ned is not None else np.zeros_like(tr.vel_ned)
    tas_grid = np.linalg.norm(tr.vel_ned - wind_grid, axis=1)
    gnss = glob = air = None
    if sc.gnss is not None and sc.gnss.enabled:
        gc = sc.gnss
        t_fix = _sample_times(gc.rate_hz, dur)
        t_lag = np.maximum(t_fix - gc.lag_s, 0.0)
        lagged = _truth_at(tr, t_lag)
        gnss = simulate_gnss(gc, t_fix, lagged, spawn_rngs(s_gnss, 1)[0], spawn_rngs(s_gnss_w, 1)[0])
        t_gp = _sample_times(gc.global_position_rate_hz, dur)
        glob = simulate_global_position(
            gc, t_gp, _truth_at(tr, t_gp), site.altitude_m, spawn_rngs(s_glob, 1)[0]
        )
    if sc.airspeed is not None and sc.airspeed.enabled:
        t_air = _sample_times(sc.airspeed.rate_hz, dur)
        air = simulate_airspeed(
            sc.airspeed, t_air, np.interp(t_air, tr.t, tas_grid), np.interp(t_air, tr.t, tr.alt_m),
            spawn_rngs(s_air, 1)[0],
        )  # fmt: skip
    pw_t = pw_i = pw_v = pw_thr = None
    if sc.power is not None and cur_grid is not None and thr_grid is not None:
        pw_t = _sample_times(sc.power.rate_hz, dur)
        pw_i = np.interp(pw_t, tr.t, cur_grid)
        pw_v = battery_voltage(sc.power, pw_i)
        pw_thr = np.interp(pw_t, tr.t, thr_grid)

    q_t = tr.quat[gi]
    _, disturbed = earth_field(t_imu, site.mag_field_ned_gauss, dist)
    truth = Truth(
        t_s=t_imu,
        quat_wxyz=q_t,
        euler_rad=rot.quat_to_euler(q_t),
        lat_rad=tr.lat_rad[gi],
        lon_rad=tr.lon_rad[gi],
        alt_m=tr.alt_m[gi],
        vel_ned_m_s=tr.vel_ned[gi],
        gyro_bias_rad_s=imu_out.gyro_bias_rad_s,
        accel_bias_m_s2=imu_out.accel_bias_m_s2,
        temperature_c=temp_imu,
        mag_hard_iron_gauss=mag_err.hard_iron_gauss,
        mag_soft_iron=mag_err.soft_iron,
        mag_disturbed=np.asarray(disturbed, dtype=bool),
        gyro_rad_s=gyro_true,
        accel_m_s2=accel_true,
        wind_ned_m_s=wind_grid[gi],
        airspeed_m_s=tas_grid[gi],
        throttle=thr_grid[gi] if thr_grid is not None else np.zeros(n_imu),
        current_a=cur_grid[gi] if cur_grid is not None else np.zeros(n_imu),
        gyro_drift_rad_s=drift,
    )

    t_end = float(t_imu[-1])
    windows = list(tr.windows)
    windows += [("mag_disturbance", e.start_s, e.start_s + e.duration_s) for e in sc.mag_disturbances]
    windows += [("vibration", e.start_s, e.start_s + e.duration_s) for e in sc.vibrations]
    windows += list(sc.windows)
    windows = sorted(
        ((lab, float(a), float(min(b, t_end))) for lab, a, b in windows if a < t_end),
        key=lambda w: (w[1], w[2]),
    )
    return SimulationRun(
        scenario=sc.name,
        seed=int(seed),
        vehicle=sc.vehicle,
        description=sc.description,
        duration_s=t_end,
        imu_rate_hz=float(imu_rate_hz),
        mag_rate_hz=float(mag_rate_hz),
        baro_rate_hz=float(baro_rate_hz),
        truth_rate_hz=float(grid_rate),
        site=SiteInfo(
            site.latitude_deg,
            site.longitude_deg,
            site.altitude_m,
            site.mag_field_ned_gauss,
            site.declination_deg,
            site.inclination_deg,
            site.field_strength_gauss,
            site.name,
            field_true,
            site.sea_level_pressure_pa,
        ),
        imu=ImuData(t_imu, imu_out.gyro_rad_s, imu_out.accel_m_s2, imu_out.temperature_c),
        mag=MagData(t_mag, mag_meas, m_body),
        baro=BaroData(
            t_baro,
            baro_p,
            baro_temp,
            baro_p_true,
            alt_baro,
            baro_fresh if baro_fresh is not None else np.ones(len(t_baro), dtype=bool),
            baro_when if baro_when is not None else t_baro,
        ),
        truth=truth,
        windows=windows,
        sensor_config=SensorConfig(
            imu_cfg,
            mag_cfg,
            baro_cfg,
            temp_cfg,
            imu_err,
            mag_err,
            temp_profile.ambient_c,
            tuple(vib_events),
            tuple(dist),
            ideal,
        ),
        initial_heading_rad=tr.initial_heading_rad,
        gnss=gnss,
        global_position=glob,
        airspeed=air,
        power_t_s=pw_t,
        power_current_a=pw_i,
        power_voltage_v=pw_v,
        power_throttle=pw_thr,
        new_models=new_models,
    )


def _interp_heading(run: SimulationRun, t: Array) -> Array:
    """Truth yaw (rad) at times ``t``, nearest IMU sample at or after t."""
    k = np.minimum(np.searchsorted(run.truth.t_s, t - 1e-9), len(run.truth.t_s) - 1)
    out: Array = run.truth.euler_rad[k, 2]
    return out


def _truth_at(tr: Trajectory, t: Array) -> dict[str, Array]:
    """Position, velocity and yaw at arbitrary times (linear in position/velocity, nlerp attitude)."""
    yaw = rot.quat_to_euler(_interp_quat(tr, t))[:, 2]
    vel = np.stack([np.interp(t, tr.t, tr.vel_ned[:, i]) for i in range(3)], axis=1)
    return {
        "lat": np.interp(t, tr.t, tr.lat_rad),
        "lon": np.interp(t, tr.t, tr.lon_rad),
        "alt": np.interp(t, tr.t, tr.alt_m),
        "vel": vel,
        "yaw": yaw,
    }


def _new_models(sc: Scenario, mag: MagConfig, baro: BaroConfig, imu: ImuConfig) -> tuple[str, ...]:
    """The opt-in models a scenario uses: they add MAVLink messages and truth CSV columns."""
    out = []
    if sc.drag_k_per_s > 0.0:
        out.append("rotor_drag")
    if sc.wind is not None:
        out.append("wind")
    if sc.gnss is not None:
        out.append("gnss" if sc.gnss.enabled else "gnss_off")
    if sc.airspeed is not None and sc.airspeed.enabled:
        out.append("airspeed")
    if sc.power is not None:
        out.append("power")
    if sc.gyro_drift is not None:
        out.append("gyro_drift")
    if sc.field_scale != 1.0 or sc.dip_offset_deg != 0.0:
        out.append("field_off_wmm")
    if any(v != 0.0 for v in mag.motor_mgauss_per_a):
        out.append("mag_motor_current")
    if baro.true_rate_hz > 0.0:
        out.append("baro_held")
    if baro.delay_s > 0.0:
        out.append("baro_delay")
    if imu.lpf_hz > 0.0:
        out.append("imu_lpf")
    if any(imu.motor_accel_bias_mg) or any(imu.motor_gyro_bias_dps):
        out.append("imu_motor_bias")
    if any(imu.lever_arm_m):
        out.append("imu_lever_arm")
    if sc.vehicle == "handheld":
        out.append("handheld")
    if any(v.throttle_scaled for v in sc.vibrations):
        out.append("motor_vibration")
    return tuple(out)
