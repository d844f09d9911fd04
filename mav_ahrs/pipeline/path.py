"""The one path from decoded SI samples to the estimator and its outputs, live and in replay.

    sample -> taps (raw: BIT, self-test, compass calibration) -> calibration correction
           -> taps (corrected) -> estimator -> sample-time output clock -> outputs
    position / UNIX time -> site learning (one rule: mav_ahrs.pipeline.site.SiteLearner) -> estimator

The live service, the replay and the batch helper each build one :class:`SamplePipeline` and push
every sample through it, so that the same samples give the same outputs everywhere (a recorded live
run replays bit for bit). The pipeline does no I/O and knows no MAVLink: what a tap or an output does
is its owner's business, handed in as callables. Time is the samples' own; the only outside clock is
the receiver's UNIX time (``wall_clock``), used for the magnetic model's date when a site is learned
and the autopilot sent no time of its own.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.correction import SampleCorrection
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.io.samples import (
    AirspeedSample,
    BaroSample,
    GnssSample,
    ImuSample,
    MagSample,
    Position,
    Sample,
    SiteSample,
    SystemTime,
    Vec3,
)
from mav_ahrs.pipeline.clock import SampleClock
from mav_ahrs.pipeline.site import Site, SiteLearner


def _no_clock() -> float | None:
    return None


@dataclass(frozen=True)
class Taps:
    """Hooks on the sample path, each optional. The raw taps see the sample as received (saturation
    and the compass calibration's fit are properties of the sensor's own output); the corrected taps
    see what the estimator gets; ``imu_accepted`` runs after the estimator took an IMU sample and
    before the outputs it makes due."""

    imu: Callable[[ImuSample], None] | None = None
    mag: Callable[[MagSample], None] | None = None
    baro: Callable[[BaroSample], None] | None = None
    imu_corrected: Callable[[float, Vec3, Vec3], None] | None = None
    mag_corrected: Callable[[float, Vec3], None] | None = None
    imu_accepted: Callable[[ImuSample], None] | None = None


@dataclass(frozen=True)
class SiteHooks:
    """What the owner hears of site learning: a site applied, or one the estimator refused."""

    learned: Callable[[Site, Position], None] | None = None
    refused: Callable[[Site, ValueError], None] | None = None


OutputHandler = Callable[[EstimatorOutput, list[Any]], None]
"""Called with the solution and the outputs (clock keys) due at that sample, in the clock's order."""


class SamplePipeline:
    """Taps, calibration correction, estimator, site learning and the output clock, in that order.

    ``clock`` decides which outputs fall due at each accepted IMU sample; ``on_output(out, due)``
    then gets ``estimator.output()`` once. Without a clock nothing is emitted (the batch helper reads
    the estimator after every sample itself). ``site``: a learner to feed positions and UNIX times
    to; None learns nothing. ``corrector`` may be replaced at any time (a new calibration applied).
    """

    def __init__(
        self,
        estimator: Estimator,
        corrector: Corrector | None = None,
        *,
        taps: Taps | None = None,
        clock: SampleClock[Any] | None = None,
        on_output: OutputHandler | None = None,
        site: SiteLearner | None = None,
        site_hooks: SiteHooks | None = None,
        wall_clock: Callable[[], float | None] = _no_clock,
    ) -> None:
        self.estimator = estimator
        self.taps = taps if taps is not None else Taps()
        self.clock = clock
        self.on_output = on_output
        self.site = site
        self.site_hooks = site_hooks if site_hooks is not None else SiteHooks()
        self.wall_clock = wall_clock
        self._cal = SampleCorrection(corrector if corrector is not None else Corrector())

    @property
    def corrector(self) -> Corrector:
        """The calibration correction applied to every IMU and compass sample."""
        return self._cal.corrector

    @corrector.setter
    def corrector(self, value: Corrector) -> None:
        self._cal = SampleCorrection(value)

    # ------------------------------------------------------------------ samples
    def push(self, sample: Sample | SiteSample) -> bool:
        """Any sample; True if it was an IMU sample the estimator accepted."""
        if isinstance(sample, ImuSample):
            return self.push_imu(sample)
        if isinstance(sample, MagSample):
            self.push_mag(sample)
        elif isinstance(sample, BaroSample):
            self.push_baro(sample)
        elif isinstance(sample, GnssSample):
            self.push_gnss(sample)
        elif isinstance(sample, AirspeedSample):
            self.estimator.push_airspeed(sample.t_s, sample.eas_m_s)
        elif isinstance(sample, Position):
            self.push_position(sample)
        elif isinstance(sample, SystemTime):
            self.push_system_time(sample)
        return False

    def push_imu(self, sample: ImuSample) -> bool:
        """Taps, correction, estimator, then the outputs now due. True if the estimator accepted it."""
        taps = self.taps
        if taps.imu is not None:
            taps.imu(sample)
        cal = self._cal
        if cal.corrects_imu:
            gyro, accel = cal.imu(sample)
        else:
            gyro, accel = sample.gyro_rad_s, sample.accel_m_s2
        if taps.imu_corrected is not None:
            taps.imu_corrected(sample.t_s, gyro, accel)
        if not self.estimator.push_imu(sample.t_s, gyro, accel, sample.temperature_c):
            return False
        if taps.imu_accepted is not None:
            taps.imu_accepted(sample)
        clock = self.clock
        if clock is not None:
            due = clock.due(sample.t_s)
            if due and self.on_output is not None:
                self.on_output(self.estimator.output(), due)
        return True

    def push_mag(self, sample: MagSample) -> None:
        taps = self.taps
        if taps.mag is not None:
            taps.mag(sample)
        cal = self._cal
        field = cal.mag(sample) if cal.corrects_mag else sample.field_gauss
        if taps.mag_corrected is not None:
            taps.mag_corrected(sample.t_s, field)
        self.estimator.push_mag(sample.t_s, field)

    def push_baro(self, sample: BaroSample) -> None:
        if self.taps.baro is not None:
            self.taps.baro(sample)
        self.estimator.push_baro(sample.t_s, sample.pressure_pa, sample.temperature_c)

    def push_gnss(self, sample: GnssSample) -> None:
        self.estimator.push_gnss(sample.t_s, sample.fix)

    # ------------------------------------------------------------------ site
    def push_system_time(self, sample: SystemTime) -> None:
        if self.site is not None:
            self.site.clock(sample.unix_time_s)

    def push_position(self, fix: Position) -> Site | None:
        """A position fix to the site learner; the site applied to the estimator, or None."""
        learner = self.site
        if learner is None or not learner.enabled or not fix.fix_3d:
            return None
        if fix.unix_time_s is not None:
            learner.clock(fix.unix_time_s)
        site = learner.position(fix.lat_deg, fix.lon_deg, fix.alt_m, fix.source, self.wall_clock())
        if site is None:
            return None
        hooks = self.site_hooks
        try:
            self.estimator.set_site(site.latitude_deg, site.longitude_deg, site.altitude_m, site.decimal_year)
        except ValueError as e:
            if hooks.refused is not None:
                hooks.refused(site, e)
            return None
        if hooks.learned is not None:
            hooks.learned(site, fix)
        return site
