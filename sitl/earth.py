"""WGS-84 earth model for the truth generator (independent of the estimator's own).

Constants: NIMA TR8350.2, "Department of Defense World Geodetic System 1984", 3rd ed. (2000),
tables 3.1-3.4 (defining and derived parameters); normal gravity: Somigliana closed form
(TR8350.2 eq. 4-1) with the ellipsoidal free-air correction to second order in h (eq. 4-3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

A = 6378137.0  # semi-major axis, m (defining)
F = 1.0 / 298.257223563  # flattening (defining)
OMEGA_E = 7.292115e-5  # earth rotation rate, rad/s (defining)
GM = 3.986004418e14  # geocentric gravitational constant, m^3/s^2 (defining)
E2 = 6.69437999014e-3  # first eccentricity squared (derived)
B = 6356752.3142  # semi-minor axis, m (derived)
GAMMA_E = 9.7803253359  # normal gravity at the equator, m/s^2
GAMMA_P = 9.8321849378  # normal gravity at the poles, m/s^2
K_SOMIGLIANA = 0.00193185265241  # (b*gamma_p)/(a*gamma_e) - 1
M_RATIO = 0.00344978650684  # omega^2 a^2 b / GM


def radii(lat_rad: ArrayLike) -> tuple[Array, Array]:
    """Meridian (north-south) radius R_M and prime-vertical radius R_N of curvature, m."""
    s2 = np.sin(np.asarray(lat_rad, dtype=float)) ** 2
    d = 1.0 - E2 * s2
    return A * (1.0 - E2) / d**1.5, A / np.sqrt(d)


def normal_gravity(lat_rad: ArrayLike, h_m: ArrayLike) -> Array:
    """Magnitude of WGS-84 normal gravity (gravitation + centrifugal), m/s^2, along the ellipsoid normal."""
    s2 = np.sin(np.asarray(lat_rad, dtype=float)) ** 2
    h = np.asarray(h_m, dtype=float)
    g0 = GAMMA_E * (1.0 + K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return np.asarray(
        g0 * (1.0 - 2.0 / A * (1.0 + F + M_RATIO - 2.0 * F * s2) * h + 3.0 / A**2 * h * h), dtype=np.float64
    )


def earth_rate_ned(lat_rad: ArrayLike) -> Array:
    """omega_ie^n: earth rotation expressed in local NED, rad/s."""
    lat = np.asarray(lat_rad, dtype=float)
    return np.stack([OMEGA_E * np.cos(lat), np.zeros_like(lat), -OMEGA_E * np.sin(lat)], axis=-1)


def transport_rate_ned(lat_rad: ArrayLike, h_m: ArrayLike, vel_ned: ArrayLike) -> Array:
    """omega_en^n: rotation of the local-level NED frame over the curved earth, rad/s."""
    lat = np.asarray(lat_rad, dtype=float)
    h = np.asarray(h_m, dtype=float)
    v = np.asarray(vel_ned, dtype=float)
    rm, rn = radii(lat)
    ve_r = v[..., 1] / (rn + h)
    return np.stack([ve_r, -v[..., 0] / (rm + h), -ve_r * np.tan(lat)], axis=-1)
