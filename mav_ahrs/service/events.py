"""Fault events: the batch written to the fault log (mav_ahrs/health/faultlog.py) with the BIT's.

Every part reports here: ``occurrence`` (a lockout, a refusal; with the mode it happened in),
``report_once`` (at most once per REPORT_INTERVAL_S per name), ``unexpected`` (an exception nobody
expected: counted, logged with its traceback, fault-logged the first time per kind). The batch is
taken by the bit task and written off the loop; ``flush`` writes it now.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

from mav_ahrs.health.bit import FaultEvent, Severity
from mav_ahrs.service.stats import Counters

log = logging.getLogger("mav_ahrs.service")

REPORT_INTERVAL_S = 10.0  # a named input rejection is fault-logged at most this often per kind


class FaultEvents:
    def __init__(self, counters: Counters, mode_label: Callable[[], str]) -> None:
        self._counters = counters
        self._mode_label = mode_label
        self.batch: list[FaultEvent] = []
        self.faultlog: Any = None  # mav_ahrs.health.faultlog.FaultLog, opened by the app's run()
        self._reported: dict[str, tuple[int, float]] = {}  # name -> (value, wall) last logged
        self._unexpected_kinds: dict[str, int] = {}

    def add(self, event: FaultEvent) -> None:
        self.batch.append(event)

    def extend(self, events: list[FaultEvent]) -> None:
        self.batch.extend(events)

    def occurrence(self, name: str, detail: dict[str, Any]) -> None:
        """An occurrence for the fault log (written with the BIT batch)."""
        self.batch.append(
            FaultEvent(
                name=name,
                severity=int(Severity.WARNING),
                event="occurrence",
                t_s=math.nan,
                wall_s=time.time(),
                count=1,
                detail={"mode": self._mode_label(), **detail},
            )
        )

    def report_once(self, name: str, detail: dict[str, Any]) -> None:
        """A fault-log occurrence, at most once per REPORT_INTERVAL_S per name."""
        now = time.monotonic()
        count, last = self._reported.get(name, (0, -math.inf))
        if now - last >= REPORT_INTERVAL_S:
            self._reported[name] = (count, now)
            self.occurrence(name, detail)

    def report_count(self, name: str, value: int, now: float) -> int | None:
        """A counter that grew: the growth since it was last reported, at most once per
        REPORT_INTERVAL_S per name (the occurrence is the caller's); None if not due."""
        seen, last = self._reported.get(name, (0, -math.inf))
        if value > seen and now - last >= REPORT_INTERVAL_S:
            self._reported[name] = (value, now)
            return seen
        return None

    def unexpected(self, where: str, exc: BaseException) -> None:
        """An exception nobody expected: counted, logged with its traceback and written to the fault
        log the first time per kind (where + type), counted only after."""
        self._counters["internal_errors"] += 1
        kind = f"{where}: {type(exc).__name__}"
        n = self._unexpected_kinds.get(kind, 0)
        self._unexpected_kinds[kind] = n + 1
        if n:
            log.debug("again (%d): %s: %s", n + 1, kind, exc)
            return
        log.error("unexpected error in %s (carrying on)", where, exc_info=exc)
        self.batch.append(
            FaultEvent(
                "internal_error",
                int(Severity.ERROR),
                "occurrence",
                math.nan,
                time.time(),
                1,
                {"where": where, "error": f"{type(exc).__name__}: {exc}"[:200]},
            )
        )

    def take(self) -> list[FaultEvent]:
        batch, self.batch = self.batch, []
        return batch

    def write(self, batch: list[FaultEvent]) -> None:
        try:
            self._counters["faultlog_rows"] += self.faultlog.write(batch)
        except Exception:
            self._counters["faultlog_errors"] += 1
            log.exception("fault log write failed (%d events lost)", len(batch))

    def flush(self) -> None:
        """Write the pending events now (synchronously)."""
        batch = self.take()
        if batch and self.faultlog is not None:
            self.write(batch)

    def faultlog_check(self, configured: bool) -> tuple[bool | None, str]:
        """The self-test's fault-log item."""
        if not configured:
            return None, "disabled"
        if self.faultlog is None:
            return False, "cannot be opened"
        if self._counters["faultlog_errors"]:
            return False, "write errors"
        return True, "writable"
