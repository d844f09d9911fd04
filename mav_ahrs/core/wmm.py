"""World Magnetic Model WMM2025: geomagnetic field vector at a geodetic position and date.

Pure, dependency-light implementation (numpy + the standard library, no I/O) of the spherical-harmonic
synthesis described in the WMM technical report (Chulliat et al., "The US/UK World Magnetic Model for
2025-2030", NOAA NCEI / BGS):

1. Gauss coefficients at the requested date: ``g(t) = g(t0) + (t - t0) * gdot`` (linear secular variation,
   epoch ``t0 = 2025.0``).
2. Geodetic (WGS-84 latitude, longitude, height above the ellipsoid) to geocentric spherical coordinates.
3. Schmidt semi-normalised associated Legendre functions ``P_n^m(sin phi')`` and their latitude derivatives
   by the standard three-term recursion in the degree ``n`` (closed-form sectoral seeds ``P_m^m``).
4. Field components (X', Y', Z') in the geocentric spherical frame, then rotated by the angle between the
   geocentric and geodetic latitudes into the local geodetic North-East-Down frame.

The east component ``Y' = (1/cos phi') * sum m (g sin m lambda - h cos m lambda) P_n^m`` is evaluated with the
non-singular functions ``P_n^m / cos phi'`` (every ``P_n^m`` with ``m >= 1`` carries a ``cos phi'`` factor),
which obey the same recursion.  The result is therefore finite and continuous up to and including the
geographic poles, where it equals the limit reached along the requested meridian: at exactly +/-90 deg
"north" is the direction of that meridian, so the north/east split (and the declination) depends on the
longitude argument while the horizontal and vertical intensities do not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = [
    "WMM2025_EPOCH",
    "WMM2025_VALID_FROM",
    "WMM2025_VALID_UNTIL",
    "GeomagneticField",
    "decimal_year",
    "geomagnetic_field",
]

WMM2025_EPOCH: Final[float] = 2025.0
"""Reference epoch of the WMM2025 coefficients (decimal year)."""
WMM2025_VALID_FROM: Final[float] = 2025.0
"""Start of the model's validity interval (decimal year)."""
WMM2025_VALID_UNTIL: Final[float] = 2030.0
"""End of the model's validity interval (decimal year)."""

_N_MAX: Final[int] = 12

