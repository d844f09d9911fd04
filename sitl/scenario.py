"""Scenario files: TOML data describing site, vehicle, motion segments, events and sensor overrides.

Scenarios live in ``sitl/scenarios/NAME.toml`` (package data). A file may also be given by path.
See ``sitl/README.md`` for the format; unknown keys are rejected so typos do not pass silently.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

VEHICLES = ("multirotor", "fixedwing", "handheld")

# Allowed keys per segment type (besides "type", "duration_s" and "label").
SEGMENT_KEYS: dict[str, frozenset[str]] = {
    "hold": frozenset(),
    "accelerate": frozenset({"vn", "ve", "vd", "forward", "right"}),
    "yaw": frozenset({"delta_deg", "heading_deg"}),
    "turn": frozenset({"delta_deg"}),
    "spin": frozenset({"rate_dps", "ramp_s"}),
    "bank_turn": frozenset({"bank_deg", "roll_s"}),
    "move": frozenset({"north_m", "east_m", "down_m", "forward_m", "right_m"}),
    "climb": frozenset({"height_m"}),
    "random": frozenset(
        {"tilt_deg", "period_s", "yaw_deg", "vertical_m", "drift_m", "drift_period_s", "ramp_s"}
    ),
    # Hand-held calibration motions (an attitude offset on top of the physics attitude, on the ground):
    "orient": frozenset({"roll_deg", "pitch_deg"}),
    "tumble": frozenset({"roll_rate_dps", "pitch_rate_dps", "yaw_rate_dps", "ramp_s"}),
    # Hand-held shaking: translation sinusoids per NED axis plus a small attitude wobble.
    "shake": frozenset({"accel_m_s2", "freq_hz", "wobble_deg", "wobble_hz", "ramp_s"}),
}
# Segment parameters that are lists of numbers (all others are scalars).
VECTOR_PARAMS = frozenset({"accel_m_s2", "freq_hz"})

MAG_DISTURBANCE_KEYS = frozenset({"start_s", "duration_s", "ramp_s", "strength_frac", "angle_deg"})
VIBRATION_KEYS = frozenset(
    {"start_s", "duration_s", "ramp_s", "lines", "freq_wobble_frac", "wobble_period_s", "throttle_scaled"}
)


class ScenarioError(ValueError):
    """A scenario file is malformed."""


@dataclass(frozen=True)
class Site:
    """Where the vehicle is. The field is the WMM value hard-coded in the scenario (NED, gauss)."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    mag_field_ned_gauss: Array
    name: str = ""
    sea_level_pressure_pa: float = 101325.0  # the day's QNH (standard: pressure altitude = AMSL)

    @property
    def field_strength_gauss(self) -> float:
        return float(np.linalg.norm(self.mag_field_ned_gauss))

    @property
    def declination_deg(self) -> float:
        m = self.mag_field_ned_gauss
        return math.degrees(math.atan2(m[1], m[0]))

    @property
    def inclination_deg(self) -> float:
        m = self.mag_field_ned_gauss
        return math.degrees(math.atan2(m[2], math.hypot(m[0], m[1])))


@dataclass(frozen=True)
class Segment:
    kind: str
    duration_s: float
    params: dict[str, Any]  # floats; tuples of floats for VECTOR_PARAMS
    label: str | None = None


@dataclass(frozen=True)
class MagDisturbanceEvent:
    """External field perturbation in the earth frame: the field is scaled by ``1 + strength_frac`` and
    rotated by ``angle_deg`` about a random axis perpendicular to it; s7 ramps of ``ramp_s``."""

    start_s: float
    duration_s: float
    ramp_s: float = 1.0
    strength_frac: float = 0.3
    angle_deg: float = 20.0


@dataclass(frozen=True)
class VibrationLine:
    freq_hz: float
    accel_amp_m_s2: tuple[float, float, float]
    gyro_amp_dps: tuple[float, float, float]


@dataclass(frozen=True)
class VibrationEvent:
    """Motor vibration seen by the IMU: sinusoidal lines (amplitudes per body axis) with slow
    frequency wobble, enveloped by s7 ramps (spin-up/spin-down)."""

    start_s: float
    duration_s: float
    lines: tuple[VibrationLine, ...]
    ramp_s: float = 2.0
    freq_wobble_frac: float = 0.03
    wobble_period_s: float = 7.0
    # True: motor lines; frequency scales with sqrt(throttle / hover throttle) (rpm, as thrust ~ rpm^2)
    # and amplitude with throttle / hover throttle (imbalance force ~ rpm^2); zero while disarmed.
    throttle_scaled: bool = False


