"""The replay pass: every item of the chosen streams through the sample pipeline the live service
runs, the stream timing, references and events kept as they come."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.core import kernels
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.io import imu_blend
from mav_ahrs.io.logs.records import Event, Item, RefAltitude, RefAttitude
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample, Position
from mav_ahrs.pipeline import OutputHandler, SamplePipeline, SiteHooks, Taps
from mav_ahrs.pipeline.site import RELEARN_KM, Site, SiteLearner
from mav_ahrs.replay.log_survey import ReplaySetup
from mav_ahrs.replay.results import ReplayOptions
from mav_ahrs.replay.series import ReferenceBuilder, SolutionRecorder
from mav_ahrs.replay.timing import StreamTiming


class ReplayPass:
    """The replay pass: every item of the chosen streams through the sample pipeline (when the
    estimator runs), the stream timing, references and events kept as they come."""

    def __init__(
        self, setup: ReplaySetup, opts: ReplayOptions, cal: Corrector,
        on_output: Callable[[EstimatorOutput], None] | None,
    ) -> None:  # fmt: skip
        params = setup.params
        self.setup = setup
        self.notes: list[str] = []
        self.site_note = setup.site_note
        self.sites_learned = 0
        self.rec = SolutionRecorder(opts.rate_hz)
        self.refs = ReferenceBuilder()
        self.events: list[Event] = []
        # Bounded: per-stream interval tables and per-second bins, never every stamp.
        self.imu_t = StreamTiming(params.imu_max_dt_s)
        self.mag_t = StreamTiming(1.0)
        self.baro_t = StreamTiming(params.baro_timeout_s)
        self.t_first_imu: float | None = None
        self.t_last_imu = 0.0
        self.held_n = {"mag": 0, "baro": 0}  # unchanged values emitted as genuine readings (io.held)
        self.sensor_rates: dict[str, float] = {}
        self.est: Estimator | None = None
        self.pipe: SamplePipeline | None = None
        self.peers: Any = None
        names = imu_blend.members(setup.imu) if setup.imu else ()
        self.blend = imu_blend.ImuBlend(names) if len(names) > 1 else None
        if not setup.verdict.ok:
            return
        if opts.compare:
            from mav_ahrs.replay.compare import Peers

            self.peers = Peers(opts.compare, setup.median_imu_dt_s, opts.rate_hz)
        self.est = Estimator(params, kernels=kernels.load())  # the backend select() recorded
        self.pipe = SamplePipeline(
            self.est, cal,
            taps=self._peer_taps(),
            clock=self.rec.clock,
            on_output=self._recorded if on_output is None else self._recorded_and(on_output),
            site=SiteLearner(params),
            site_hooks=SiteHooks(learned=self._site_learned, refused=self._site_refused),
            wall_clock=lambda: setup.unix_s,
        )  # fmt: skip

    def _peer_taps(self) -> Taps:
        peers = self.peers
        if peers is None:
            return Taps()
        return Taps(imu_corrected=peers.imu, mag_corrected=lambda t_s, field: peers.mag(field))

    def _recorded(self, out: EstimatorOutput, due: list[Any]) -> None:
        self.rec.on_output(out, due)

    def _recorded_and(self, hook: Callable[[EstimatorOutput], None]) -> OutputHandler:
        def both(out: EstimatorOutput, due: list[Any]) -> None:
            self.rec.on_output(out, due)
            hook(out)

        return both

    def _site_learned(self, site: Site, fix: Position) -> None:
        self.sites_learned += 1
        if self.sites_learned > 1:  # a fix past RELEARN_KM from the site in use
            moved = f"the fix moved more than {RELEARN_KM:g} km"
            self.notes.append(f"site re-learned at {fix.t_s:.1f} s: {moved}")
        self.site_note = (
            f"{site.latitude_deg:.5f}, {site.longitude_deg:.5f}, {site.altitude_m:.0f} m from the 3-D fix "
            f"({fix.source}) learned at {fix.t_s:.1f} s, as the live service learns it (before it, heading "
            "magnetic and no earth rate)"
        )

    def _site_refused(self, site: Site, exc: ValueError) -> None:
        del site
        self.notes.append(f"a fix was not usable as the site: {exc}")

    def end(self) -> None:
        """The log has ended: the blend's last instant, if a member never reported it."""
        if self.blend is not None:
            for blended in self.blend.flush():
                self._imu(blended)

    def blend_notes(self) -> list[str]:
        """What the IMU blend could not do whole (partial, late and non-finite members), if anything."""
        if self.blend is None or not any(self.blend.counts().values()):
            return []
        said = ", ".join(f"{k.replace('_', '-')} {v}" for k, v in self.blend.counts().items() if v)
        return [f"IMU blend {self.blend.label}: instants with a member missing or left out: {said}"]

    def _imu(self, item: ImuSample) -> None:
        self.imu_t.add(item.t_s)
        if self.t_first_imu is None:
            self.t_first_imu = self.mag_t.t0_s = self.baro_t.t0_s = self.imu_t.t0_s = item.t_s
        self.t_last_imu = item.t_s
        if self.pipe is not None:
            self.pipe.push_imu(item)

    def item(self, item: Item) -> None:
        """One item of the log, in its order."""
        s = self.setup
        pipe = self.pipe
        if isinstance(item, ImuSample):
            if self.blend is not None:
                if item.source in self.blend.names:
                    for blended in self.blend.push(item):
                        self._imu(blended)
            elif item.source == s.imu:
                self._imu(item)
        elif isinstance(item, MagSample):
            if item.source != s.mag:
                return
            self.mag_t.add(item.t_s)
            self.held_n["mag"] += item.held
            if item.rate_hz:
                self.sensor_rates["mag"] = item.rate_hz
            if pipe is not None:
                pipe.push_mag(item)
        elif isinstance(item, BaroSample):
            if item.source != s.baro:
                return
            self.baro_t.add(item.t_s)
            self.held_n["baro"] += item.held
            if item.rate_hz:
                self.sensor_rates["baro"] = item.rate_hz
            if pipe is not None:
                pipe.push_baro(item)
        elif isinstance(item, RefAttitude | RefAltitude):
            self.refs.add(item)
        elif isinstance(item, Event) and item.kind == "vehicle":
            if self.est is not None:  # the vehicle-model aid, picked as the live service picks it
                self.est.set_vehicle_type(int(item.value))
        elif isinstance(item, Event):
            self.events.append(item)
            if self.est is not None and item.kind in ("armed", "disarmed"):
                self.est.set_armed(item.kind == "armed")
        elif pipe is not None:
            pipe.push(item)  # GNSS, position fixes and UNIX time
