"""The service's side of the MAVLink compass calibration (docs/calibration.md, "Over MAVLink").

:class:`MagCalLink` is a part of the service, handed its ports (:class:`MagCalPorts`): it answers
MAV_CMD_DO_START_MAG_CAL / DO_ACCEPT_MAG_CAL / DO_CANCEL_MAG_CAL (after the commands' lockout and
signature check), feeds the raw compass samples to a pure
:class:`mav_ahrs.calibration.magcal_session.MagCalSession`, sends MAG_CAL_PROGRESS while it runs and
MAG_CAL_REPORT when it ends (repeated at 1 Hz until accepted or cancelled, for a while), and on
accept (or param3 autosave) writes the fit into the calibration store and applies it.

Replies as ArduPilot's ``Compass::handle_mag_cal_command``: ACCEPTED, or FAILED for a bad compass
mask / parameter, an ACCEPT without a successful fit, or a save that cannot be done.
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.calibration.magcal_session import (
    MagCalOptions,
    MagCalResult,
    MagCalSession,
    MagCalStatus,
    field_strength_for,
    mag_record,
)
from mav_ahrs.calibration.store import CalibrationRecord, save_calibration
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.io.mavlink.encode import OutputEncoder
from mav_ahrs.io.samples import MagSample
from mav_ahrs.service import param_table
from mav_ahrs.service.power_on import CalibrationSlot

log = logging.getLogger("mav_ahrs.magcal")

COMPASS_ID = 0  # we have one compass: bit 0 of the MAVLink compass masks
PROGRESS_PERIOD_S = 0.25  # MAG_CAL_PROGRESS at 4 Hz while running
REPORT_PERIOD_S = 1.0  # MAG_CAL_REPORT at 1 Hz once ended, as ArduPilot streams it ...
REPORT_REPEATS = 60  # ... until accepted or cancelled, but not for ever (a GCS that went away)
REPORT_REPEATS_SAVED = 5  # autosaved: nothing to accept, a few copies against loss
NO_DATA_S = 3.0  # running with no compass sample for this long (wall clock): fail (ArduPilot: 1 s)
SEV_ERROR, SEV_WARNING, SEV_INFO = 3, 4, 6

COUNTERS = (
    "magcal_started",
    "magcal_success",
    "magcal_failed",
    "magcal_accepted",
    "magcal_accept_refused",
    "magcal_cancelled",
    "magcal_save_errors",
)


@dataclass(frozen=True)
class MagCalPorts:
    """What the compass calibration is handed: the store's place and the calibration slot it writes,
    ``apply`` to put a record in use at once, the mode's write permission, and the ways out."""

    calibration_file: str | None
    sensor_id: str | None
    slot: CalibrationSlot
    params: Callable[[], EstimatorParams]
    apply: Callable[[CalibrationRecord], None]
    writes_allowed: Callable[[], bool]
    encoder: Callable[[], OutputEncoder | None]
    send: Callable[[bytes, str], None]
    text: Callable[[int, str, str], bool]  # (severity, text, rate-limit bucket)
    occurrence: Callable[[str, dict[str, Any]], None]
    counters: dict[str, int]