@dataclass(frozen=True)
class WindConfig:
    """Mean wind plus smooth turbulence (sum of sinusoids, periods log-spaced), NED, m/s."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_sigma_m_s: float = 0.0  # horizontal RMS per axis; vertical gets half
    turbulence_min_period_s: float = 2.0
    turbulence_max_period_s: float = 60.0
    profile_height_m: float = 0.0
    """0: the same wind at every height. > 0: the wind (mean and turbulence) grows as
    sqrt(h / profile_height_m) below that height above the ground, as ArduPilot's SITL has it
    (SIM_WIND_T = 0, SIM_WIND_T_ALT, 60 m by default): shear near the ground."""
    profile_roughness_m: float = 0.0
    """> 0 (with profile_height_m): the logarithmic law of the neutral surface layer instead,
    ln(h / z0) / ln(profile_height_m / z0) with z0 this roughness length (0.03 m open grass,
    0.1 m crops, 0.5-1 m suburbs; WMO guide), and no wind below z0. Its shear, proportional to 1 / h,
    grows faster toward the ground than the sqrt profile's."""


@dataclass(frozen=True)
class GnssConfig:
    """u-blox M8N-class receiver as an autopilot reports it (GPS_RAW_INT)."""

    enabled: bool = True
    rate_hz: float = 5.0
    lag_s: float = 0.1  # fix describes the state lag_s earlier (ArduPilot SIM_GPS_LAG_MS default 100)
    pos_gm_sigma_h_m: float = 0.5  # slow position error per horizontal axis (GM)
    pos_gm_sigma_v_m: float = 1.0
    pos_gm_tau_s: float = 60.0
    pos_noise_m: float = 0.1  # white, per axis
    vel_noise_m_s: float = 0.05  # white horizontal per axis; vertical x 1.5
    h_acc_m: float = 0.8  # reported accuracies
    v_acc_m: float = 1.4
    vel_acc_m_s: float = 0.15
    hdop: float = 0.8
    vdop: float = 1.3
    satellites: int = 14
    fix_type: int = 3  # GPS_FIX_TYPE_3D_FIX
    outages: tuple[tuple[float, float], ...] = ()  # (start_s, end_s): fix_type 1, no new fixes
    global_position_rate_hz: float = 10.0  # GLOBAL_POSITION_INT (the autopilot's EKF output)
    global_heading_error_deg: float = 1.0  # GM sigma of its hdg (tau = pos_gm_tau_s)


@dataclass(frozen=True)
class AirspeedConfig:
    """Pitot-static differential pressure sensor (MS4525DO class)."""

    enabled: bool = True
    rate_hz: float = 10.0  # airspeed samples, VFR_HUD and SCALED_PRESSURE2
    noise_pa: float = 1.0
    offset_pa: float = 0.0  # residual zero offset after the power-on calibration


@dataclass(frozen=True)
class PowerConfig:
    """Throttle and battery current of a multirotor (shown in SYS_STATUS, drives mag interference)."""

    hover_throttle: float = 0.4  # ArduCopter MOT_THST_HOVER class value
    idle_throttle: float = 0.08  # armed on the ground, motors at spin-min
    hover_current_a: float = 18.0  # at the hover thrust
    avionics_current_a: float = 0.6
    battery_voltage_v: float = 16.2  # 4S, loaded
    internal_resistance_ohm: float = 0.02
    rate_hz: float = 2.0  # SYS_STATUS


@dataclass(frozen=True)
class DriftConfig:
    """ArduPilot SITL common-mode gyro drift: a triangle wave of slope speed, half-period time."""

    speed_dps_per_min: float = 0.05  # SIM_DRIFT_SPEED
    time_min: float = 5.0  # SIM_DRIFT_TIME


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    vehicle: str
    duration_s: float
    site: Site
    segments: tuple[Segment, ...]
    mag_disturbances: tuple[MagDisturbanceEvent, ...] = ()
    vibrations: tuple[VibrationEvent, ...] = ()
    windows: tuple[tuple[str, float, float], ...] = ()
    sensors: dict[str, dict[str, Any]] = field(default_factory=dict)
    temperature: dict[str, Any] = field(default_factory=dict)
    initial_heading_deg: float | None = None
    ground_tilt_deg: float = 1.5
    trim_pitch_deg: float = 0.0
    # Opt-in models (None / 0: off, and the scenario's output is what it was before they existed).
    drag_k_per_s: float = 0.0  # rotor drag: body-x/y specific force = -k v_air (multirotor)
    drag_thrust_exponent: float = 0.0  # k grows as (T / T_hover) ** this (0: constant, as before)
    wind: WindConfig | None = None
    gnss: GnssConfig | None = None
    airspeed: AirspeedConfig | None = None
    power: PowerConfig | None = None
    gyro_drift: DriftConfig | None = None
    rates: dict[str, float] = field(default_factory=dict)  # default imu_hz / mag_hz / baro_hz
    field_scale: float = 1.0  # true field strength / the WMM's (site.mag_field_ned_gauss)
    dip_offset_deg: float = 0.0  # true |inclination| - the WMM's

    @property
    def segments_duration_s(self) -> float:
        return float(sum(s.duration_s for s in self.segments))


