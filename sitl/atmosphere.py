"""ISA troposphere used by the barometer model.

The estimator's paper gives altitude from pressure (its eq. 3) as
``H = 44330.769 * (1 - (P / 101325)^0.19026)`` with ``H`` geopotential metres; the simulator needs
the inverse (pressure from altitude). Geometric height ``h`` and geopotential height ``H`` are
related by ``H = R h / (R + h)`` with the ISA effective earth radius ``R = 6356766 m``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

P0_PA = 101325.0  # ISA sea-level pressure
T0_K = 288.15  # ISA sea-level temperature
H_SCALE_M = 44330.769  # T0 / lapse rate (288.15 / 0.0065)
EXPONENT = 0.19026  # R_air * lapse / g0
R_GEOPOT_M = 6356766.0  # ISA earth radius for geopotential height


def geopotential_from_geometric(h_m: ArrayLike) -> Array:
    h = np.asarray(h_m, dtype=float)
    out: Array = R_GEOPOT_M * h / (R_GEOPOT_M + h)
    return out


def geometric_from_geopotential(hgp_m: ArrayLike) -> Array:
    hgp = np.asarray(hgp_m, dtype=float)
    out: Array = R_GEOPOT_M * hgp / (R_GEOPOT_M - hgp)
    return out


def pressure_from_altitude(h_m: ArrayLike, sea_level_pressure_pa: float = P0_PA) -> Array:
    """Static pressure (Pa) at geometric altitude ``h_m`` (m AMSL) in the ISA troposphere, on a day
    whose mean-sea-level pressure is ``sea_level_pressure_pa`` (QNH; ISA temperatures). Off the
    standard 101325 Pa, the pressure altitude a barometer reads is off the AMSL height: about 8 m a
    hPa near the ground."""
    hgp = geopotential_from_geometric(h_m)
    return sea_level_pressure_pa * (1.0 - hgp / H_SCALE_M) ** (1.0 / EXPONENT)


def altitude_from_pressure(p_pa: ArrayLike) -> Array:
    """Geometric altitude (m) from pressure: eq. 3 then geopotential -> geometric."""
    hgp = H_SCALE_M * (1.0 - (np.asarray(p_pa, dtype=float) / P0_PA) ** EXPONENT)
    return geometric_from_geopotential(hgp)


def isa_temperature_c(h_m: ArrayLike) -> Array:
    """ISA outside-air temperature (degC) at geometric altitude, troposphere lapse 6.5 K/km."""
    return T0_K - 273.15 - 0.0065 * geopotential_from_geometric(h_m)


R_AIR = 287.05287  # J/(kg K), ISA specific gas constant of dry air


def density_from_altitude(h_m: ArrayLike) -> Array:
    """ISA air density (kg/m^3) at geometric altitude: rho = P / (R T)."""
    t_k = isa_temperature_c(h_m) + 273.15
    return pressure_from_altitude(h_m) / (R_AIR * t_k)
