"""The AMSL datum: how far the baro-inertial height (ISA pressure altitude) sits above GNSS altitude.

The barometer's height is ISA pressure altitude (the paper's eq. 3). It differs from height above
mean sea level by the day's weather: 1 hPa of sea-level pressure off the standard 1013.25 hPa is
about 8 m. A real Pixhawk on the ground (log171, CMAC near Canberra) read 95 167 Pa, which is 526 m
of pressure altitude, while its GNSS said 590 m MSL: 64 m apart. So MAVLink's ALTITUDE.altitude_amsl,
"the altitude global waypoints are compared to", cannot be the pressure altitude when a GNSS
altitude is at hand.

This keeps the offset d = h_pressure - h_GNSS as a scalar Kalman filter beside the main one: a
random walk (the weather, the baro's drift with temperature) observed by each usable fix's MSL
altitude, and altitude_amsl = h - d. The main filter's height stays the baro's, so the climb rate,
the vertical accelerometer bias and ALTITUDE.altitude_monotonic never see GNSS's slow vertical
errors (1-2 m, correlated over minutes); they move only the datum, and slowly. PX4 EKF2 runs a
bias estimator of the same kind beside its filter for each height source it does not use as the
reference (EKF2_BARO_CTRL with EKF2_HGT_REF=GNSS).

The fix describes the vehicle ``delay_s`` before its stamp, so it is compared with the height of
that time, h + v_D * (delay + the fix's wait for the filter step). The first usable fix, and any
after ``RECOVERY_S`` of rejections (a baro restarted elsewhere, a new GNSS datum), set d outright.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from mav_ahrs.core.params import EstimatorParams

if TYPE_CHECKING:
    from mav_ahrs.core.aid_sources.context import AidContext
    from mav_ahrs.core.aid_sources.gnss import GnssControl, GnssFix

RECOVERY_S = 20.0  # rejected this long: the datum moved, not the fix


class AmslDatum:
    """The offset of the pressure altitude above GNSS MSL altitude (m), with its variance."""

    def __init__(self, params: EstimatorParams) -> None:
        self.enabled = params.enable_gnss_amsl
        self.drift_var_per_s = params.amsl_datum_drift_m_s_sqrt_hz**2
        self.noise_floor_m = params.gnss_altitude_noise_m
        self.gate_sigma = params.amsl_datum_gate_sigma
        self.offset_m: float | None = None  # None: no GNSS altitude yet, AMSL is the pressure altitude
        self.variance_m2 = math.inf
        self.time_s = -math.inf
        self.first_reject_s: float | None = None
        self.fused = 0
        self.rejected = 0
        self.starts = 0

    def amsl_m(self, pressure_height_m: float) -> float:
        return pressure_height_m if self.offset_m is None else pressure_height_m - self.offset_m

    @property
    def sigma_m(self) -> float:
        return math.sqrt(self.variance_m2)

    def update(
        self,
        t_s: float,
        pressure_height_then_m: float,
        gnss_altitude_m: float,
        vertical_accuracy_m: float | None,
    ) -> str:
        """One usable fix: ``"start"``, ``"fused"`` or ``"rejected"``. ``pressure_height_then_m`` is the
        baro-inertial height at the instant the fix describes."""
        if not (self.enabled and math.isfinite(pressure_height_then_m) and math.isfinite(gnss_altitude_m)):
            return "rejected"
        sigma = max(self.noise_floor_m, vertical_accuracy_m or 0.0)
        noise_var = sigma * sigma
        measured = pressure_height_then_m - gnss_altitude_m
        lasting = self.first_reject_s is not None and t_s - self.first_reject_s > RECOVERY_S
        if self.offset_m is None or lasting:
            self.offset_m, self.variance_m2, self.time_s = measured, noise_var, t_s
            self.first_reject_s = None
            self.starts += 1
            return "start"
        self.variance_m2 += self.drift_var_per_s * max(0.0, t_s - self.time_s)
        self.time_s = t_s
        innovation = measured - self.offset_m
        innovation_var = self.variance_m2 + noise_var
        if innovation * innovation > self.gate_sigma * self.gate_sigma * innovation_var:
            if self.first_reject_s is None:
                self.first_reject_s = t_s
            self.rejected += 1
            return "rejected"
        self.first_reject_s = None
        gain = self.variance_m2 / innovation_var
        self.offset_m += gain * innovation
        self.variance_m2 *= 1.0 - gain
        self.fused += 1
        return "fused"


def step(
    datum: AmslDatum,
    ctx: AidContext,
    sample: tuple[float, GnssFix] | None,
    gnss: GnssControl,
    height_aided: bool,
) -> None:
    """Teach the datum this filter step's fix, if there is one the GNSS aid would call usable and
    the height is the baro's (the aid's own switch does not apply: this moves no state)."""
    if sample is None or not height_aided or not datum.enabled:
        return
    t_fix, fix = sample
    if gnss.precheck(fix):
        return
    x = ctx.nominal
    back_s = gnss.delay_s + max(0.0, ctx.inputs.time_s - t_fix)
    then_m = x.height_m + x.velocity_ned_m_s[2] * back_s
    ctx.counters["amsl_datum_" + datum.update(t_fix, then_m, fix.altitude_m, fix.vertical_accuracy_m)] += 1
