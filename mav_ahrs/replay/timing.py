"""Input-stream timing over a whole log in bounded memory: rates, interval percentiles, gaps.

A day-long 200 Hz log has 17 million IMU stamps; keeping them (8 bytes each) would make the
replay's memory grow with the log. Stamps are buffered in blocks and folded with numpy into:

* a table of intervals rounded to 1 µs -> count (autopilot clocks tick in µs or ms, so it stays
  small; exact percentiles at 1 µs resolution; past ``MAX_DISTINCT`` entries it coarsens to 10 µs,
  100 µs ...);
* per second of log: samples and the longest interval (the report's rate and gap plot);
* the count and total time of intervals beyond the stream's gap threshold, and the longest.

Intervals of zero or less (duplicates, reboots) are not intervals: they are left out, as the
median of ``np.diff`` over the kept stamps would be without them.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

BLOCK = 1 << 16
MAX_DISTINCT = 20_000
MAX_SECONDS = 30 * 86_400  # per-second bins beyond a month of log time are not kept


@dataclass
class StreamTiming:
    gap_threshold_s: float
    t0_s: float | None = None
    """Per-second bins count from here: set it to the first IMU sample's time when that is known."""
    count: int = 0
    gaps: int = 0
    gap_time_s: float = 0.0
    max_dt_s: float = math.nan
    _quantum_us: int = 1
    _dt_counts: dict[int, int] = field(default_factory=dict)
    _per_second: array[int] = field(default_factory=lambda: array("q"))
    _max_dt_per_second: array[float] = field(default_factory=lambda: array("d"))
    _block: array[float] = field(default_factory=lambda: array("d"))
    _last_s: float | None = None

    def add(self, t_s: float) -> None:
        self._block.append(t_s)
        if len(self._block) >= BLOCK:
            self._fold()

    def finish(self) -> StreamTiming:
        self._fold()
        return self

    # ---------------------------------------------------------------- results
    def percentile_dt_s(self, q: float) -> float:
        if not self._dt_counts:
            return math.nan
        keys = np.fromiter(self._dt_counts.keys(), dtype=np.int64)
        counts = np.fromiter(self._dt_counts.values(), dtype=np.int64)
        order = np.argsort(keys)
        keys, cum = keys[order], np.cumsum(counts[order])
        # numpy's default (linear) percentile, on the sorted intervals.
        pos = q / 100.0 * (cum[-1] - 1)
        lo = int(np.searchsorted(cum, math.floor(pos) + 1))
        hi = int(np.searchsorted(cum, math.ceil(pos) + 1))
        frac = pos - math.floor(pos)
        value = keys[lo] * (1.0 - frac) + keys[hi] * frac
        return float(value) * self._quantum_us * 1e-6

    @property
    def intervals(self) -> int:
        return sum(self._dt_counts.values())

    def per_second(self) -> tuple[np.ndarray, np.ndarray]:
        """Samples per second and the longest interval ending in each second (NaN: none)."""
        n = np.frombuffer(self._per_second, dtype=np.int64).copy() if self._per_second else np.zeros(0)
        m = np.frombuffer(self._max_dt_per_second, dtype=float).copy() if self._max_dt_per_second else n * 0.0
        return n, m

    # ---------------------------------------------------------------- folding
    def _fold(self) -> None:
        if not self._block:
            return
        t = np.frombuffer(self._block, dtype=float).copy()
        self._block = array("d")
        prev = self._last_s
        self._last_s = float(t[-1])
        self.count += t.size
        dt = np.diff(t, prepend=prev) if prev is not None else np.diff(t)
        ends = t if prev is not None else t[1:]  # the stamp each interval ends at
        good = dt > 0.0
        dt, ends = dt[good], ends[good]
        if dt.size:
            self._count_intervals(dt)
            big = dt[dt > self.gap_threshold_s]
            self.gaps += int(big.size)
            self.gap_time_s += float(big.sum())
            top = float(dt.max())
            self.max_dt_s = top if math.isnan(self.max_dt_s) else max(self.max_dt_s, top)
        if self.t0_s is None:  # bins count from the first IMU sample; else from this stream's first
            self.t0_s = float(t[0])
        self._bin_seconds(t, dt, ends)

    def _count_intervals(self, dt: np.ndarray) -> None:
        keys, counts = np.unique(np.rint(dt * 1e6 / self._quantum_us).astype(np.int64), return_counts=True)
        table = self._dt_counts
        for k, c in zip(keys.tolist(), counts.tolist(), strict=True):
            table[k] = table.get(k, 0) + c
        while len(table) > MAX_DISTINCT:  # a free-running clock: coarsen tenfold
            self._quantum_us *= 10
            merged: dict[int, int] = {}
            for k, c in table.items():
                merged[round(k / 10)] = merged.get(round(k / 10), 0) + c
            self._dt_counts = table = merged

    def _bin_seconds(self, t: np.ndarray, dt: np.ndarray, ends: np.ndarray) -> None:
        assert self.t0_s is not None
        idx = np.floor(t - self.t0_s)
        idx = idx[(idx >= 0) & (idx < MAX_SECONDS)].astype(np.int64)
        e = np.floor(ends - self.t0_s)
        keep = (e >= 0) & (e < MAX_SECONDS)
        e_idx = e[keep].astype(np.int64)
        need = max(int(idx.max()) + 1 if idx.size else 0, int(e_idx.max()) + 1 if e_idx.size else 0)
        short = need - len(self._per_second)
        if short > 0:  # before any numpy view of the arrays exists: a viewed array cannot grow
            self._per_second.extend([0] * short)
            self._max_dt_per_second.extend([math.nan] * short)
        if idx.size:
            np.add.at(np.frombuffer(self._per_second, dtype=np.int64), idx, 1)
        if e_idx.size:
            np.fmax.at(np.frombuffer(self._max_dt_per_second, dtype=float), e_idx, dt[keep])