# WMM2025 coefficient file, NOAA NCEI / BGS, public domain (WMM.COF, model "WMM-2025", epoch 2025.0,
# released 11/13/2024).  Columns: degree n, order m, g_n^m [nT], h_n^m [nT], gdot_n^m [nT/yr],
# hdot_n^m [nT/yr].
# fmt: off
_WMM2025_COEFFICIENTS: Final[tuple[tuple[int, int, float, float, float, float], ...]] = (
    ( 1,  0,  -29351.8,      0.0,   12.0,    0.0),
    ( 1,  1,   -1410.8,   4545.4,    9.7,  -21.5),
    ( 2,  0,   -2556.6,      0.0,  -11.6,    0.0),
    ( 2,  1,    2951.1,  -3133.6,   -5.2,  -27.7),
    ( 2,  2,    1649.3,   -815.1,   -8.0,  -12.1),
    ( 3,  0,    1361.0,      0.0,   -1.3,    0.0),
    ( 3,  1,   -2404.1,    -56.6,   -4.2,    4.0),
    ( 3,  2,    1243.8,    237.5,    0.4,   -0.3),
    ( 3,  3,     453.6,   -549.5,  -15.6,   -4.1),
    ( 4,  0,     895.0,      0.0,   -1.6,    0.0),
    ( 4,  1,     799.5,    278.6,   -2.4,   -1.1),
    ( 4,  2,      55.7,   -133.9,   -6.0,    4.1),
    ( 4,  3,    -281.1,    212.0,    5.6,    1.6),
    ( 4,  4,      12.1,   -375.6,   -7.0,   -4.4),
    ( 5,  0,    -233.2,      0.0,    0.6,    0.0),
    ( 5,  1,     368.9,     45.4,    1.4,   -0.5),
    ( 5,  2,     187.2,    220.2,    0.0,    2.2),
    ( 5,  3,    -138.7,   -122.9,    0.6,    0.4),
    ( 5,  4,    -142.0,     43.0,    2.2,    1.7),
    ( 5,  5,      20.9,    106.1,    0.9,    1.9),
    ( 6,  0,      64.4,      0.0,   -0.2,    0.0),
    ( 6,  1,      63.8,    -18.4,   -0.4,    0.3),
    ( 6,  2,      76.9,     16.8,    0.9,   -1.6),
    ( 6,  3,    -115.7,     48.8,    1.2,   -0.4),
    ( 6,  4,     -40.9,    -59.8,   -0.9,    0.9),
    ( 6,  5,      14.9,     10.9,    0.3,    0.7),
    ( 6,  6,     -60.7,     72.7,    0.9,    0.9),
    ( 7,  0,      79.5,      0.0,   -0.0,    0.0),
    ( 7,  1,     -77.0,    -48.9,   -0.1,    0.6),
    ( 7,  2,      -8.8,    -14.4,   -0.1,    0.5),
    ( 7,  3,      59.3,     -1.0,    0.5,   -0.8),
    ( 7,  4,      15.8,     23.4,   -0.1,    0.0),
    ( 7,  5,       2.5,     -7.4,   -0.8,   -1.0),
    ( 7,  6,     -11.1,    -25.1,   -0.8,    0.6),
    ( 7,  7,      14.2,     -2.3,    0.8,   -0.2),
    ( 8,  0,      23.2,      0.0,   -0.1,    0.0),
    ( 8,  1,      10.8,      7.1,    0.2,   -0.2),
    ( 8,  2,     -17.5,    -12.6,    0.0,    0.5),
    ( 8,  3,       2.0,     11.4,    0.5,   -0.4),
    ( 8,  4,     -21.7,     -9.7,   -0.1,    0.4),
    ( 8,  5,      16.9,     12.7,    0.3,   -0.5),
    ( 8,  6,      15.0,      0.7,    0.2,   -0.6),
    ( 8,  7,     -16.8,     -5.2,   -0.0,    0.3),
    ( 8,  8,       0.9,      3.9,    0.2,    0.2),
    ( 9,  0,       4.6,      0.0,   -0.0,    0.0),
    ( 9,  1,       7.8,    -24.8,   -0.1,   -0.3),
    ( 9,  2,       3.0,     12.2,    0.1,    0.3),
    ( 9,  3,      -0.2,      8.3,    0.3,   -0.3),
    ( 9,  4,      -2.5,     -3.3,   -0.3,    0.3),
    ( 9,  5,     -13.1,     -5.2,    0.0,    0.2),
    ( 9,  6,       2.4,      7.2,    0.3,   -0.1),
    ( 9,  7,       8.6,     -0.6,   -0.1,   -0.2),
    ( 9,  8,      -8.7,      0.8,    0.1,    0.4),
    ( 9,  9,     -12.9,     10.0,   -0.1,    0.1),
    (10,  0,      -1.3,      0.0,    0.1,    0.0),
    (10,  1,      -6.4,      3.3,    0.0,    0.0),
    (10,  2,       0.2,      0.0,    0.1,   -0.0),
    (10,  3,       2.0,      2.4,    0.1,   -0.2),
    (10,  4,      -1.0,      5.3,   -0.0,    0.1),
    (10,  5,      -0.6,     -9.1,   -0.3,   -0.1),
    (10,  6,      -0.9,      0.4,    0.0,    0.1),
    (10,  7,       1.5,     -4.2,   -0.1,    0.0),
    (10,  8,       0.9,     -3.8,   -0.1,   -0.1),
    (10,  9,      -2.7,      0.9,   -0.0,    0.2),
    (10, 10,      -3.9,     -9.1,   -0.0,   -0.0),
    (11,  0,       2.9,      0.0,    0.0,    0.0),
    (11,  1,      -1.5,      0.0,   -0.0,   -0.0),
    (11,  2,      -2.5,      2.9,    0.0,    0.1),
    (11,  3,       2.4,     -0.6,    0.0,   -0.0),
    (11,  4,      -0.6,      0.2,    0.0,    0.1),
    (11,  5,      -0.1,      0.5,   -0.1,   -0.0),
    (11,  6,      -0.6,     -0.3,    0.0,   -0.0),
    (11,  7,      -0.1,     -1.2,   -0.0,    0.1),
    (11,  8,       1.1,     -1.7,   -0.1,   -0.0),
    (11,  9,      -1.0,     -2.9,   -0.1,    0.0),
    (11, 10,      -0.2,     -1.8,   -0.1,    0.0),
    (11, 11,       2.6,     -2.3,   -0.1,    0.0),
    (12,  0,      -2.0,      0.0,    0.0,    0.0),
    (12,  1,      -0.2,     -1.3,    0.0,   -0.0),
    (12,  2,       0.3,      0.7,   -0.0,    0.0),
    (12,  3,       1.2,      1.0,   -0.0,   -0.1),
    (12,  4,      -1.3,     -1.4,   -0.0,    0.1),
    (12,  5,       0.6,     -0.0,   -0.0,   -0.0),
    (12,  6,       0.6,      0.6,    0.1,   -0.0),
    (12,  7,       0.5,     -0.1,   -0.0,   -0.0),
    (12,  8,      -0.1,      0.8,    0.0,    0.0),
    (12,  9,      -0.4,      0.1,    0.0,   -0.0),
    (12, 10,      -0.2,     -1.0,   -0.1,   -0.0),
    (12, 11,      -1.3,      0.1,   -0.0,    0.0),
    (12, 12,      -0.7,      0.2,   -0.1,   -0.1),
)
# fmt: on

