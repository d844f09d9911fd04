"""Tests for the pure WMM2025 geomagnetic field model (mav_ahrs.core.wmm)."""

from __future__ import annotations

import math
from typing import Any

import pytest

from mav_ahrs.core.wmm import (
    WMM2025_VALID_FROM,
    WMM2025_VALID_UNTIL,
    GeomagneticField,
    geomagnetic_field,
)

# Official WMM2025 test values (NOAA NCEI, WMM2025_TEST_VALUES.txt, public domain), columns:
# date, height above WGS-84 [km], geodetic lat [deg], lon [deg], X, Y, Z, H, F [nT], I, D [deg],
# Xdot, Ydot, Zdot [nT/yr].  Published rounded to 0.1 nT, 0.01 deg and 0.1 nT/yr.
_OFFICIAL: tuple[tuple[float, ...], ...] = (
    (2025.0, 0, 80, 0, 6521.6, 145.9, 54791.5, 6523.2, 55178.5, 83.21, 1.28, -8.3, 59.5, 31.1),
    (2025.0, 0, 0, 120, 39677.8, -109.6, -10580.2, 39677.9, 41064.3, -14.93, -0.16, 9.5, -23.1, 79.4),
    (2025.0, 0, -80, 240, 6117.5, 15751.9, -52022.5, 16898.1, 54698.2, -72.00, 68.78, 33.3, -8.6, 95.5),
    (2025.0, 100, 80, 0, 6216.0, 92.4, 52598.8, 6216.7, 52964.9, 83.26, 0.85, -7.7, 56.5, 28.7),
    (2025.0, 100, 0, 120, 37688.6, -96.2, -10152.1, 37688.7, 39032.1, -15.08, -0.15, 9.2, -21.0, 72.9),
    (2025.0, 100, -80, 240, 5907.6, 14780.3, -49540.7, 15917.1, 52035.0, -72.19, 68.21, 30.6, -8.0, 89.2),
    (2027.5, 0, 80, 0, 6500.8, 294.5, 54869.4, 6507.5, 55253.9, 83.24, 2.59, -8.3, 59.5, 31.1),
    (2027.5, 0, 0, 120, 39701.6, -167.4, -10381.8, 39702.0, 41036.9, -14.65, -0.24, 9.5, -23.1, 79.4),
    (2027.5, 0, -80, 240, 6200.7, 15730.3, -51783.7, 16908.3, 54474.2, -71.92, 68.49, 33.3, -8.6, 95.5),
    (2027.5, 100, 80, 0, 6196.7, 233.8, 52670.5, 6201.1, 53034.3, 83.29, 2.16, -7.7, 56.5, 28.7),
    (2027.5, 100, 0, 120, 37711.5, -148.7, -9969.8, 37711.8, 39007.4, -14.81, -0.23, 9.2, -21.0, 72.9),
    (2027.5, 100, -80, 240, 5984.0, 14760.1, -49317.7, 15927.0, 51825.7, -72.10, 67.93, 30.6, -8.0, 89.2),
)
# Half a unit of the last published digit plus a little numerical slack.
_NT_TOL = 0.06
_DEG_TOL = 0.006

# Well-spread comparison points (lat, lon) incl. high latitudes, both magnetic-pole regions and the South
# Atlantic Anomaly; exact +/-90 are covered separately (the reference's pole branch is not exercised here).
_POINTS: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (47.6205, -122.3493),
    (51.5, -0.13),
    (-33.87, 151.21),
    (35.68, 139.69),
    (-23.55, -46.63),
    (-30.0, -40.0),
    (64.13, -21.9),
    (78.22, 15.65),
    (82.5, -62.3),
    (86.0, 140.0),
    (89.9, 45.0),
    (-77.85, 166.67),
    (-64.0, 137.0),
    (-89.9, -100.0),
    (19.9, -155.6),
    (-1.3, 36.8),
    (55.75, 37.62),
    (71.3, -156.8),
    (-54.8, -68.3),
    (10.0, 179.9),
    (-45.0, -179.99),
)
_ALTITUDES_M = (0.0, 100_000.0)
_DATES = (2025.0, 2026.37, 2028.9, 2029.99)


