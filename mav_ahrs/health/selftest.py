"""Power-on self-test: the first seconds of input judged once, each failed item a named fault event.

The paper's power-on is self-test, then alignment, then normal or factory. The self-test runs beside
the alignment (it never delays or blocks mode entry, which stays with mav_ahrs/service/mode_machine.py):

* ``imu``, ``mag``, ``baro``: the stream is present at its expected rate (distinct samples per second
  of *sample* time, so a feeder at 10x real time is judged as at 1x) and at most
  ``max_out_of_range`` of its samples are outside the built-in test's limits (mav_ahrs/health/bit.py).
* ``calibration``: the calibration file was loaded (skipped when none is configured: that case is
  reported as "uncalibrated" by the service, not as a self-test failure).
* ``faultlog``: the fault log is open and has had no write error (skipped when disabled).

Timing, on the wall clock: the window opens at the first input sample, or ``window_s`` after
``start()`` if none comes, and the verdict is taken ``window_s`` later. Pure apart from the
injected clock: the service feeds samples and polls, and routes the results (fault log, STATUSTEXT,
MQTT).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mav_ahrs.config import SelftestConfig
from mav_ahrs.health.bit import BitLimits, Severity
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample

ITEMS = ("imu", "mag", "baro", "calibration", "faultlog")
SEVERITY: dict[str, Severity] = {
    "imu": Severity.CRITICAL,  # no IMU, no attitude
    "mag": Severity.WARNING,
    "baro": Severity.WARNING,
    "calibration": Severity.WARNING,
    "faultlog": Severity.WARNING,
}
# What an external check reports: (ok, reason); ok None = skipped (not configured).
Check = tuple[bool | None, str]


@dataclass(frozen=True)
class ItemResult:
    name: str
    ok: bool | None  # None: skipped
    reason: str
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def fault_name(self) -> str:
        return f"selftest_{self.name}"


class _Stream:
    __slots__ = ("bad", "n", "t_max", "t_min")

    def __init__(self) -> None:
        self.n = 0
        self.bad = 0
        self.t_min = math.inf
        self.t_max = -math.inf

    def add(self, t: float, bad: bool) -> None:
        self.n += 1
        self.bad += bad
        if t < self.t_min:
            self.t_min = t
        if t > self.t_max:
            self.t_max = t

    def rate_hz(self) -> float:
        span = self.t_max - self.t_min
        return (self.n - 1) / span if self.n >= 2 and span > 0 else 0.0


class SelfTest:
    """Collects samples while ``collecting`` (from :meth:`start`); :meth:`poll` returns the results once,
    at the deadline."""

    def __init__(
        self, cfg: SelftestConfig, limits: BitLimits, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.cfg = cfg
        self.lim = limits
        self.clock = clock
        self.collecting = False  # from start(): a Service used in-process (tests, tools) pays nothing
        self.state = "pending" if cfg.enabled else "disabled"  # -> "pass" | "fail"
        self.results: list[ItemResult] = []
        self._started: float | None = None
        self._first_sample: float | None = None
        self._imu, self._mag, self._baro = _Stream(), _Stream(), _Stream()
        self._gyro_max2 = limits.gyro_max_rad_s**2
        self._accel_min2, self._accel_max2 = limits.accel_min_m_s2**2, limits.accel_max_m_s2**2
        self._mag_min2, self._mag_max2 = limits.mag_min_gauss**2, limits.mag_max_gauss**2

    def start(self, now: float | None = None) -> None:
        if self._started is None and self.cfg.enabled:
            self._started = self.clock() if now is None else now
            self.collecting = True

    @property
    def deadline(self) -> float | None:
        if self._started is None or not self.cfg.enabled:
            return None
        w = self.cfg.window_s
        opened = self._started + w
        if self._first_sample is not None:
            opened = min(opened, self._first_sample)
        return opened + w

    # ------------------------------------------------------------------ samples (only while collecting)
    def _first(self) -> None:
        if self._first_sample is None:
            self._first_sample = self.clock()

    def imu(self, s: ImuSample) -> None:
        self._first()
        gx, gy, gz = s.gyro_rad_s
        ax, ay, az = s.accel_m_s2
        a2 = ax * ax + ay * ay + az * az
        tc = s.temperature_c
        ok = gx * gx + gy * gy + gz * gz <= self._gyro_max2 and self._accel_min2 <= a2 <= self._accel_max2
        ok = ok and (tc is None or self.lim.temperature_min_c <= tc <= self.lim.temperature_max_c)
        self._imu.add(s.t_s, not ok)

    def mag(self, s: MagSample) -> None:
        self._first()
        mx, my, mz = s.field_gauss
        self._mag.add(s.t_s, not self._mag_min2 <= mx * mx + my * my + mz * mz <= self._mag_max2)

    def baro(self, s: BaroSample) -> None:
        self._first()
        lim = self.lim
        tc = s.temperature_c
        ok = lim.pressure_min_pa <= s.pressure_pa <= lim.pressure_max_pa
        ok = ok and (tc is None or lim.temperature_min_c <= tc <= lim.temperature_max_c)
        self._baro.add(s.t_s, not ok)

    # ------------------------------------------------------------------ verdict
    def poll(self, calibration: Check, faultlog: Check, now: float | None = None) -> list[ItemResult] | None:
        """The results when the window has closed (once); None before, and after."""
        deadline = self.deadline
        if deadline is None or not self.collecting:
            return None
        if (self.clock() if now is None else now) < deadline:
            return None
        self.collecting = False
        cfg = self.cfg
        results = [
            self._stream("imu", self._imu, cfg.imu_rate_hz),
            self._stream("mag", self._mag, cfg.mag_rate_hz),
            self._stream("baro", self._baro, cfg.baro_rate_hz),
            ItemResult("calibration", calibration[0], calibration[1]),
            ItemResult("faultlog", faultlog[0], faultlog[1]),
        ]
        self.results = results
        self.state = "fail" if any(r.ok is False for r in results) else "pass"
        return results

    def _stream(self, name: str, st: _Stream, expected_hz: float) -> ItemResult:
        cfg = self.cfg
        rate = st.rate_hz()
        need = (1.0 - cfg.rate_tolerance) * expected_hz
        detail = {"samples": st.n, "rate_hz": round(rate, 2), "min_rate_hz": need, "out_of_range": st.bad}
        if st.n == 0:
            return ItemResult(name, False, "absent", detail)
        if rate < need:
            return ItemResult(name, False, f"rate {rate:.1f} Hz < {need:g} Hz", detail)
        if st.bad > cfg.max_out_of_range * st.n:
            return ItemResult(name, False, f"{st.bad}/{st.n} out of range", detail)
        return ItemResult(name, True, f"{rate:.0f} Hz", detail)

    def summary(self) -> dict[str, Any]:
        """For the MQTT health payload."""
        return {
            "state": self.state,
            "failed": [r.name for r in self.results if r.ok is False],
            "items": {r.name: {"ok": r.ok, "reason": r.reason} for r in self.results},
        }

    def active_faults(self) -> list[dict[str, Any]]:
        """Failed items in the BIT's active-fault shape (MQTT health ``faults``): they last until restart."""
        return [
            {
                "name": r.fault_name,
                "severity": int(SEVERITY[r.name]),
                "scope": r.name if r.name in ("imu", "mag", "baro") else "ahrs",
                "since_t_s": None,
                "count": 1,
            }
            for r in self.results
            if r.ok is False
        ]
