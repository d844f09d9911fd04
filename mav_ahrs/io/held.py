"""Held values: a slow sensor resent in a faster carrier message (ArduPilot's 10 Hz baro in a 50 Hz
SCALED_PRESSURE, its compass in every 200 Hz RAW_IMU) repeats its last value between updates.

A repeat is not a new measurement, but an unchanged value is not always a repeat: a still, quantised
or noise-free sensor measures the same value again. So, per stream:

* a value that differs from the previous message's is a new reading: emitted (``held=False``);
* the true update interval is estimated from the times between value changes (the 10th percentile
  of the last 512, since a genuinely unchanged reading makes one interval a multiple of it);
* an unchanged value is dropped as a repeat until ``HOLD_FACTOR`` true intervals have passed since
  the last emitted sample; then the sensor has surely updated, the reading is genuine and it is
  emitted with ``held=True``, at most once per true interval (never as an extra measurement).
  Before the interval is known, and at the longest, that wait is ``HOLD_MAX_S``.

The estimate is on every emitted sample (``rate_hz``), so that a filter can weight a held stream
by its true rate. Pure: no clock but the samples' own times.
"""

from __future__ import annotations

import bisect
from collections import deque

HOLD_FACTOR = 1.5
HOLD_MAX_S = 1.0
WINDOW = 512  # change intervals kept (a long memory: a still sensor makes long ones)
PERCENTILE = 0.10


class HeldTracker:
    """One stream's change / repeat bookkeeping. ``update(raw, t_s)`` -> (emit, held)."""

    __slots__ = (
        "_intervals", "_sorted", "changes", "held", "interval_s", "last_change_t", "last_emit_t", "last_raw",
    )

    def __init__(self) -> None:
        self.last_raw: tuple[float, ...] | None = None
        self.last_change_t: float | None = None
        self.last_emit_t: float | None = None
        self._intervals: deque[float] = deque()  # arrival order, for dropping the oldest
        # The same, in order: sorting 512 per change was 5 % of the service's profile at 200 Hz.
        self._sorted: list[float] = []
        self.interval_s: float | None = None
        self.changes = 0
        self.held = 0  # unchanged values emitted as genuine readings

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.interval_s if self.interval_s else 0.0

    def reset(self) -> None:
        """A new boot: nothing to be a repeat of (the interval estimate is kept: same sensor)."""
        self.last_raw = None
        self.last_change_t = self.last_emit_t = None

    def update(self, raw: tuple[float, ...], t_s: float) -> tuple[bool, bool]:
        if raw != self.last_raw:
            if self.last_change_t is not None and t_s > self.last_change_t:
                self._add_interval(t_s - self.last_change_t)
            self.last_raw = raw
            self.last_change_t = self.last_emit_t = t_s
            self.changes += 1
            return True, False
        wait = HOLD_MAX_S if self.interval_s is None else min(HOLD_FACTOR * self.interval_s, HOLD_MAX_S)
        if self.last_emit_t is not None and t_s - self.last_emit_t >= wait:
            self.last_emit_t = t_s
            self.held += 1
            return True, True
        return False, False

    def _add_interval(self, interval_s: float) -> None:
        window, ordered = self._intervals, self._sorted
        if len(window) == WINDOW:
            del ordered[bisect.bisect_left(ordered, window.popleft())]
        window.append(interval_s)
        bisect.insort(ordered, interval_s)
        if len(ordered) >= 3:
            self.interval_s = ordered[int(PERCENTILE * (len(ordered) - 1))]


__all__ = ["HOLD_FACTOR", "HOLD_MAX_S", "HeldTracker"]
