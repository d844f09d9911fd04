"""Power-on (docs/calibration.md "At power-on"): the calibration store, announced and kept visible;
the self-test's verdict when due; the site learned from the autopilot's GPS (the pipeline's hooks).

:class:`CalibrationSlot` is the calibration as the service holds it, shared by the parts that read
or write it (power-on, the parameter protocol, the compass calibration).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from mav_ahrs.calibration.status import NOT_CONFIGURED, CalibrationStatus, calibration_status
from mav_ahrs.calibration.store import CalibrationError, CalibrationRecord, load_calibration
from mav_ahrs.config import ServiceConfig
from mav_ahrs.core.estimator import Estimator
from mav_ahrs.core.wmm import geomagnetic_field
from mav_ahrs.health.bit import FaultEvent, Severity
from mav_ahrs.health.selftest import SEVERITY as SELFTEST_SEVERITY
from mav_ahrs.health.selftest import ItemResult, SelfTest
from mav_ahrs.io.mavlink.health_bits import calibration_statustext
from mav_ahrs.io.samples import Position
from mav_ahrs.pipeline.site import Site
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.texts import StatusTexts

log = logging.getLogger("mav_ahrs.service")


@dataclass
class CalibrationSlot:
    """The record in use (None: uncalibrated), why the file was refused, and the CAL_* writes (or a
    saved compass fit) in the store waiting for the next power-on."""

    file: str | None
    record: CalibrationRecord | None = None
    error: CalibrationError | None = None
    pending: CalibrationRecord | None = None

    @classmethod
    def load(cls, cfg: ServiceConfig) -> CalibrationSlot:
        """Refused files leave us uncalibrated (flagged), never on garbage; raises if required."""
        slot = cls(cfg.calibration_file)
        if cfg.calibration_file is not None:
            try:
                slot.record = load_calibration(cfg.calibration_file, cfg.sensor_id)
            except CalibrationError as e:
                slot.error = e
                if cfg.calibration_required:
                    raise
                log.error("calibration refused, running uncalibrated: %s", e)
        return slot

    def status(self) -> CalibrationStatus:
        """Computed on use: a calibration replaced at run time shows at once."""
        return calibration_status(self.file, self.record, self.error)

    def newest(self) -> CalibrationRecord | None:
        """The store's newest content: what will be in effect after the next power-on."""
        return self.pending or self.record


class PowerOn:
    def __init__(
        self,
        slot: CalibrationSlot,
        selftest: SelfTest,
        *,
        estimator: Estimator,
        texts: StatusTexts,
        events: FaultEvents,
        counters: Counters,
        faultlog_configured: bool,
    ) -> None:
        self.slot = slot
        self.selftest = selftest
        self._estimator = estimator
        self._texts = texts
        self._events = events
        self._counters = counters
        self._faultlog_configured = faultlog_configured

    def announce_calibration(self) -> None:
        st = self.slot.status()
        c = self._counters
        self._texts.queue(*calibration_statustext(st.configured, st.ok, st.reason, st.uncalibrated))
        if st.uncalibrated:
            c["uncalibrated"] += 1
        if not st.ok and st.reason != NOT_CONFIGURED:
            c["calibration_refused"] += 1
            self._events.occurrence(
                "calibration_refused", {"reason": st.reason, "file": st.file, "error": st.message}
            )
        elif st.uncalibrated:
            self._events.occurrence("uncalibrated", {"reason": st.reason, "sensors": list(st.uncalibrated)})
        if st.ok:
            log.info("%s; uncalibrated: %s", st.message, ", ".join(st.uncalibrated) or "none")
        else:
            log.warning("running uncalibrated (%s): %s", st.reason, st.message)

    def tick(self) -> None:
        """The self-test verdict when due (from the bit task)."""
        try:
            results = self.selftest.poll(
                self._selftest_calibration(), self._events.faultlog_check(self._faultlog_configured)
            )
            if results is not None:
                self._report_selftest(results)
        except Exception:  # the self-test must never take the service down
            self._counters["internal_errors"] += 1
            log.exception("self-test")

    def _selftest_calibration(self) -> tuple[bool | None, str]:
        st = self.slot.status()
        if st.reason == NOT_CONFIGURED:
            return None, "not configured"
        return (True, "loaded") if st.ok else (False, f"refused: {st.reason}")

    def _report_selftest(self, results: list[ItemResult]) -> None:
        t = self._estimator.output(with_aid_status=False).time_s
        now = time.time()
        failed = [r for r in results if r.ok is False]
        for r in failed:
            self._counters["selftest_failed"] += 1
            sev = int(SELFTEST_SEVERITY[r.name])
            detail = {"reason": r.reason, **r.detail}
            self._events.add(FaultEvent(r.fault_name, sev, "set", t, now, 1, detail))
            self._texts.queue(sev, f"AHRS: selftest {r.name} FAIL: {r.reason}"[:50])
            log.warning("self-test %s FAILED: %s %s", r.name, r.reason, r.detail)
        summary = self.selftest.summary()
        sev = int(Severity.WARNING if failed else Severity.INFO)
        self._events.add(FaultEvent("selftest", sev, "occurrence", t, now, len(failed), summary))
        if failed:
            self._texts.queue(sev, f"AHRS: selftest FAIL: {' '.join(r.name for r in failed)}"[:50])
        else:
            self._texts.queue(sev, "AHRS: selftest pass")
        log.info("self-test %s: %s", self.selftest.state, {r.name: r.reason for r in results})

    # ------------------------------------------------------------------ the site (pipeline hooks)
    def site_learned(self, site: Site, fix: Position) -> None:
        """The pipeline took a site from the autopilot's GPS (mav_ahrs/pipeline/site.py): counted, logged,
        texted."""
        self._counters["site_learned"] += 1
        decl = self._estimator.params.declination_deg
        if decl is None:  # the same WMM call as set_site's, for the text and the log
            fm = geomagnetic_field(site.latitude_deg, site.longitude_deg, site.altitude_m, site.decimal_year)
            decl = fm.declination_deg
        log.info(
            "site from %s: lat %.5f lon %.5f alt %.0f m, %.3f: declination %+.2f deg",
            fix.source,
            site.latitude_deg,
            site.longitude_deg,
            site.altitude_m,
            site.decimal_year,
            decl,
        )
        self._texts.queue(
            6, f"AHRS: site from GPS {site.latitude_deg:.2f} {site.longitude_deg:.2f} decl {decl:+.1f}"
        )

    def site_refused(self, site: Site, e: ValueError) -> None:
        log.warning("site from %s not used: %s", site.source, e)
