"""Barometer model (MS5611 / BMP280 class).

    p_meas = round(P_isa(h) + d(t) + n),   T_meas = round(T_board + offset + noise)

P_isa from the geometric altitude via the ISA troposphere (``sitl.atmosphere``); d is a slow
first-order Gauss-Markov drift (weather/thermal), n white noise.

Default numbers:
  noise 2.5 Pa RMS (~0.21 m)       (MS5611 RMS resolution 1.2 Pa at OSR 4096; prop wash/board on top)
  drift GM sigma 3 Pa (~0.25 m), tau 300 s
  resolution 1 Pa                  (MS5611 compensated output unit 0.01 mbar)
  temperature: board + 0.5 degC, 0.02 degC noise, 0.01 degC LSB (MS5611 TEMP unit)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import pressure_from_altitude
from .common import gauss_markov, round_to, spawn_rngs

Array = NDArray[np.float64]


@dataclass(frozen=True)
class BaroConfig:
    noise_pa: float = 2.5  # Pa RMS
    drift_gm_sigma_pa: float = 3.0  # Pa
    drift_gm_tau_s: float = 300.0  # s
    resolution_pa: float = 1.0  # Pa LSB (0: none)
    temperature_offset_c: float = 0.5  # degC, baro die vs IMU die
    temperature_noise_c: float = 0.02  # degC RMS
    temperature_resolution_c: float = 0.01  # degC LSB
    # > 0: the sensor makes new readings at this rate and the autopilot repeats the newest at the
    # output rate (ArduPilot SITL baro at 10 Hz, sent at 50 Hz in SCALED_PRESSURE). 0: all fresh.
    true_rate_hz: float = 0.0
    # The reading describes the height this long before its timestamp: conversion time plus the
    # autopilot's filtering (ArduPilot EKF3 assumes EK3_HGT_DELAY = 60 ms). 0: none.
    delay_s: float = 0.0


def ideal_baro_config(cfg: BaroConfig) -> BaroConfig:
    return replace(
        cfg, noise_pa=0.0, drift_gm_sigma_pa=0.0, resolution_pa=0.0, temperature_noise_c=0.0,
        temperature_resolution_c=0.0,
    )  # fmt: skip


@dataclass(frozen=True)
class BaroOutput:
    pressure_pa: Array
    temperature_c: Array
    pressure_true_pa: Array
    drift_pa: Array


def simulate_baro(
    cfg: BaroConfig,
    rate_hz: float,
    alt_m: Array,
    board_temp_c: Array,
    seq: np.random.SeedSequence,
    sea_level_pressure_pa: float = 101325.0,
) -> BaroOutput:
    n = len(alt_m)
    r_d, r_n, r_t = spawn_rngs(seq, 3)
    p_true = pressure_from_altitude(alt_m, sea_level_pressure_pa)
    drift = gauss_markov(r_d, n, 1.0 / rate_hz, cfg.drift_gm_sigma_pa, cfg.drift_gm_tau_s, dims=1)[:, 0]
    p = round_to(p_true + drift + r_n.standard_normal(n) * cfg.noise_pa, cfg.resolution_pa)
    temp = board_temp_c + cfg.temperature_offset_c + r_t.standard_normal(n) * cfg.temperature_noise_c
    return BaroOutput(p, round_to(temp, cfg.temperature_resolution_c), p_true, drift)
