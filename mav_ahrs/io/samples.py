"""SI sensor samples as the estimator takes them: the one seam between the edges and the core.

Times are seconds on the autopilot's clock (from the message, never arrival time). Vectors are
body FRD after the configured sensor -> body rotation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mav_ahrs.core.aid_sources.gnss import GnssFix

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ImuSample:
    t_s: float
    gyro_rad_s: Vec3
    accel_m_s2: Vec3
    temperature_c: float | None = None
    source: str = ""  # e.g. "RAW_IMU[0]"

    def __reduce__(self) -> tuple[type[ImuSample], tuple[object, ...]]:
        # Positional: unpickles ~2x faster than a frozen dataclass's state dict, and the replay's
        # reader process sends every sample (mav_ahrs.replay.background).
        return ImuSample, (self.t_s, self.gyro_rad_s, self.accel_m_s2, self.temperature_c, self.source)


@dataclass(frozen=True, slots=True)
class MagSample:
    t_s: float
    field_gauss: Vec3
    source: str = ""
    held: bool = False
    """The same value as the previous message of its stream, emitted because the sensor's own
    update interval has passed (a genuinely unchanged reading): not a new independent measurement
    between updates (docs/replay.md, held values)."""
    rate_hz: float = 0.0
    """The sensor's true update rate estimated from value changes (0: not known yet)."""

    def __reduce__(self) -> tuple[type[MagSample], tuple[object, ...]]:
        return MagSample, (self.t_s, self.field_gauss, self.source, self.held, self.rate_hz)


@dataclass(frozen=True, slots=True)
class BaroSample:
    t_s: float
    pressure_pa: float
    temperature_c: float | None = None
    source: str = ""
    held: bool = False  # as MagSample.held
    rate_hz: float = 0.0  # as MagSample.rate_hz

    def __reduce__(self) -> tuple[type[BaroSample], tuple[object, ...]]:
        t = (self.t_s, self.pressure_pa, self.temperature_c, self.source, self.held, self.rate_hz)
        return BaroSample, t


@dataclass(frozen=True, slots=True)
class GnssSample:
    """A GNSS receiver solution (the estimator's GnssFix, stamped). Degrees, metres, m/s NED."""

    t_s: float
    fix: GnssFix
    source: str = ""

    def __reduce__(self) -> tuple[type[GnssSample], tuple[object, ...]]:
        return GnssSample, (self.t_s, self.fix, self.source)


@dataclass(frozen=True, slots=True)
class AirspeedSample:
    """An equivalent airspeed (m/s) from the autopilot's pitot (VFR_HUD.airspeed), stamped with the
    newest IMU time (VFR_HUD carries none)."""

    t_s: float
    eas_m_s: float
    source: str = ""

    def __reduce__(self) -> tuple[type[AirspeedSample], tuple[object, ...]]:
        return AirspeedSample, (self.t_s, self.eas_m_s, self.source)


@dataclass(frozen=True, slots=True)
class Position:
    """A position fix (a 3-D GNSS fix, or the autopilot's own position solution): the site for
    gravity, earth rate and declination (mav_ahrs.pipeline.site.SiteLearner), never fused.
    Degrees, m AMSL."""

    t_s: float
    source: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    fix_3d: bool
    unix_time_s: float | None = None  # from the fix's own clock when it has one


@dataclass(frozen=True, slots=True)
class SystemTime:
    """The autopilot's UNIX time (SYSTEM_TIME): the date for the magnetic model when a site is learned."""

    t_s: float
    unix_time_s: float


Sample = ImuSample | MagSample | BaroSample | GnssSample | AirspeedSample
SiteSample = Position | SystemTime

NULL_ISLAND_DEG = 0.01  # an autopilot without a fix sends 0, 0 (ArduPlane: 0.00000, 0.00012)


def plausible_position(lat_deg: float, lon_deg: float) -> bool:
    """A real position: finite, in range, and not the (0, 0) an autopilot sends before its first fix."""
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
        return False
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
        return False
    return not (abs(lat_deg) < NULL_ISLAND_DEG and abs(lon_deg) < NULL_ISLAND_DEG)