class MagCalLink:
    def __init__(self, ports: MagCalPorts) -> None:
        self.ports = ports
        self.session: MagCalSession | None = None
        self.saved = False  # the current session's fit is in the store
        self._reports_sent = 0
        self._next_progress = 0.0
        self._next_report = 0.0
        self._last_raw_wall = 0.0
        self._attempt_seen = 1

    # ------------------------------------------------------------------ samples
    def raw_sample(self, sample: MagSample) -> None:
        """Every raw compass sample, before any calibration correction (the pipeline's raw tap)."""
        s = self.session
        if s is None or not s.status.running:
            return
        self._last_raw_wall = time.monotonic()
        if s.add_sample(sample.t_s, sample.field_gauss) or s.attempt != self._attempt_seen:
            self._after_change()

    # ------------------------------------------------------------------ commands
    def command(self, msg: Any) -> int:
        """One allowed (factory, signed) calibration COMMAND_LONG: its MAV_RESULT."""
        p1 = float(msg.param1)
        if not (math.isfinite(p1) and 0 <= p1 <= 255):
            return int(mavlink2.MAV_RESULT_FAILED)
        mask = int(p1)
        if msg.command == mavlink2.MAV_CMD_DO_START_MAG_CAL:
            return self._start(mask, msg)
        if msg.command == mavlink2.MAV_CMD_DO_ACCEPT_MAG_CAL:
            return self._accept(mask or 0xFF)
        if msg.command == mavlink2.MAV_CMD_DO_CANCEL_MAG_CAL:
            return self._cancel()
        return int(mavlink2.MAV_RESULT_UNSUPPORTED)  # MAV_CMD_PREFLIGHT_CALIBRATION: not here

    def _start(self, mask: int, msg: Any) -> int:
        if mask & ~(1 << COMPASS_ID):
            missing = next(i for i in range(8) if mask & (1 << i) and i != COMPASS_ID)
            self._text(SEV_WARNING, f"Mag({missing}) not present")
            return int(mavlink2.MAV_RESULT_FAILED)
        delay = float(msg.param4)
        if not (math.isfinite(delay) and 0 <= delay <= 3600):
            return int(mavlink2.MAV_RESULT_FAILED)
        if self.session is not None and self.session.status.running:
            return int(mavlink2.MAV_RESULT_ACCEPTED)  # as ArduPilot: a running calibration goes on
        p = self.ports.params()
        field = field_strength_for(
            p.mag_field_gauss, p.latitude_deg, p.longitude_deg, p.altitude_m, p.decimal_year
        )
        # param5 (autoreboot) is ignored: an accepted fit applies at once, no reboot needed.
        options = MagCalOptions(retry=msg.param2 != 0, autosave=msg.param3 != 0, delay_s=delay)
        self.session = MagCalSession(field, options)
        self.saved = False
        self._reports_sent = 0
        self._attempt_seen = 1
        self._last_raw_wall = time.monotonic()
        self._next_progress = 0.0
        self.ports.counters["magcal_started"] += 1
        log.info("compass calibration started: field %s G, %s", field, options)
        self._text(SEV_INFO, f"Mag({COMPASS_ID}) cal started")
        self.send_progress()
        return int(mavlink2.MAV_RESULT_ACCEPTED)

    def _accept(self, mask: int) -> int:
        c = self.ports.counters
        s = self.session
        result = s.result if s is not None else None
        if (
            not mask & (1 << COMPASS_ID)
            or s is None
            or result is None
            or s.status is not MagCalStatus.SUCCESS
        ):
            c["magcal_accept_refused"] += 1
            self._text(SEV_WARNING, f"Mag({COMPASS_ID}) accept refused: no successful fit")
            if s is not None and mask & (1 << COMPASS_ID) and not s.status.running:
                self.session = None  # as ArduPilot: an accepted failure stops the reports
            return int(mavlink2.MAV_RESULT_FAILED)
        if not self.saved and not self._save(result):
            c["magcal_accept_refused"] += 1
            return int(mavlink2.MAV_RESULT_FAILED)
        c["magcal_accepted"] += 1
        self.session = None  # as ArduPilot: accepted, the calibrator stops (no more reports)
        return int(mavlink2.MAV_RESULT_ACCEPTED)

    def _cancel(self) -> int:
        if self.session is not None:
            self.session.cancel()
            self.session = None
            self.ports.counters["magcal_cancelled"] += 1
            self._text(SEV_INFO, f"Mag({COMPASS_ID}) cal cancelled")
        return int(mavlink2.MAV_RESULT_ACCEPTED)

    # ------------------------------------------------------------------ the end of an attempt
    def _after_change(self) -> None:
        s = self.session
        assert s is not None
        if s.attempt != self._attempt_seen:  # a failed attempt, retried (param2)
            self._attempt_seen = s.attempt
            if s.result is not None:
                self._failed(s.result, retrying=True)
        if s.status.running:
            return
        result = s.result
        assert result is not None
        if result.status is MagCalStatus.SUCCESS:
            self.ports.counters["magcal_success"] += 1
            self._text(SEV_INFO, result.text(COMPASS_ID))
            log.info("compass calibration succeeded:\n%s", result.report.text() if result.report else "")
            if s.options.autosave:
                self._save(result)
        else:
            self._failed(result, retrying=False)
        self._next_report = 0.0
        self.send_report()

    def _failed(self, result: MagCalResult, retrying: bool) -> None:
        self.ports.counters["magcal_failed"] += 1
        self.ports.occurrence(
            "magcal_failed",
            {"status": result.status.name, "attempt": result.attempt, "reasons": list(result.reasons[:4])},
        )
        self._text(SEV_ERROR, result.text(COMPASS_ID))
        if retrying:
            self._text(SEV_INFO, f"Mag({COMPASS_ID}) cal retrying: attempt {result.attempt + 1}")
        log.warning("compass calibration attempt %d failed: %s", result.attempt, "; ".join(result.reasons))

    def _save(self, result: MagCalResult) -> bool:
        """The fit into the calibration store (atomically) and into use. False (texted) if it cannot be."""
        ports, slot = self.ports, self.ports.slot
        if ports.calibration_file is None:
            self._text(SEV_WARNING, f"Mag({COMPASS_ID}) not saved: no calibration_file configured")
            return False
        err = slot.error
        if err is not None and err.reason != "missing":  # never overwrite it (corrupt, another sensor's)
            return self._save_failed(f"calibration file refused ({err.reason})", str(err))
        path = Path(ports.calibration_file)
        # The store's newest content: pending CAL_* parameter writes stay in it (and stay pending).
        pending: CalibrationRecord | None = slot.pending
        base: CalibrationRecord | None = pending or slot.record
        sensor_id = base.sensor_id if base is not None else (ports.sensor_id or param_table.DEFAULT_SENSOR_ID)
        date = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        record = mag_record(base, result, sensor_id, date)
        try:
            save_calibration(path, record)
        except OSError as e:
            return self._save_failed(f"save failed: {e.strerror or e}", str(e))
        # In effect at once: the record in use gets the new mag section (and nothing pending).
        in_use = record if pending is None else mag_record(slot.record, result, sensor_id, date)
        if pending is not None:
            slot.pending = record
        slot.record = in_use
        ports.apply(in_use)  # the correction, and the hard-iron states reset (they learned the old input)
        slot.error = None
        self.saved = True
        self._reports_sent = 0
        log.info("compass calibration saved to %s", path)
        self._text(SEV_INFO, f"Mag({COMPASS_ID}) calibration saved")
        return True

    def _save_failed(self, short: str, detail: str) -> bool:
        self.ports.counters["magcal_save_errors"] += 1
        self.ports.occurrence("magcal_save_failed", {"error": detail})
        self._text(SEV_ERROR, f"Mag({COMPASS_ID}) not saved: {short}")
        log.error("compass calibration not saved: %s", detail)
        return False

    # ------------------------------------------------------------------ messages
    def _text(self, severity: int, text: str) -> None:
        self.ports.text(severity, text[:50], f"magcal:{text}")

    def send_progress(self) -> None:
        enc, s = self.ports.encoder(), self.session
        if enc is None or s is None:
            return
        p = s.progress()
        data = enc.mag_cal_progress(
            COMPASS_ID,
            1 << COMPASS_ID,
            int(p.status),
            p.attempt,
            p.completion_pct,
            p.completion_mask,
            p.direction,
        )
        self.ports.send(data, "MAG_CAL_PROGRESS")

    def send_report(self) -> None:
        enc, s = self.ports.encoder(), self.session
        if enc is None or s is None or s.result is None or s.status.running:
            return
        r = s.result
        data = enc.mag_cal_report(COMPASS_ID, 1 << COMPASS_ID, int(r.status), self.saved, r.report_fields())
        self._reports_sent += 1
        self.ports.send(data, "MAG_CAL_REPORT")

    def tick(self, now: float) -> None:
        """Progress while running, the report once ended; the no-data and factory-mode checks."""
        s = self.session
        if s is None:
            return
        if s.status.running:
            if not self.ports.writes_allowed():
                s.fail("cal stopped: factory mode left")
                self._after_change()
            elif now - self._last_raw_wall > NO_DATA_S:
                s.fail("cal failed: no compass data")
                self._after_change()
            elif now >= self._next_progress:
                self._next_progress = now + PROGRESS_PERIOD_S
                self.send_progress()
            return
        limit = REPORT_REPEATS_SAVED if self.saved else REPORT_REPEATS
        if now >= self._next_report and self._reports_sent < limit:
            self._next_report = now + REPORT_PERIOD_S
            self.send_report()

    async def run(self) -> None:
        while True:
            await asyncio.sleep(PROGRESS_PERIOD_S / 2)
            self.tick(time.monotonic())
