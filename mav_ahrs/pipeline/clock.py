"""The sample-time output clock: which outputs fall due at an IMU sample's time.

Outputs are clocked by the samples' own timestamps, never by the wall clock, so a replayed log gives
the outputs the live service gave. One schedule per output (a MAVLink message id, or a replay's
recording): an output is due at the first accepted IMU sample at or after its due time (with a
microsecond of slack for the float rounding of due times against integer-microsecond stamps); the
next due time keeps the phase (``due + interval``), and restarts from the sample after a gap of an
interval or more, or when the clock went back by more than ten intervals (a reboot). An interval of
0 makes the output due at every sample; None disables it.
"""

from __future__ import annotations

from collections.abc import Hashable, MutableMapping
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)

SLACK_S = 1e-6
"""Due times accumulate float rounding against integer-microsecond stamps."""
RESTART_INTERVALS = 10.0
"""A sample this many intervals before the due time is a new clock (reboot): the schedule restarts."""


class SampleClock(Generic[K]):
    """Per-output schedules over sample time.

    ``intervals`` maps each output to its interval in seconds (None: off). It is read at every sample,
    so the owner may change it at any time (then call :meth:`restart` for that output).
    """

    def __init__(self, intervals: MutableMapping[K, float | None], outputs: tuple[K, ...]) -> None:
        self.intervals = intervals
        self.outputs = outputs
        self.next_due_s: dict[K, float] = {}

    def restart(self, output: K) -> None:
        """Forget the schedule's phase: the output is due at the next sample."""
        self.next_due_s.pop(output, None)

    def due(self, t_s: float) -> list[K]:
        """The outputs due at this (accepted) sample time, in ``outputs`` order; advances them."""
        due = []
        for key in self.outputs:
            interval = self.intervals.get(key)
            if interval is None:
                continue
            nd = self.next_due_s.get(key)
            if nd is None or t_s >= nd - SLACK_S or t_s < nd - RESTART_INTERVALS * interval:
                due.append(key)
                # Keep the phase; restart it after a gap or a reboot.
                base = nd if nd is not None and -SLACK_S <= t_s - nd < interval else t_s
                self.next_due_s[key] = base + interval
        return due
