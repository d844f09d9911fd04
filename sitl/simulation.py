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
from .scenario import Scenario, VibrationEvent, load_scenario
from .sensors.baro import BaroConfig, ideal_baro_config, simulate_baro
from .sensors.common import spawn_rngs
from .sensors.imu import ImuConfig, ImuErrors, draw_imu_errors, ideal_imu_config, simulate_imu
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
    imu_rate_hz: float = 200.0,
    mag_rate_hz: float = 50.0,
    baro_rate_hz: float = 25.0,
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
    """
    sc: Scenario = load_scenario(scenario)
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

    m = max(1, math.ceil(truth_rate_hz / imu_rate_hz - 1e-9))
    grid_rate = imu_rate_hz * m
    t_imu = _sample_times(imu_rate_hz, dur)
    n_imu = len(t_imu)
    tr = build_trajectory(sc, n_imu * m, grid_rate, r_traj)

    gyro_sub, accel_sub = kinematic_imu(tr)
    gyro_true = gyro_sub[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
    accel_true = accel_sub[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
    vib_events = () if ideal else sc.vibrations
    if vib_events:
        vib_a, vib_g = vibration_step_means(vib_events, tr.t, r_vib)
        gyro_in = gyro_true + vib_g[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
        accel_in = accel_true + vib_a[: n_imu * m].reshape(n_imu, m, 3).mean(axis=1)
    else:
        gyro_in, accel_in = gyro_true, accel_true

    temp_profile = make_temperature_profile(temp_cfg, r_temp)
    temp_imu = temp_profile(t_imu)
    imu_err = draw_imu_errors(imu_cfg, r_imu_p)
    imu_out = simulate_imu(imu_cfg, imu_err, imu_rate_hz, gyro_in, accel_in, temp_imu, s_imu_s)

    site = sc.site
    dist = realise_disturbances(sc.mag_disturbances, site.mag_field_ned_gauss, r_dist)
    t_mag = _sample_times(mag_rate_hz, dur)
    m_ned, _ = earth_field(t_mag, site.mag_field_ned_gauss, dist)
    m_body = rot.rotate_inverse(_interp_quat(tr, t_mag), m_ned)
    mag_err = draw_mag_errors(mag_cfg, r_mag_p)
    mag_meas = simulate_mag(mag_cfg, mag_err, m_body, r_mag_s)

    t_baro = _sample_times(baro_rate_hz, dur)
    alt_baro = np.interp(t_baro, tr.t, tr.alt_m)
    baro_out = simulate_baro(baro_cfg, baro_rate_hz, alt_baro, temp_profile(t_baro), s_baro)

    gi = np.arange(1, n_imu + 1) * m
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
        ),  # fmt: skip
        imu=ImuData(t_imu, imu_out.gyro_rad_s, imu_out.accel_m_s2, imu_out.temperature_c),
        mag=MagData(t_mag, mag_meas, m_body),
        baro=BaroData(
            t_baro, baro_out.pressure_pa, baro_out.temperature_c, baro_out.pressure_true_pa, alt_baro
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
        ),  # fmt: skip
        initial_heading_rad=tr.initial_heading_rad,
    )