def _check_keys(where: str, got: dict[str, Any], allowed: frozenset[str] | set[str]) -> None:
    extra = set(got) - set(allowed)
    if extra:
        raise ScenarioError(f"{where}: unknown key(s) {sorted(extra)}; allowed {sorted(allowed)}")


def _parse_segments(raw: list[Any], where: str) -> list[Segment]:
    out: list[Segment] = []
    for i, item in enumerate(raw):
        w = f"{where}[{i}]"
        if not isinstance(item, dict) or "type" not in item:
            raise ScenarioError(f"{w}: each segment needs a 'type'")
        kind = item["type"]
        if kind == "repeat":
            _check_keys(w, item, {"type", "count", "segments"})
            inner = _parse_segments(item["segments"], w + ".segments")
            out.extend(inner * int(item["count"]))
            continue
        if kind not in SEGMENT_KEYS:
            raise ScenarioError(f"{w}: unknown segment type {kind!r}; known {sorted(SEGMENT_KEYS)} + repeat")
        _check_keys(w, item, SEGMENT_KEYS[kind] | {"type", "duration_s", "label"})
        dur = float(item.get("duration_s", 0.0))
        if not dur > 0:
            raise ScenarioError(f"{w}: duration_s must be > 0")
        params: dict[str, Any] = {}
        for k, v in item.items():
            if k in ("type", "duration_s", "label"):
                continue
            params[k] = tuple(float(x) for x in v) if k in VECTOR_PARAMS else float(v)
        out.append(Segment(kind, dur, params, item.get("label")))
    return out


def _parse_vibration(d: dict[str, Any], where: str) -> VibrationEvent:
    _check_keys(where, d, VIBRATION_KEYS | {"type"})
    lines = []
    for row in d["lines"]:
        if len(row) != 7:
            raise ScenarioError(
                f"{where}: a vibration line is [freq_hz, ax, ay, az (m/s^2), gx, gy, gz (deg/s)]"
            )
        r = [float(v) for v in row]
        lines.append(VibrationLine(r[0], (r[1], r[2], r[3]), (r[4], r[5], r[6])))
    kw = {k: float(v) for k, v in d.items() if k not in ("type", "lines", "throttle_scaled")}
    return VibrationEvent(lines=tuple(lines), throttle_scaled=bool(d.get("throttle_scaled", False)), **kw)


def _parse_table(cls: Any, raw: Any, where: str) -> Any:
    """A TOML table into the frozen config dataclass ``cls`` (unknown keys rejected)."""
    if not isinstance(raw, dict):
        raise ScenarioError(f"{where}: expected a table")
    names = set(cls.__dataclass_fields__)
    _check_keys(where, raw, names)
    kw: dict[str, Any] = {}
    for k, v in raw.items():
        if isinstance(v, list):
            v = tuple(tuple(float(y) for y in x) if isinstance(x, list) else float(x) for x in v)
        kw[k] = v
    return cls(**kw)


