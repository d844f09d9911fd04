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

VEHICLES = ("multirotor", "fixedwing")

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
}

MAG_DISTURBANCE_KEYS = frozenset({"start_s", "duration_s", "ramp_s", "strength_frac", "angle_deg"})
VIBRATION_KEYS = frozenset(
    {"start_s", "duration_s", "ramp_s", "lines", "freq_wobble_frac", "wobble_period_s"}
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
    params: dict[str, float]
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
        params = {k: float(v) for k, v in item.items() if k not in ("type", "duration_s", "label")}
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
    kw = {k: float(v) for k, v in d.items() if k not in ("type", "lines")}
    return VibrationEvent(lines=tuple(lines), **kw)


def parse_scenario(data: dict[str, Any], name: str) -> Scenario:
    """Validate a TOML document (already parsed) into a :class:`Scenario`."""
    top = {
        "name", "description", "vehicle", "duration_s", "site", "segments", "events", "windows",
        "sensors", "temperature", "initial_heading_deg", "ground_tilt_deg", "trim_pitch_deg",
    }  # fmt: skip
    _check_keys(name, data, top)
    vehicle = data.get("vehicle", "multirotor")
    if vehicle not in VEHICLES:
        raise ScenarioError(f"{name}: vehicle must be one of {VEHICLES}")
    s = data["site"]
    _check_keys(
        name + ".site", s, {"name", "latitude_deg", "longitude_deg", "altitude_m", "mag_field_ned_gauss"}
    )
    site = Site(
        float(s["latitude_deg"]),
        float(s["longitude_deg"]),
        float(s["altitude_m"]),
        np.array(s["mag_field_ned_gauss"], dtype=float),
        str(s.get("name", "")),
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
