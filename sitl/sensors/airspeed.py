"""Pitot-static airspeed sensor (MS4525DO class, as on ArduPilot planes).

    q = 1/2 rho(h) V_tas^2 + offset + n,   EAS = sqrt(2 q / rho_0)

rho from the ISA troposphere at the true altitude (``sitl.atmosphere``), rho_0 = 1.225 kg/m^3.
Noise 1 Pa RMS (MS4525DO 14-bit over +/-1 psi is 0.84 Pa per count, plus turbulence at the probe).
The reported airspeed is the equivalent airspeed, as ArduPilot's VFR_HUD airspeed is (ARSPD_RATIO
calibrated); below ~1 m/s it reads 0 (negative q clipped).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import density_from_altitude
from ..scenario import AirspeedConfig

Array = NDArray[np.float64]

RHO0 = 1.225  # kg/m^3, ISA sea level


@dataclass(frozen=True)
class AirspeedSamples:
    t_s: Array
    diff_pressure_pa: Array
    eas_m_s: Array  # measured equivalent airspeed
    tas_true_m_s: Array  # truth


def simulate_airspeed(
    cfg: AirspeedConfig, t: Array, tas_m_s: Array, alt_m: Array, rng: np.random.Generator
) -> AirspeedSamples:
    rho = density_from_altitude(alt_m)
    q = 0.5 * rho * tas_m_s**2 + cfg.offset_pa + rng.standard_normal(len(t)) * cfg.noise_pa
    eas = np.sqrt(2.0 * np.maximum(q, 0.0) / RHO0)
    return AirspeedSamples(t, q, eas, tas_m_s)