# WGS-84 ellipsoid and the WMM geomagnetic reference radius.
_WGS84_A: Final[float] = 6378137.0  # semi-major axis [m]
_WGS84_F: Final[float] = 1.0 / 298.257223563  # flattening
_WGS84_E2: Final[float] = _WGS84_F * (2.0 - _WGS84_F)  # first eccentricity squared
_R_REF: Final[float] = 6371200.0  # geomagnetic reference radius a [m]
_MIN_RADIUS_M: Final[float] = 1000.0  # refuse positions (absurdly) close to the Earth's centre
_NT_PER_GAUSS: Final[float] = 1.0e5


def _coefficient_arrays() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Main-field (rows g, h) [nT] and secular-variation (rows gdot, hdot) [nT/yr] tables, each (2, K).

    Column order is order-major (m = 0..N, then n = max(m, 1)..N), which is the order in which
    :func:`geomagnetic_field` walks the Legendre recursion.
    """
    table = {(n, m): (g, h, gd, hd) for n, m, g, h, gd, hd in _WMM2025_COEFFICIENTS}
    order = [(n, m) for m in range(_N_MAX + 1) for n in range(max(m, 1), _N_MAX + 1)]
    if len(table) != len(order) or set(table) != set(order):
        raise RuntimeError("WMM2025 coefficient table is incomplete")  # pragma: no cover
    values = np.array([table[key] for key in order], dtype=np.float64).T
    return values[:2].copy(), values[2:].copy()


_MAIN_FIELD, _SECULAR_VARIATION = _coefficient_arrays()


def _recursion_constants() -> tuple[tuple[float, ...], tuple[tuple[tuple[int, float, float], ...], ...]]:
    """Constants of the Schmidt semi-normalised Legendre recursion.

    Sectoral seeds: ``P_1^1 = cos(phi')``, ``P_m^m = sqrt((2m - 1) / 2m) cos(phi') P_{m-1}^{m-1}`` (m >= 2).
    Returns the seed factors (index m, with factor 1 for m = 1 from the Schmidt normalisation) and, per order
    m, the tuples ``(n, a_nm, b_nm)`` of
    ``P_n^m = a_nm sin(phi') P_{n-1}^m - b_nm P_{n-2}^m`` for n > m, where
    ``a_nm = (2n - 1) / sqrt(n^2 - m^2)`` and ``b_nm = sqrt(((n - 1)^2 - m^2) / (n^2 - m^2))``.
    """
    sectoral = tuple([0.0, 1.0] + [math.sqrt((2.0 * m - 1.0) / (2.0 * m)) for m in range(2, _N_MAX + 1)])
    per_order = tuple(
        tuple(
            (
                n,
                (2.0 * n - 1.0) / math.sqrt(float(n * n - m * m)),
                math.sqrt(float((n - 1) * (n - 1) - m * m) / float(n * n - m * m)),
            )
            for n in range(m + 1, _N_MAX + 1)
        )
        for m in range(_N_MAX + 1)
    )
    return sectoral, per_order


_SECTORAL, _RECURSION = _recursion_constants()


@dataclass(frozen=True)
class GeomagneticField:
    """Geomagnetic field vector in the local geodetic North-East-Down frame, in nanotesla."""

    north_nt: float
    """North component X [nT]."""
    east_nt: float
    """East component Y [nT]."""
    down_nt: float
    """Vertical (down, positive into the Earth) component Z [nT]."""

    @property
    def horizontal_nt(self) -> float:
        """Horizontal intensity H = sqrt(X^2 + Y^2) [nT]."""
        return math.hypot(self.north_nt, self.east_nt)

    @property
    def total_nt(self) -> float:
        """Total intensity F = |B| [nT]."""
        return math.sqrt(self.north_nt**2 + self.east_nt**2 + self.down_nt**2)

    @property
    def declination_deg(self) -> float:
        """Declination D (magnetic variation), degrees east of true north, in (-180, 180]."""
        return math.degrees(math.atan2(self.east_nt, self.north_nt))

    @property
    def inclination_deg(self) -> float:
        """Inclination I (dip), degrees below the horizontal (positive = field points down), in [-90, 90]."""
        return math.degrees(math.atan2(self.down_nt, self.horizontal_nt))

    @property
    def ned_gauss(self) -> tuple[float, float, float]:
        """(north, east, down) in gauss (1 G = 1e5 nT), the unit used by MAVLink magnetometer messages."""
        return (
            self.north_nt / _NT_PER_GAUSS,
            self.east_nt / _NT_PER_GAUSS,
            self.down_nt / _NT_PER_GAUSS,
        )


def geomagnetic_field(
    latitude_deg: float, longitude_deg: float, altitude_m: float, decimal_year: float
) -> GeomagneticField:
    """Evaluate the WMM2025 main field at a geodetic position and date.

    Args:
        latitude_deg: geodetic (WGS-84) latitude in degrees, [-90, 90]; the poles themselves are allowed
            (see the module docstring for the meaning of north/east there).
        longitude_deg: longitude in degrees, east positive; any finite value (wraps naturally).
        altitude_m: height above the WGS-84 ellipsoid in metres (not above mean sea level).  The model is
            specified for -1 km to 850 km; outside that range the result is an extrapolation.
        decimal_year: date as a decimal year, e.g. 2026.5.  WMM2025 is valid from 2025.0 to 2030.0; other
            dates are still evaluated (linear secular variation extrapolated from the 2025.0 epoch) but the
            accuracy degrades quickly, by roughly the model's secular-variation error (tens of nT and
            ~0.1 deg per year) for every year outside the interval.

    Returns:
        The field in the local geodetic North-East-Down frame, in nanotesla.

    Raises:
        ValueError: an argument is NaN or infinite, the latitude is outside [-90, 90], or the altitude
            puts the point within 1 km of the Earth's centre.
    """
    _check_arguments(latitude_deg, longitude_deg, altitude_m, decimal_year)

    # Geodetic -> geocentric spherical (WMM report eq. 7-8).
    lat = math.radians(latitude_deg)
    sin_lat = math.sin(lat)
    cos_lat = math.cos(lat)
    prime_vertical = _WGS84_A / math.sqrt(1.0 - _WGS84_E2 * sin_lat * sin_lat)
    p = (prime_vertical + altitude_m) * cos_lat
    z = (prime_vertical * (1.0 - _WGS84_E2) + altitude_m) * sin_lat
    r = math.hypot(p, z)
    if r < _MIN_RADIUS_M:
        raise ValueError(
            f"geomagnetic_field: altitude_m={altitude_m!r} puts the point {r:.1f} m from the Earth's centre"
        )
    sin_phi = z / r  # sin(geocentric latitude) = cos(colatitude)
    cos_phi = p / r  # cos(geocentric latitude) = sin(colatitude) >= 0

    # Gauss coefficients at the requested date (WMM report eq. 9), order-major.
    coeffs = _MAIN_FIELD + (float(decimal_year) - WMM2025_EPOCH) * _SECULAR_VARIATION
    g_list: list[float] = coeffs[0].tolist()
    h_list: list[float] = coeffs[1].tolist()

    # (a/r)^(n+2) for n = 0..N.
    ratio = _R_REF / r
    radial = [ratio * ratio]
    for _ in range(_N_MAX):
        radial.append(radial[-1] * ratio)

    lon = math.radians(longitude_deg)
    cos_lon = math.cos(lon)
    sin_lon = math.sin(lon)

    x_sph, y_sph, z_sph = _spherical_field(g_list, h_list, radial, cos_lon, sin_lon, sin_phi, cos_phi)

    # Rotate from the geocentric to the geodetic frame by psi = phi' - phi (WMM report eq. 17).
    cos_psi = cos_phi * cos_lat + sin_phi * sin_lat
    sin_psi = sin_phi * cos_lat - cos_phi * sin_lat
    north = x_sph * cos_psi - z_sph * sin_psi
    down = x_sph * sin_psi + z_sph * cos_psi
    return GeomagneticField(north_nt=float(north), east_nt=float(y_sph), down_nt=float(down))


def _check_arguments(
    latitude_deg: float, longitude_deg: float, altitude_m: float, decimal_year: float
) -> None:
    for name, value in (
        ("latitude_deg", latitude_deg),
        ("longitude_deg", longitude_deg),
        ("altitude_m", altitude_m),
        ("decimal_year", decimal_year),
    ):
        if not math.isfinite(value):
            raise ValueError(f"geomagnetic_field: {name} must be finite, got {value!r}")
    if not -90.0 <= latitude_deg <= 90.0:
        raise ValueError(f"geomagnetic_field: latitude_deg must be within [-90, 90], got {latitude_deg!r}")


def _spherical_field(
    g_list: list[float],
    h_list: list[float],
    radial: list[float],
    cos_lon: float,
    sin_lon: float,
    sin_phi: float,
    cos_phi: float,
) -> tuple[float, float, float]:
    """X' (geocentric north), Y' (east), Z' (towards the centre) of the spherical-harmonic sum, in nT."""
    x_sph = 0.0  # X': geocentric north
    y_sph = 0.0  # Y': geocentric east
    z_sph = 0.0  # Z': towards the Earth's centre
    cos_m = 1.0  # cos(m * lambda)
    sin_m = 0.0  # sin(m * lambda)
    # Sectoral values of the previous order: P_{m-1}^{m-1} and its derivative w.r.t. colatitude.
    p_sect = 1.0
    dp_sect = 0.0
    k = 0
    for m in range(_N_MAX + 1):
        if m == 0:
            # Order 0 starts from P_0^0 = 1 (no n = 0 term in the field: the monopole vanishes).
            p_prev, dp_prev, q_prev = 1.0, 0.0, 0.0
            p_prev2, dp_prev2, q_prev2 = 0.0, 0.0, 0.0
        else:
            cos_m, sin_m = cos_m * cos_lon - sin_m * sin_lon, sin_m * cos_lon + cos_m * sin_lon
            factor = _SECTORAL[m]
            # P_m^m = f cos(phi') P_{m-1}^{m-1};  Q_m^m = P_m^m / cos(phi') = f P_{m-1}^{m-1};
            # dP_m^m/dtheta = f (sin(phi') P_{m-1}^{m-1} + cos(phi') dP_{m-1}^{m-1}/dtheta).
            q_mm = factor * p_sect
            dp_mm = factor * (sin_phi * p_sect + cos_phi * dp_sect)
            p_mm = cos_phi * q_mm
            p_sect, dp_sect = p_mm, dp_mm
            g = g_list[k]
            h = h_list[k]
            k += 1
            rad = radial[m]
            gc = g * cos_m + h * sin_m
            x_sph += rad * gc * dp_mm
            y_sph += rad * m * (g * sin_m - h * cos_m) * q_mm
            z_sph -= rad * (m + 1) * gc * p_mm
            p_prev, dp_prev, q_prev = p_mm, dp_mm, q_mm
            p_prev2, dp_prev2, q_prev2 = 0.0, 0.0, 0.0
        sum_x = 0.0
        sum_y = 0.0
        sum_z = 0.0
        for n, a_nm, b_nm in _RECURSION[m]:
            # Three-term recursion in n for P, Q = P / cos(phi') (m >= 1) and dP/dtheta.
            p_n = a_nm * sin_phi * p_prev - b_nm * p_prev2
            dp_n = a_nm * (sin_phi * dp_prev - cos_phi * p_prev) - b_nm * dp_prev2
            q_n = a_nm * sin_phi * q_prev - b_nm * q_prev2
            p_prev2, dp_prev2, q_prev2 = p_prev, dp_prev, q_prev
            p_prev, dp_prev, q_prev = p_n, dp_n, q_n
            g = g_list[k]
            h = h_list[k]
            k += 1
            rad = radial[n]
            gc = g * cos_m + h * sin_m
            # WMM report eq. 10-12 with d/dphi' = -d/dtheta.
            sum_x += rad * gc * dp_n
            sum_y += rad * (g * sin_m - h * cos_m) * q_n
            sum_z -= rad * (n + 1) * gc * p_n
        x_sph += sum_x
        y_sph += m * sum_y
        z_sph += sum_z
    return x_sph, y_sph, z_sph


def decimal_year(unix_s: float) -> float | None:
    """The WMM's time argument for a UNIX time (UTC), or None outside 2000..2100 (a boot clock, 0)."""
    try:
        d = datetime.fromtimestamp(unix_s, UTC)
    except (OverflowError, OSError, ValueError):
        return None
    if not 2000 <= d.year <= 2100:
        return None
    start = datetime(d.year, 1, 1, tzinfo=UTC).timestamp()
    end = datetime(d.year + 1, 1, 1, tzinfo=UTC).timestamp()
    return d.year + (unix_s - start) / (end - start)
