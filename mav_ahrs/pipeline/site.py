"""Site parameters learned from the autopilot's GPS: the site (and so the WMM declination) when
none is configured.

The service hands over the autopilot's GLOBAL_POSITION_INT (lat/lon not both 0) and GPS_RAW_INT
(fix_type >= 3), and SYSTEM_TIME for the date. The first position is taken; a later one only if it is
more than ``RELEARN_KM`` from the site in use (the declination changes by well under a degree over
that distance almost everywhere). A configured latitude/longitude always wins: nothing is learned.
A configured declination also wins, over the WMM's; the position is still learned then (earth rate,
gravity). Pure: the wall clock is passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.wmm import decimal_year
from mav_ahrs.io.samples import plausible_position

RELEARN_KM = 50.0
EARTH_RADIUS_KM = 6371.0
MIN_PLAUSIBLE_UNIX_S = 1.5e9  # 2017: an autopilot without a GPS time sends 0 or its boot time


@dataclass(frozen=True)
class Site:
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    decimal_year: float
    source: str  # "GLOBAL_POSITION_INT" / "GPS_RAW_INT"


def distance_km(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine on a sphere: plenty for a 50 km threshold)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2.0 * EARTH_RADIUS_KM * math.asin(min(1.0, math.sqrt(a)))


class SiteLearner:
    def __init__(self, params: EstimatorParams) -> None:
        self.enabled = params.latitude_deg is None or params.longitude_deg is None
        self.default_decimal_year = params.decimal_year
        self.site: Site | None = None
        self.unix_time_s: float | None = None  # the autopilot's, from SYSTEM_TIME

    def system_time(self, time_unix_usec: int) -> None:
        self.clock(time_unix_usec * 1e-6)

    def clock(self, unix_s: float) -> None:
        """The autopilot's own UNIX time (SYSTEM_TIME, a fix's GPS time): used for the date if plausible."""
        if unix_s > MIN_PLAUSIBLE_UNIX_S:
            self.unix_time_s = unix_s

    def position(
        self, lat_deg: float, lon_deg: float, alt_m: float, source: str, wall_unix_s: float | None
    ) -> Site | None:
        """A position fix; returns the site to apply, or None (not learning, implausible, not moved).

        The date is the autopilot's time if it sent one, else ``wall_unix_s`` (the receiver's clock),
        else the configured ``decimal_year``."""
        if not self.enabled:
            return None
        if not all(map(math.isfinite, (lat_deg, lon_deg, alt_m))) or not -90.0 <= lat_deg <= 90.0:
            return None
        if not plausible_position(lat_deg, lon_deg):
            return None
        old = self.site
        if (
            old is not None
            and distance_km(old.latitude_deg, old.longitude_deg, lat_deg, lon_deg) <= RELEARN_KM
        ):
            return None
        unix_s = self.unix_time_s if self.unix_time_s is not None else wall_unix_s
        year = decimal_year(unix_s) if unix_s is not None else None
        year = year if year is not None else self.default_decimal_year
        self.site = Site(lat_deg, lon_deg, alt_m, year, source)
        return self.site