def _assert_matches_reference(ours: GeomagneticField, ref: Any, context: str) -> None:
    assert abs(ours.north_nt - ref.x) < 1.0, context
    assert abs(ours.east_nt - ref.y) < 1.0, context
    assert abs(ours.down_nt - ref.z) < 1.0, context
    assert abs(ours.horizontal_nt - ref.h) < 1.0, context
    assert abs(ours.total_nt - ref.f) < 1.0, context
    assert abs(ours.inclination_deg - ref.i) < 0.01, context
    d_err = (ours.declination_deg - ref.d + 180.0) % 360.0 - 180.0
    assert abs(d_err) < 0.01, context


@pytest.mark.parametrize("row", _OFFICIAL, ids=lambda r: f"{r[0]}-{r[1]:g}km-{r[2]:g}-{r[3]:g}")
def test_official_wmm2025_test_values(row: tuple[float, ...]) -> None:
    year, height_km, lat, lon, x, y, z, h, f, inc, dec, x_dot, y_dot, z_dot = row
    field = geomagnetic_field(lat, lon, height_km * 1000.0, year)
    assert field.north_nt == pytest.approx(x, abs=_NT_TOL)
    assert field.east_nt == pytest.approx(y, abs=_NT_TOL)
    assert field.down_nt == pytest.approx(z, abs=_NT_TOL)
    assert field.horizontal_nt == pytest.approx(h, abs=_NT_TOL)
    assert field.total_nt == pytest.approx(f, abs=_NT_TOL)
    assert field.inclination_deg == pytest.approx(inc, abs=_DEG_TOL)
    assert field.declination_deg == pytest.approx(dec, abs=_DEG_TOL)
    # Components are linear in time, so the one-year difference is the secular variation exactly.
    later = geomagnetic_field(lat, lon, height_km * 1000.0, year + 1.0)
    assert later.north_nt - field.north_nt == pytest.approx(x_dot, abs=_NT_TOL)
    assert later.east_nt - field.east_nt == pytest.approx(y_dot, abs=_NT_TOL)
    assert later.down_nt - field.down_nt == pytest.approx(z_dot, abs=_NT_TOL)


@pytest.fixture(scope="module")
def reference() -> Any:
    pygeomag = pytest.importorskip("pygeomag")
    return pygeomag.GeoMag(coefficients_file="wmm/WMM_2025.COF")


@pytest.mark.parametrize("point", _POINTS, ids=lambda p: f"{p[0]:g},{p[1]:g}")
def test_matches_pygeomag(reference: Any, point: tuple[float, float]) -> None:
    lat, lon = point
    for alt_m in _ALTITUDES_M:
        for year in _DATES:
            ours = geomagnetic_field(lat, lon, alt_m, year)
            ref = reference.calculate(glat=lat, glon=lon, alt=alt_m / 1000.0, time=year)
            _assert_matches_reference(ours, ref, f"lat={lat} lon={lon} alt={alt_m} year={year}")


@pytest.mark.parametrize("year", (2024.5, 2031.0))
def test_matches_pygeomag_outside_validity(reference: Any, year: float) -> None:
    for lat, lon in _POINTS[::4]:
        ours = geomagnetic_field(lat, lon, 5000.0, year)
        ref = reference.calculate(glat=lat, glon=lon, alt=5.0, time=year, allow_date_outside_lifespan=True)
        _assert_matches_reference(ours, ref, f"lat={lat} lon={lon} year={year}")


def test_dates_outside_validity_extrapolate_linearly() -> None:
    before = geomagnetic_field(40.0, -105.0, 1600.0, WMM2025_VALID_FROM - 1.0)
    start = geomagnetic_field(40.0, -105.0, 1600.0, WMM2025_VALID_FROM)
    end = geomagnetic_field(40.0, -105.0, 1600.0, WMM2025_VALID_UNTIL)
    after = geomagnetic_field(40.0, -105.0, 1600.0, WMM2025_VALID_UNTIL + 1.0)
    span = WMM2025_VALID_UNTIL - WMM2025_VALID_FROM
    for attr in ("north_nt", "east_nt", "down_nt"):
        rate = (getattr(end, attr) - getattr(start, attr)) / span
        assert getattr(after, attr) - getattr(end, attr) == pytest.approx(rate, abs=1e-6)
        assert getattr(start, attr) - getattr(before, attr) == pytest.approx(rate, abs=1e-6)