def parse_scenario(data: dict[str, Any], name: str) -> Scenario:
    """Validate a TOML document (already parsed) into a :class:`Scenario`."""
    top = {
        "name", "description", "vehicle", "duration_s", "site", "segments", "events", "windows",
        "sensors", "temperature", "initial_heading_deg", "ground_tilt_deg", "trim_pitch_deg",
        "drag_k_per_s", "drag_thrust_exponent", "wind", "gnss", "airspeed", "power", "gyro_drift", "rates",
    }  # fmt: skip
    _check_keys(name, data, top)
    vehicle = data.get("vehicle", "multirotor")
    if vehicle not in VEHICLES:
        raise ScenarioError(f"{name}: vehicle must be one of {VEHICLES}")
    s = data["site"]
    _check_keys(
        name + ".site",
        s,
        {"name", "latitude_deg", "longitude_deg", "altitude_m", "mag_field_ned_gauss", "field_scale",
         "dip_offset_deg", "sea_level_pressure_pa"},
    )  # fmt: skip
    site = Site(
        float(s["latitude_deg"]),
        float(s["longitude_deg"]),
        float(s["altitude_m"]),
        np.array(s["mag_field_ned_gauss"], dtype=float),
        str(s.get("name", "")),
        float(s.get("sea_level_pressure_pa", 101325.0)),
    )
    segments = _parse_segments(data["segments"], name + ".segments")
    if not segments or segments[0].kind != "hold" or segments[0].duration_s < 10.0:
        raise ScenarioError(f"{name}: the first segment must be a 'hold' of at least 10 s on the ground")
    mag_ev: list[MagDisturbanceEvent] = []
    vib_ev: list[VibrationEvent] = []
    for i, ev in enumerate(data.get("events", [])):
        w = f"{name}.events[{i}]"
        kind = ev.get("type")
        if kind == "mag_disturbance":
            _check_keys(w, ev, MAG_DISTURBANCE_KEYS | {"type"})
            mag_ev.append(MagDisturbanceEvent(**{k: float(v) for k, v in ev.items() if k != "type"}))
        elif kind == "vibration":
            vib_ev.append(_parse_vibration(ev, w))
        else:
            raise ScenarioError(f"{w}: unknown event type {kind!r} (mag_disturbance, vibration)")
    windows = []
    for i, wd in enumerate(data.get("windows", [])):
        _check_keys(f"{name}.windows[{i}]", wd, {"label", "start_s", "end_s"})
        windows.append((str(wd["label"]), float(wd["start_s"]), float(wd["end_s"])))
    sensors = data.get("sensors", {})
    _check_keys(name + ".sensors", sensors, {"imu", "mag", "baro"})
    seg_total = float(sum(sg.duration_s for sg in segments))
    duration = float(data.get("duration_s", seg_total))
    heading = data.get("initial_heading_deg")
    opt: dict[str, Any] = {}
    for key, cls in (
        ("wind", WindConfig), ("gnss", GnssConfig), ("airspeed", AirspeedConfig), ("power", PowerConfig),
        ("gyro_drift", DriftConfig),
    ):  # fmt: skip
        if key in data:
            opt[key] = _parse_table(cls, data[key], f"{name}.{key}")
    rates = dict(data.get("rates", {}))
    _check_keys(name + ".rates", rates, {"imu_hz", "mag_hz", "baro_hz"})
    wind = opt.get("wind")
    if wind is not None and wind.profile_roughness_m != 0.0 and not (
        0.0 < wind.profile_roughness_m < wind.profile_height_m
    ):
        raise ScenarioError(f"{name}.wind: profile_roughness_m must be > 0 and below profile_height_m")
    if opt.get("wind") is not None and vehicle == "fixedwing":
        raise ScenarioError(f"{name}: wind is modelled for multirotor and handheld vehicles only")
    drag = float(data.get("drag_k_per_s", 0.0))
    if drag and vehicle != "multirotor":
        raise ScenarioError(f"{name}: drag_k_per_s applies to a multirotor")
    if any(v.throttle_scaled for v in vib_ev) and "power" not in opt:
        raise ScenarioError(f"{name}: throttle_scaled vibration needs a [power] table")
    return Scenario(
        name=str(data.get("name", name)),
        description=str(data.get("description", "")),
        vehicle=vehicle,
        duration_s=duration,
        site=site,
        segments=tuple(segments),
        mag_disturbances=tuple(mag_ev),
        vibrations=tuple(vib_ev),
        windows=tuple(windows),
        sensors={k: dict(v) for k, v in sensors.items()},
        temperature=dict(data.get("temperature", {})),
        initial_heading_deg=None if heading is None else float(heading),
        ground_tilt_deg=float(data.get("ground_tilt_deg", 1.5)),
        trim_pitch_deg=float(data.get("trim_pitch_deg", 0.0)),
        drag_k_per_s=drag,
        drag_thrust_exponent=float(data.get("drag_thrust_exponent", 0.0)),
        rates={k: float(v) for k, v in rates.items()},
        field_scale=float(s.get("field_scale", 1.0)),
        dip_offset_deg=float(s.get("dip_offset_deg", 0.0)),
        **opt,
    )


def scenario_names() -> list[str]:
    """Names of the built-in scenarios (sorted)."""
    files = resources.files("sitl").joinpath("scenarios").iterdir()
    return sorted(f.name[: -len(".toml")] for f in files if f.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        return parse_scenario(tomllib.loads(p.read_text(encoding="utf-8")), p.stem)
    name = str(name_or_path)
    if name not in scenario_names():
        raise KeyError(f"unknown scenario {name!r}; built-in: {', '.join(scenario_names())}")
    text = resources.files("sitl").joinpath("scenarios", name + ".toml").read_text(encoding="utf-8")
    return parse_scenario(tomllib.loads(text), name)
