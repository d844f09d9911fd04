"""Barometric altitude: the paper's eq. 3 with pressure in pascals (the paper says bar; that is a typo).

ISA troposphere (valid below 11 km geopotential):
    H = 44330.769 * (1 - (P / 101325) ** 0.19026)        geopotential altitude, m'
    h = R * H / (R - H),  R = 6356766 m                    geometric altitude, m
The constants are the paper's; they match the U.S. Standard Atmosphere 1976 troposphere
(T0 = 288.15 K, lapse 6.5 K/km, 0.19026 = R*L/(g0*M)).
"""

from __future__ import annotations

import math

SEA_LEVEL_PRESSURE_PA = 101325.0
ISA_SCALE_HEIGHT_M = 44330.769
ISA_EXPONENT = 0.19026
EARTH_RADIUS_GEOPOTENTIAL_M = 6356766.0
TROPOPAUSE_GEOPOTENTIAL_M = 11000.0


def geopotential_from_pressure(pressure_pa: float) -> float:
    return ISA_SCALE_HEIGHT_M * (1.0 - math.pow(pressure_pa / SEA_LEVEL_PRESSURE_PA, ISA_EXPONENT))


def geometric_from_geopotential(geopotential_m: float) -> float:
    return EARTH_RADIUS_GEOPOTENTIAL_M * geopotential_m / (EARTH_RADIUS_GEOPOTENTIAL_M - geopotential_m)


def altitude_from_pressure(pressure_pa: float) -> float:
    """Geometric pressure altitude (m) from static pressure (Pa): eq. 3 plus the geopotential step."""
    return geometric_from_geopotential(geopotential_from_pressure(pressure_pa))


def pressure_from_altitude(altitude_m: float) -> float:
    """Inverse of :func:`altitude_from_pressure`."""
    geopotential = EARTH_RADIUS_GEOPOTENTIAL_M * altitude_m / (EARTH_RADIUS_GEOPOTENTIAL_M + altitude_m)
    return SEA_LEVEL_PRESSURE_PA * math.pow(1.0 - geopotential / ISA_SCALE_HEIGHT_M, 1.0 / ISA_EXPONENT)
