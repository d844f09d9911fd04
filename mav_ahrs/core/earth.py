"""WGS-84 earth model for local-level NED mechanisation.

Constants: NIMA TR8350.2 (WGS-84), also tabulated in Groves, *Principles of GNSS,
Inertial and Multisensor Integrated Navigation Systems*, 2nd ed., ch. 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SEMI_MAJOR_AXIS_M = 6378137.0
FLATTENING = 1.0 / 298.257223563
ECCENTRICITY_SQ = FLATTENING * (2.0 - FLATTENING)
EARTH_RATE_RAD_S = 7.292115e-5
# Somigliana normal gravity constants (TR8350.2 eq. 4-1).
GRAVITY_EQUATOR_M_S2 = 9.7803253359
SOMIGLIANA_K = 0.00193185265241
# m = omega^2 a^2 b / GM, used in the free-air height correction (TR8350.2 eq. 4-3).
GRAVITY_M_RATIO = 0.00344978650684


@dataclass(frozen=True, slots=True)
class LocalEarth:
    """Earth quantities at one position, cached at filter rate (they change slowly)."""

    latitude_rad: float
    height_m: float
    meridian_radius_m: float  # R_M (north-south curvature)
    transverse_radius_m: float  # R_N (east-west, prime vertical)
    gravity_m_s2: float  # normal gravity magnitude, acting along +D
    earth_rate_ned: tuple[float, float, float]  # omega_ie^n
    gravity_height_gradient: float  # d(gravity)/d(height), 1/s^2 (negative)
    tan_latitude: float
    cos_latitude: float


def radii_of_curvature(latitude_rad: float) -> tuple[float, float]:
    """(R_M, R_N) in metres."""
    s2 = math.sin(latitude_rad) ** 2
    d = 1.0 - ECCENTRICITY_SQ * s2
    r_n = SEMI_MAJOR_AXIS_M / math.sqrt(d)
    r_m = SEMI_MAJOR_AXIS_M * (1.0 - ECCENTRICITY_SQ) / (d * math.sqrt(d))
    return r_m, r_n


def normal_gravity(latitude_rad: float, height_m: float) -> float:
    """Magnitude of normal gravity (m/s^2) at geodetic latitude and ellipsoidal height."""
    s2 = math.sin(latitude_rad) ** 2
    g0 = GRAVITY_EQUATOR_M_S2 * (1.0 + SOMIGLIANA_K * s2) / math.sqrt(1.0 - ECCENTRICITY_SQ * s2)
    a = SEMI_MAJOR_AXIS_M
    k1 = 2.0 / a * (1.0 + FLATTENING + GRAVITY_M_RATIO - 2.0 * FLATTENING * s2)
    return g0 * (1.0 - k1 * height_m + 3.0 * height_m * height_m / (a * a))


def normal_gravity_height_gradient(latitude_rad: float, height_m: float) -> float:
    """d(normal_gravity)/d(height) in 1/s^2; about -3.086e-6 (the free-air gradient)."""
    s2 = math.sin(latitude_rad) ** 2
    g0 = GRAVITY_EQUATOR_M_S2 * (1.0 + SOMIGLIANA_K * s2) / math.sqrt(1.0 - ECCENTRICITY_SQ * s2)
    a = SEMI_MAJOR_AXIS_M
    k1 = 2.0 / a * (1.0 + FLATTENING + GRAVITY_M_RATIO - 2.0 * FLATTENING * s2)
    return g0 * (-k1 + 6.0 * height_m / (a * a))


def earth_rate_ned(latitude_rad: float, enabled: bool = True) -> tuple[float, float, float]:
    """omega_ie^n: earth rotation seen in the local NED frame."""
    if not enabled:
        return (0.0, 0.0, 0.0)
    return (EARTH_RATE_RAD_S * math.cos(latitude_rad), 0.0, -EARTH_RATE_RAD_S * math.sin(latitude_rad))


def transport_rate_ned(
    latitude_rad: float, height_m: float, v_north: float, v_east: float, r_m: float, r_n: float
) -> tuple[float, float, float]:
    """omega_en^n: rotation of the NED frame as it is carried over the curved earth."""
    re = r_n + height_m
    return (v_east / re, -v_north / (r_m + height_m), -v_east * math.tan(latitude_rad) / re)


def local_earth(latitude_rad: float, height_m: float, earth_rate_enabled: bool = True) -> LocalEarth:
    r_m, r_n = radii_of_curvature(latitude_rad)
    return LocalEarth(
        latitude_rad=latitude_rad,
        height_m=height_m,
        meridian_radius_m=r_m,
        transverse_radius_m=r_n,
        gravity_m_s2=normal_gravity(latitude_rad, height_m),
        earth_rate_ned=earth_rate_ned(latitude_rad, earth_rate_enabled),
        gravity_height_gradient=normal_gravity_height_gradient(latitude_rad, height_m),
        tan_latitude=math.tan(latitude_rad),
        cos_latitude=math.cos(latitude_rad),
    )