@pytest.mark.parametrize("pole", (90.0, -90.0))
def test_poles_are_finite_and_continuous(pole: float) -> None:
    sign = 1.0 if pole > 0 else -1.0
    at_pole = [geomagnetic_field(pole, lon, 0.0, 2026.0) for lon in (-180.0, -45.0, 0.0, 90.0, 133.0)]
    for field in at_pole:
        assert all(math.isfinite(v) for v in (field.north_nt, field.east_nt, field.down_nt))
        # Horizontal and vertical intensity do not depend on the meridian chosen at the pole...
        assert field.horizontal_nt == pytest.approx(at_pole[0].horizontal_nt, abs=1e-6)
        assert field.down_nt == pytest.approx(at_pole[0].down_nt, abs=1e-6)
    for lon in (0.0, 90.0):
        # ...and the pole value is the limit along the meridian.
        exact = geomagnetic_field(pole, lon, 0.0, 2026.0)
        near = geomagnetic_field(pole - sign * 1e-6, lon, 0.0, 2026.0)
        assert exact.north_nt == pytest.approx(near.north_nt, abs=0.01)
        assert exact.east_nt == pytest.approx(near.east_nt, abs=0.01)
        assert exact.down_nt == pytest.approx(near.down_nt, abs=0.01)
    # Rotating the meridian by 90 deg rotates the horizontal component by 90 deg.
    lon0, lon90 = at_pole[2], at_pole[3]
    assert lon90.north_nt == pytest.approx(-sign * lon0.east_nt, abs=1e-6)
    assert lon90.east_nt == pytest.approx(sign * lon0.north_nt, abs=1e-6)


def test_longitude_wraps() -> None:
    a = geomagnetic_field(-80.0, 240.0, 0.0, 2027.5)
    b = geomagnetic_field(-80.0, -120.0, 0.0, 2027.5)
    assert a.north_nt == pytest.approx(b.north_nt, abs=1e-6)
    assert a.east_nt == pytest.approx(b.east_nt, abs=1e-6)
    assert a.down_nt == pytest.approx(b.down_nt, abs=1e-6)


def test_derived_quantities() -> None:
    field = GeomagneticField(north_nt=20000.0, east_nt=-5000.0, down_nt=45000.0)
    assert field.horizontal_nt == pytest.approx(math.hypot(20000.0, 5000.0))
    assert field.total_nt == pytest.approx(math.sqrt(20000.0**2 + 5000.0**2 + 45000.0**2))
    assert field.declination_deg == pytest.approx(math.degrees(math.atan2(-5000.0, 20000.0)))
    assert field.inclination_deg == pytest.approx(math.degrees(math.atan2(45000.0, field.horizontal_nt)))
    assert field.ned_gauss == pytest.approx((0.2, -0.05, 0.45))
    result = geomagnetic_field(47.6205, -122.3493, 0.0, 2025.25)
    assert isinstance(result.north_nt, float)
    assert isinstance(result.ned_gauss[2], float)
    with pytest.raises(AttributeError):
        result.north_nt = 0.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        ((math.nan, 0.0, 0.0, 2026.0), "latitude_deg must be finite"),
        ((0.0, math.inf, 0.0, 2026.0), "longitude_deg must be finite"),
        ((0.0, 0.0, -math.inf, 2026.0), "altitude_m must be finite"),
        ((0.0, 0.0, 0.0, math.nan), "decimal_year must be finite"),
        ((90.0001, 0.0, 0.0, 2026.0), "latitude_deg must be within"),
        ((-91.0, 0.0, 0.0, 2026.0), "latitude_deg must be within"),
        ((0.0, 0.0, -6378137.0, 2026.0), "Earth's centre"),
    ],
)
def test_invalid_inputs_raise(args: tuple[float, float, float, float], fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment):
        geomagnetic_field(*args)
