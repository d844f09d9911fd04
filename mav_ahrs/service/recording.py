"""Factory recording (mav_ahrs/service/tlog_recorder.py): every received frame to a tlog, in factory
mode only.

A recording waits for the mode decision: factory mode starts it (with what power-on held), any other
mode refuses it, and leaving factory mode ends it. I/O errors stop it, counted and fault-logged once.
"""

from __future__ import annotations

import logging
import math
import time

from mav_ahrs.health.bit import FaultEvent, Severity
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.mode_machine import Mode, ModeManager
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.texts import StatusTexts
from mav_ahrs.service.tlog_recorder import TlogRecorder

log = logging.getLogger("mav_ahrs.service")


class Recording:
    def __init__(
        self,
        recorder: TlogRecorder,
        *,
        modes: ModeManager,
        texts: StatusTexts,
        events: FaultEvents,
        counters: Counters,
    ) -> None:
        self.recorder = recorder
        self._modes = modes
        self._texts = texts
        self._events = events
        self._counters = counters
        self._failure_reported = False

    def frame(self, data: bytes) -> None:
        """One received frame (an input link's), while the recording may still take it."""
        if self.recorder.active:
            self.recorder.frame(data)

    def for_mode(self) -> None:
        """Factory mode starts the recording (with what power-on held); any other mode refuses or ends it."""
        rec, mode = self.recorder, self._modes.mode
        if not rec.active:
            return
        if mode is Mode.FACTORY and rec.state == "pending":
            if rec.start():
                log.info("recording every received frame to %s", rec.path)
                self._texts.queue(6, "AHRS: recording tlog (factory mode)")
            return
        if mode is Mode.FACTORY:
            return
        if rec.state == "pending":
            rec.refuse(f"{mode.label} mode")
            self._counters["record_refused"] += 1
            self._events.occurrence("record_refused", {"file": rec.path, "reason": rec.reason})
            self._texts.queue(4, f"AHRS: record refused ({mode.label} mode)")
            log.warning("recording to %s refused: factory mode only (mode is %s)", rec.path, rec.reason)
        else:
            rec.stop("factory mode left")
            self._texts.queue(4, "AHRS: recording stopped: factory mode left")
            log.warning("recording to %s stopped: factory mode left (%d frames)", rec.path, rec.records)

    def tick(self) -> None:
        """The recording's flush (from the bit task)."""
        rec = self.recorder
        rec.tick()
        self._counters["record_frames"] = rec.records
        if rec.state == "failed" and not self._failure_reported:
            self._failed()

    def _failed(self) -> None:
        rec = self.recorder
        self._failure_reported = True
        self._counters["record_errors"] += 1
        self._events.add(
            FaultEvent(
                "record_io_error",
                int(Severity.ERROR),
                "occurrence",
                math.nan,
                time.time(),
                1,
                {"file": rec.path, "reason": rec.reason, "frames": rec.records},
            )
        )
        self._texts.queue(3, "AHRS: recording stopped: I/O error")

    def stop(self) -> None:
        """At shutdown (before the fault log closes: its events get written)."""
        rec = self.recorder
        rec.stop("shutdown")
        self._counters["record_frames"] = rec.records
        if rec.state == "failed" and not self._failure_reported:
            self._failed()
        log.info(
            "recording %s: %s (%d frames, %d bytes)", rec.path, rec.state, rec.records, rec.bytes_written
        )
