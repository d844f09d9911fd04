"""Fault events' routing: the built-in test's low-rate checks and its events (STATUSTEXT queue and
the fault-log batch), the named input rejections (clock and source checks), the signing state to
disk, and the bit task that writes the batch off the loop."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from mav_ahrs.core.estimator import Estimator
from mav_ahrs.health.bit import BitMonitor, FaultEvent, Severity
from mav_ahrs.io.mavlink import signing
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.texts import StatusTexts

SIGNING_SAVE_S = 1.0  # the signing state is persisted at most this often (and before a write applies)
# Ingest rejections worth a fault-log row (named, counted): the clock and source checks.
REPORTED_INGEST = (
    *tuple(
        f"{s}_{e}"
        for s in ("imu", "mag", "baro")
        for e in ("time_invalid", "time_jump", "time_back", "two_clocks", "clock_changes", "reboots")
    ),
    "wrong_source",
    "wrong_component",
    "unsigned_refused",
    "source_changes",
    "boot_changes",
    "gnss_source_switches",
)


class FaultRouting:
    """``power_on_tick`` runs in the bit task between the BIT's and the input checks."""

    def __init__(
        self,
        bit: BitMonitor,
        *,
        estimator: Estimator,
        ingest_counters: dict[str, int],
        signing_state: signing.SigningState | None,
        texts: StatusTexts,
        events: FaultEvents,
        counters: Counters,
        flush_hz: float,
        power_on_tick: Callable[[], None],
    ) -> None:
        self.bit = bit
        self._estimator = estimator
        self._ingest_counters = ingest_counters
        self._signing = signing_state
        self._signing_saved = time.monotonic()
        self._texts = texts
        self._events = events
        self._counters = counters
        self._period = 1.0 / flush_hz
        self._power_on_tick = power_on_tick

    def bit_tick(self) -> list[FaultEvent]:
        """The low-rate checks, then route the new events: STATUSTEXT queue and the fault-log batch."""
        est = self._estimator
        self.bit.tick(est.output(), est.covariance, est.counters)
        events = self.bit.drain()
        self._counters["bit_events"] += len(events)
        for e in events:
            if e.event == "set":
                self._texts.put(e.severity, f"AHRS BIT: {e.name} FAULT")
            elif e.event == "cleared":
                self._texts.put(int(Severity.INFO), f"AHRS BIT: {e.name} ok")
        self._events.extend(events)
        self._texts.flush()
        return events

    def input_tick(self) -> None:
        """Named input rejections (clock and source checks) to the fault log, at most once per kind per
        REPORT_INTERVAL_S; a second clock also as a STATUSTEXT; the signing state to disk."""
        now = time.monotonic()
        counters = self._ingest_counters
        for name in REPORTED_INGEST:
            value = counters.get(name, 0)
            seen = self._events.report_count(name, value, now)
            if seen is None:
                continue
            self._events.occurrence(f"input_{name}", {"count": value - seen, "total": value})
            if name.endswith("_two_clocks"):
                self._texts.queue(3, f"AHRS: 2nd clock on {name.split('_')[0]} stream refused")
            elif name == "source_changes":
                self._texts.queue(4, "AHRS: sensor source changed")
            elif name == "gnss_source_switches":
                self._texts.queue(4, "AHRS: GNSS source switched")
        sig = self._signing
        if sig is not None and now - self._signing_saved >= SIGNING_SAVE_S:
            self._signing_saved = now
            sig.save()

    def close(self) -> None:
        """At shutdown, before the fault log closes: the last checks and the batch written."""
        self.bit_tick()
        self._events.flush()
        self._events.faultlog.close()

    async def task(self) -> None:
        while True:
            await asyncio.sleep(self._period)
            try:
                self.bit_tick()
                self._power_on_tick()
                self.input_tick()
            except Exception as e:  # noqa: BLE001 - counted and logged; the batch below is still written
                self._events.unexpected("bit", e)
            batch = self._events.take()
            if batch and self._events.faultlog is not None:
                # SQLite commits off the loop: a slow disk must not stall the sample path.
                await asyncio.to_thread(self._events.write, batch)
