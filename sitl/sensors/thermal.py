"""Board temperature seen by the IMU and baro dies.

Default: power-on at an ambient temperature drawn per seed, then self-heating of the board as a
first-order rise (typical flight controller: +5..8 degC over a few minutes) -> near-constant
25..35 degC. A scenario can instead give piecewise-linear knots (e.g. a thermal-chamber ramp).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TemperatureConfig:
    ambient_min_c: float = 24.0  # degC, power-on temperature range (uniform per seed)
    ambient_max_c: float = 28.0  # degC
    self_heating_c: float = 6.0  # degC, final rise from regulator/CPU heat
    self_heating_tau_s: float = 240.0  # s, first-order time constant of the rise
    knots: tuple[tuple[float, float], ...] | None = None  # ((t_s, degC), ...) overrides the model


@dataclass(frozen=True)
class TemperatureProfile:
    ambient_c: float
    cfg: TemperatureConfig

    def __call__(self, t_s: ArrayLike) -> Array:
        t = np.asarray(t_s, dtype=float)
        if self.cfg.knots:
            k = np.asarray(self.cfg.knots, dtype=float)
            return np.asarray(np.interp(t, k[:, 0], k[:, 1]), dtype=np.float64)
        rise = self.cfg.self_heating_c * (1.0 - np.exp(-t / self.cfg.self_heating_tau_s))
        return np.asarray(self.ambient_c + rise, dtype=np.float64)


def make_temperature_profile(cfg: TemperatureConfig, rng: np.random.Generator) -> TemperatureProfile:
    return TemperatureProfile(float(rng.uniform(cfg.ambient_min_c, cfg.ambient_max_c)), cfg)
