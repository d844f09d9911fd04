"""Consumer magnetometer model (HMC5883L / IST8310 / QMC5883L class) and external disturbances.

    m_meas = sat(round( S (C_n^b m_n(t)) + h + n ))

m_n(t) is the site (WMM) field, modified during disturbance events; S is the soft-iron matrix
(symmetric, near identity), h the hard-iron offset, n white noise. The scenario's numbers are the
RESIDUAL errors after a typical compass calibration unless a scenario says otherwise (``hardiron``).

Default numbers:
  noise 2.5 mG RMS per axis       (HMC5883L datasheet noise floor 2 mG; board/current pickup on top)
  resolution 1/1090 G = 0.92 mG   (HMC5883L gain 1090 LSB/G, +/-1.3 G setting)
  saturation +/-1.88 G            (HMC5883L 12-bit output -2048..2047 at 1090 LSB/G)
  residual hard iron 10..20 mG    (uniform magnitude, uniform direction, per seed)
  soft iron: diagonal sigma 2 %, off-diagonal sigma 1 % (symmetric), per seed
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from ..scenario import MagDisturbanceEvent
from ..smooth import window
from .common import random_unit_vector, round_to

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MagConfig:
    noise_mgauss: float = 2.5  # mG RMS per axis
    resolution_mgauss: float = 1000.0 / 1090.0  # mG LSB (0: none)
    range_gauss: float = 2047.0 / 1090.0  # G saturation
    hard_iron_min_mgauss: float = 10.0  # mG, residual hard-iron magnitude range (per seed)
    hard_iron_max_mgauss: float = 20.0
    hard_iron_gauss: tuple[float, float, float] | None = None  # fixed vector overrides the random one
    soft_iron_diag_sigma: float = 0.02  # fraction
    soft_iron_offdiag_sigma: float = 0.01  # fraction
    soft_iron: tuple[tuple[float, float, float], ...] | None = None  # fixed 3x3 overrides the random one
    # Motor/ESC current interference, body frame, mG per amp of battery current (ArduPilot SITL
    # SIM_MAG_MOT): the field offset grows with throttle.
    motor_mgauss_per_a: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Each reading describes the field this long before its timestamp. ArduPilot SITL's RAW_IMU
    # compass reads 50 ms behind SIM_STATE (heading from the compass with the true tilt, against
    # the true yaw in 10 deg/s turns); ArduPilot's EKF3 assumes 60 ms (magDelay_ms).
    delay_s: float = 0.05


def ideal_mag_config(cfg: MagConfig) -> MagConfig:
    return replace(
        cfg,
        noise_mgauss=0.0,
        resolution_mgauss=0.0,
        range_gauss=math.inf,
        hard_iron_min_mgauss=0.0,
        hard_iron_max_mgauss=0.0,
        hard_iron_gauss=None,
        soft_iron_diag_sigma=0.0,
        soft_iron_offdiag_sigma=0.0,
        soft_iron=None,
        motor_mgauss_per_a=(0.0, 0.0, 0.0),
        delay_s=0.0,
    )


@dataclass(frozen=True)
class MagErrors:
    hard_iron_gauss: Array
    soft_iron: Array


def draw_mag_errors(cfg: MagConfig, rng: np.random.Generator) -> MagErrors:
    direction = random_unit_vector(rng)
    mag = rng.uniform(cfg.hard_iron_min_mgauss, cfg.hard_iron_max_mgauss) * 1e-3
    d = rng.normal(0.0, 1.0, 3) * cfg.soft_iron_diag_sigma
    o = rng.normal(0.0, 1.0, 3) * cfg.soft_iron_offdiag_sigma
    soft = np.eye(3) + np.diag(d)
    soft[0, 1] = soft[1, 0] = o[0]
    soft[0, 2] = soft[2, 0] = o[1]
    soft[1, 2] = soft[2, 1] = o[2]
    hard = np.array(cfg.hard_iron_gauss, dtype=float) if cfg.hard_iron_gauss is not None else direction * mag
    if cfg.soft_iron is not None:
        soft = np.array(cfg.soft_iron, dtype=float).reshape(3, 3)
    return MagErrors(hard, soft)


@dataclass(frozen=True)
class MagDisturbance:
    """A realised disturbance event (random axis drawn per seed)."""

    event: MagDisturbanceEvent
    axis: Array  # unit, perpendicular to the site field

    def weight(self, t: Array) -> Array:
        ev = self.event
        return window(t - ev.start_s, ev.duration_s, ev.ramp_s)[0] * (
            (t > ev.start_s) & (t < ev.start_s + ev.duration_s)
        )


def realise_disturbances(
    events: Sequence[MagDisturbanceEvent], field_ned: Array, rng: np.random.Generator
) -> list[MagDisturbance]:
    out = []
    for ev in events:
        a = np.cross(field_ned, random_unit_vector(rng))
        out.append(MagDisturbance(ev, a / np.linalg.norm(a)))
    return out


def earth_field(
    t: Array, field_ned: Array, disturbances: Sequence[MagDisturbance]
) -> tuple[Array, NDArray[np.bool_]]:
    """Field in NED at times ``t`` (n, 3) and a bool "disturbed" flag (n,)."""
    m = np.tile(field_ned, (len(t), 1))
    disturbed = np.zeros(len(t), dtype=bool)
    for d in disturbances:
        w = d.weight(t)
        disturbed |= w > 0
        ang = math.radians(d.event.angle_deg) * w
        k = d.axis
        # Rodrigues rotation about k (perpendicular to m), then scaling.
        c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
        m = m * c + np.cross(k, m) * s + np.outer(m @ k, k) * (1 - c)
        m = m * (1.0 + d.event.strength_frac * w)[:, None]
    return m, disturbed


def simulate_mag(
    cfg: MagConfig,
    err: MagErrors,
    field_body: Array,
    rng: np.random.Generator,
    extra_gauss: Array | None = None,
) -> Array:
    """``extra_gauss`` (M, 3): an additive body-frame field at the sensor (motor current)."""
    n = len(field_body)
    y = (
        field_body @ err.soft_iron.T
        + err.hard_iron_gauss
        + rng.standard_normal((n, 3)) * cfg.noise_mgauss * 1e-3
    )
    if extra_gauss is not None:
        y = y + extra_gauss
    y = round_to(y, cfg.resolution_mgauss * 1e-3)
    return np.clip(y, -cfg.range_gauss, cfg.range_gauss)
