"""The onboard compass calibration as a ground station drives it (pure: no I/O, no clock).

A :class:`MagCalSession` is fed raw magnetometer samples (gauss, body FRD, before any calibration
correction) with their sample time, and walks the states of MAVLink's MAG_CAL_STATUS as ArduPilot's
``CompassCalibrator`` does::

    WAITING_TO_START --(param4 delay elapsed)--> RUNNING_STEP_ONE --(300 samples)--> RUNNING_STEP_TWO
        --(sphere covered: fit_mag passes)--> SUCCESS
        --(fit fails on residuals / offsets / scaling / radius, timeout, or cancel)--> FAILED*

Coverage while running is counted in the 30 equal-area sectors of :func:`mag.sphere_sectors`, on
the directions about a provisional centre (a 4-parameter sphere fit: robust on a partial sphere,
where the 9-parameter ellipsoid is not). Once the provisional coverage reaches the acceptance's
``min_coverage`` the full :func:`mag.fit_mag` runs (every ``fit_every`` samples); its own report
decides, on the corrected directions. A fit that fails only for coverage keeps collecting; any other
failure ends the attempt, as ArduPilot does (and starts the next one with param2 "retry").

Times are sample times (seconds, the autopilot's clock): the delay counts from the first sample seen
after the start, the timeout from the first collected sample. The caller decides about silence (no
samples at all) and calls :meth:`MagCalSession.fail`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mav_ahrs.calibration.mag import (
    N_SECTORS,
    MagAcceptance,
    MagCalibration,
    MagFitReport,
    fit_mag,
    sphere_sectors,
)
from mav_ahrs.calibration.store import CalibrationRecord

FloatArray = NDArray[np.float64]

COMPLETION_MASK_BYTES = 10  # MAG_CAL_PROGRESS.completion_mask: 80 bits; we use bits 0..29 (our sectors)
STEP_ONE_PCT = 33.3  # ArduPilot: the first step is a third of the bar
STEP_TWO_PCT = 65.7


class MagCalStatus(enum.IntEnum):
    """MAVLink MAG_CAL_STATUS (ardupilotmega.xml); the value goes on the wire."""

    NOT_STARTED = 0
    WAITING_TO_START = 1
    RUNNING_STEP_ONE = 2
    RUNNING_STEP_TWO = 3
    SUCCESS = 4
    FAILED = 5
    FAILED_ORIENTATION = 6
    FAILED_RADIUS = 7
    FAILED_OFFSETS = 8
    FAILED_DIAG_SCALING = 9
    FAILED_RESIDUALS_HIGH = 10

    @property
    def running(self) -> bool:
        return self in (
            MagCalStatus.WAITING_TO_START,
            MagCalStatus.RUNNING_STEP_ONE,
            MagCalStatus.RUNNING_STEP_TWO,
        )

    @property
    def failed(self) -> bool:
        return self >= MagCalStatus.FAILED


@dataclass(frozen=True)
class MagCalOptions:
    """MAV_CMD_DO_START_MAG_CAL's parameters we honour, and our own limits."""

    retry: bool = False  # param2: start a new attempt after a failed fit
    autosave: bool = False  # param3: save on success without DO_ACCEPT_MAG_CAL (the caller saves)
    delay_s: float = 0.0  # param4: sample time to wait before collecting (first attempt only)
    timeout_s: float = 120.0  # sample time from the first collected sample to giving up
    max_samples: int = 6000  # 2 min at 50 Hz; a full buffer forces the final fit
    fit_every: int = 25  # new samples between fits once the sphere looks covered (0.5 s at 50 Hz)
    # ArduPilot's fit_acceptable(): the raw sphere's radius must be a plausible earth field.
    radius_min_gauss: float = 0.15
    radius_max_gauss: float = 0.95
    max_attempts: int = 255  # MAG_CAL_PROGRESS.attempt is a uint8
    # A sample is kept only if it has turned this far from the last one kept (ArduPilot thins too):
    # a unit held still gives one sample, not one per reading, so no direction is overweighted.
    min_step_rad: float = math.radians(2.0)  # ~5 sigma of a 2.5 mG compass noise at 0.5 G


@dataclass(frozen=True)
class MagCalProgress:
    status: MagCalStatus
    attempt: int
    completion_pct: int  # 0..100, never falls within an attempt; 100 only on success
    completion_mask: bytes  # 10 bytes, bit i (byte i // 8, bit i % 8) = sector i holds samples
    direction: tuple[float, float, float]  # latest sample about the provisional centre (unit)
    n_samples: int
    sectors_hit: int


@dataclass(frozen=True)
class MagCalResult:
    """The end of an attempt. ``report`` is fit_mag's (None if no fit ran), ``reasons`` why it failed.

    ArduPilot's MAG_CAL_REPORT convention: ``corrected = scale_factor * M (raw + ofs)``, so
    ``ofs = -h``, and M (diag, offdiag) with scale_factor = B / radius is our S split into the shape
    that keeps the raw radius and the "field radius correction factor"."""

    status: MagCalStatus
    attempt: int
    report: MagFitReport | None
    reasons: tuple[str, ...]
    radius_gauss: float  # mean |u - h| of the raw samples (ArduPilot's sphere radius); NaN if no fit
    scale_factor: float  # B / radius; 0 when unknown (no fit)

    @property
    def calibration(self) -> MagCalibration | None:
        return (
            self.report.calibration
            if self.report is not None and self.status is MagCalStatus.SUCCESS
            else None
        )

    @property
    def fitness_mgauss(self) -> float:
        f = self.report.fitness_gauss if self.report is not None else math.nan
        return 1e3 * f if math.isfinite(f) else 0.0

    def report_fields(self) -> dict[str, float]:
        """MAG_CAL_REPORT's numbers: ofs in mGauss (ArduPilot sign), diag/offdiag of M; all finite."""
        cal = self.report.calibration if self.report is not None else None
        if cal is None or not self.scale_factor > 0:
            ofs, m = np.zeros(3), np.eye(3)
        else:
            ofs, m = -1e3 * cal.offset_gauss, cal.matrix / self.scale_factor
        return {
            "fitness": self.fitness_mgauss,
            "ofs_x": float(ofs[0]),
            "ofs_y": float(ofs[1]),
            "ofs_z": float(ofs[2]),
            "diag_x": float(m[0, 0]),
            "diag_y": float(m[1, 1]),
            "diag_z": float(m[2, 2]),
            "offdiag_x": float(m[0, 1]),  # matrix 12 and 21
            "offdiag_y": float(m[0, 2]),  # 13 and 31
            "offdiag_z": float(m[1, 2]),  # 32 and 23
            "scale_factor": self.scale_factor,
        }

    def text(self, compass: int = 0) -> str:
        """One STATUSTEXT (<= 50 chars), in ArduPilot's "Mag(N) ..." style for failures."""
        if self.status is MagCalStatus.SUCCESS:
            return f"Mag({compass}) cal success: fitness {self.fitness_mgauss:.1f} mG"
        return f"Mag({compass}) {self.reasons[0] if self.reasons else 'cal failed'}"[:50]


def sphere_centre(u: FloatArray) -> tuple[FloatArray, float] | None:
    """(centre, radius) of the least-squares sphere |u - c|^2 = r^2 (linear in c and r^2 - |c|^2);
    None for degenerate data. The provisional centre for coverage, not the calibration."""
    if len(u) < 4:
        return None
    m = u.mean(axis=0)
    x = u - m
    A = np.column_stack([2.0 * x, np.ones(len(x))])
    p, _, rank, _ = np.linalg.lstsq(A, np.sum(x * x, axis=1), rcond=None)
    if rank < 4:
        return None
    c = p[:3]
    r2 = float(p[3] + c @ c)
    if not r2 > 0:
        return None
    return m + c, math.sqrt(r2)


class MagCalSession:
    """One calibration, START to SUCCESS/FAILED (with retries). Feed :meth:`add_sample`."""

    def __init__(
        self,
        field_strength_gauss: float | None,
        options: MagCalOptions | None = None,
        acceptance: MagAcceptance | None = None,
    ) -> None:
        self.field_strength_gauss = field_strength_gauss
        self.options = options or MagCalOptions()
        self.acceptance = acceptance or MagAcceptance()
        self.attempt = 1
        self.result: MagCalResult | None = None
        self._buf = np.zeros((self.options.max_samples, 3))
        self._t_seen: float | None = None
        self._reset()

    def _reset(self) -> None:
        self.status = MagCalStatus.WAITING_TO_START
        self._n = 0
        self._t_collect: float | None = None
        self._since_fit = 0
        self._pct = 0
        self._last: FloatArray | None = None
        self.thinned = 0  # samples not kept: too close to the last one kept

    @property
    def n_samples(self) -> int:
        return self._n

    @property
    def samples(self) -> FloatArray:
        return self._buf[: self._n]

    @property
    def needed_sectors(self) -> int:
        return math.ceil(self.acceptance.min_coverage * N_SECTORS)

    # ------------------------------------------------------------------ input
    def add_sample(self, t_s: float, field_gauss: tuple[float, float, float] | FloatArray) -> bool:
        """One raw sample. True if this sample ended the session (SUCCESS or FAILED)."""
        if not self.status.running:
            return False
        u = np.asarray(field_gauss, dtype=float)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or not math.isfinite(t_s):
            return False
        if self._t_seen is None:
            self._t_seen = t_s
        if self.status is MagCalStatus.WAITING_TO_START:
            if self.attempt == 1 and t_s - self._t_seen < self.options.delay_s:
                return False
            self.status = MagCalStatus.RUNNING_STEP_ONE
            self._t_collect = t_s
        last = self._last
        if last is not None and float(np.linalg.norm(u - last)) < self.options.min_step_rad * float(
            np.linalg.norm(u)
        ):
            self.thinned += 1
            return self._check_timeout(t_s)
        self._buf[self._n] = u
        self._n += 1
        self._last = u
        if self.status is MagCalStatus.RUNNING_STEP_ONE and self._n >= self.acceptance.min_samples:
            self.status = MagCalStatus.RUNNING_STEP_TWO
        full = self._n >= self.options.max_samples
        assert self._t_collect is not None
        timed_out = t_s - self._t_collect > self.options.timeout_s
        if full or timed_out:
            self._finish(self._fit(), final=True, why="timed out" if timed_out else "sample buffer full")
            return not self.status.running
        if self.status is MagCalStatus.RUNNING_STEP_TWO:
            self._since_fit += 1
            if self._since_fit >= self.options.fit_every:
                self._since_fit = 0
                if self._provisional()[1] >= self.needed_sectors:
                    self._finish(self._fit(), final=False)
                    return not self.status.running
        return False

    def _check_timeout(self, t_s: float) -> bool:
        """A thinned sample still advances the clock: a unit left still times out."""
        assert self._t_collect is not None
        if t_s - self._t_collect > self.options.timeout_s:
            self._finish(self._fit(), final=True, why="timed out")
            return not self.status.running
        return False

    def cancel(self) -> None:
        """DO_CANCEL_MAG_CAL: back to NOT_STARTED, nothing kept."""
        self.status = MagCalStatus.NOT_STARTED
        self.result = None

    def fail(self, reason: str) -> None:
        """End a running session from outside (no compass data, vehicle armed). No retry."""
        if self.status.running:
            self._end(MagCalResult(MagCalStatus.FAILED, self.attempt, None, (reason,), math.nan, 0.0))

    # ------------------------------------------------------------------ progress
    def _provisional(self) -> tuple[bytes, int, tuple[float, float, float]]:
        """(completion mask, sectors holding >= min_samples_per_sector, direction of the latest sample)."""
        u = self.samples
        sphere = sphere_centre(u)
        o = self.options
        # A noise cloud fits a tiny sphere whose "directions" hit every sector: refuse radii far below
        # any compass field (but not just outside ArduPilot's limits: that is for the fit to report).
        if sphere is None or not o.radius_min_gauss / 4 <= sphere[1] <= 4 * o.radius_max_gauss:
            return bytes(COMPLETION_MASK_BYTES), 0, (0.0, 0.0, 0.0)
        c = sphere[0]
        d = u - c
        ok = np.linalg.norm(d, axis=1) > 0
        counts = np.bincount(sphere_sectors(d[ok]), minlength=N_SECTORS)
        hit = counts >= self.acceptance.min_samples_per_sector
        mask = bytearray(COMPLETION_MASK_BYTES)
        for i in np.flatnonzero(hit):
            mask[i // 8] |= 1 << (i % 8)
        last = self._last - c if self._last is not None else np.zeros(3)
        nrm = float(np.linalg.norm(last))
        direction = tuple(float(x) / nrm for x in last) if nrm > 0 else (0.0, 0.0, 0.0)
        return bytes(mask), int(hit.sum()), direction  # type: ignore[return-value]

    def progress(self) -> MagCalProgress:
        mask, hit, direction = (
            self._provisional() if self._n else (bytes(COMPLETION_MASK_BYTES), 0, (0.0, 0.0, 0.0))
        )
        s = self.status
        if s is MagCalStatus.RUNNING_STEP_ONE:
            pct = STEP_ONE_PCT * self._n / self.acceptance.min_samples
        elif s is MagCalStatus.RUNNING_STEP_TWO:
            pct = STEP_ONE_PCT + STEP_TWO_PCT * min(1.0, hit / self.needed_sectors)
        elif s is MagCalStatus.SUCCESS:
            pct = 100.0
        else:
            pct = 0.0
        if s.running:
            self._pct = max(self._pct, min(int(pct), 99))  # the provisional centre moves: never go back
            pct_out = self._pct
        else:
            pct_out = int(pct)
        return MagCalProgress(s, self.attempt, pct_out, mask, direction, self._n, hit)

    # ------------------------------------------------------------------ the fit and its verdict
    def _fit(self) -> MagFitReport | None:
        if self._n < 9:
            return None
        return fit_mag(self.samples, self.field_strength_gauss, self.acceptance)

    def _verdict(self, rep: MagFitReport) -> tuple[MagCalStatus, list[str], float, float]:
        """(status, reasons, radius, scale factor); ArduPilot's order: radius, offsets, scaling, fitness."""
        acc, o = self.acceptance, self.options
        cal = rep.calibration
        if cal is None:
            return MagCalStatus.FAILED, list(rep.reasons), math.nan, 0.0
        radius = float(np.mean(np.linalg.norm(self.samples - cal.offset_gauss, axis=1)))
        scale = rep.field_strength_gauss / radius
        failures: list[tuple[MagCalStatus, str]] = []
        if (
            not o.radius_min_gauss <= radius <= o.radius_max_gauss
            or not acc.min_scale <= scale <= acc.max_scale
        ):
            expected = f" expected {1e3 * self.field_strength_gauss:.0f}" if self.field_strength_gauss else ""
            failures.append((MagCalStatus.FAILED_RADIUS, f"bad radius {1e3 * radius:.0f}{expected}"))
        if float(np.linalg.norm(cal.offset_gauss)) > acc.max_offset_gauss:
            failures.append(
                (MagCalStatus.FAILED_OFFSETS, f"bad offsets {1e3 * np.linalg.norm(cal.offset_gauss):.0f} mG")
            )
        ev = np.linalg.eigvalsh(cal.matrix)
        if ev.min() < acc.min_scale or ev.max() > acc.max_scale:
            failures.append((MagCalStatus.FAILED_DIAG_SCALING, f"bad scaling {ev.min():.2f}..{ev.max():.2f}"))
        if rep.fitness_gauss > acc.max_fitness_gauss:
            fit, tol = 1e3 * rep.fitness_gauss, 1e3 * acc.max_fitness_gauss
            failures.append(
                (MagCalStatus.FAILED_RESIDUALS_HIGH, f"bad fit: fitness {fit:.1f} tolerance {tol:.0f}")
            )
        if rep.coverage < acc.min_coverage:
            failures.append((MagCalStatus.FAILED, f"poor coverage {rep.sectors_hit}/{N_SECTORS} sectors"))
        if rep.n_samples < acc.min_samples:
            failures.append((MagCalStatus.FAILED, f"too few samples {rep.n_samples}"))
        if not failures and not rep.passed:  # a rule of fit_mag's we do not mirror above
            failures.append((MagCalStatus.FAILED, rep.reasons[0] if rep.reasons else "fit failed"))
        if not failures:
            return MagCalStatus.SUCCESS, [], radius, scale
        return failures[0][0], [t for _, t in failures] + list(rep.reasons), radius, scale

    def _finish(self, rep: MagFitReport | None, final: bool, why: str = "") -> None:
        if rep is None:
            status, reasons, radius, scale = MagCalStatus.FAILED, ["too few samples"], math.nan, 0.0
        else:
            status, reasons, radius, scale = self._verdict(rep)
        if status is MagCalStatus.SUCCESS:
            self._end(MagCalResult(status, self.attempt, rep, (), radius, scale))
            return
        # Both views: a fit to a noise cloud "covers" the sphere in its own corrected directions.
        covered = (
            rep is not None
            and rep.calibration is not None
            and rep.coverage >= self.acceptance.min_coverage
            and self._provisional()[1] >= self.needed_sectors
        )
        if not final and not covered:
            return  # not covered after correction: a fit on part of a sphere proves nothing, keep collecting
        if final and why:
            reasons = [f"cal failed: {why}", *reasons]
            if not covered:  # the other verdicts of a fit on part of a sphere are artefacts
                status = MagCalStatus.FAILED
        result = MagCalResult(status, self.attempt, rep, tuple(reasons), radius, scale)
        retry = self.options.retry and not (final and why == "timed out")
        if retry and self.attempt < self.options.max_attempts:
            self.result = result  # the failed attempt stays visible until the next one ends
            self.attempt += 1
            self._reset()
            return
        self._end(result)

    def _end(self, result: MagCalResult) -> None:
        self.result = result
        self.status = result.status


def mag_record(
    existing: CalibrationRecord | None, result: MagCalResult, sensor_id: str, date: str
) -> CalibrationRecord:
    """The calibration record with this fit as its mag section (other sections of ``existing`` kept)."""
    import dataclasses

    cal = result.calibration
    if cal is None or result.report is None:
        raise ValueError("no successful fit to store")
    metrics = {
        **result.report.metrics(),
        "radius_gauss": result.radius_gauss,
        "scale_factor": result.scale_factor,
        "attempt": float(result.attempt),
    }
    source = "MAVLink MAV_CMD_DO_START_MAG_CAL"
    if existing is None:
        return CalibrationRecord(
            sensor_id=sensor_id, date=date, mag=cal, metrics={"mag": metrics}, source={"mag": source}
        )
    return dataclasses.replace(
        existing,
        date=date,
        mag=cal,
        metrics={**existing.metrics, "mag": metrics},
        source={**existing.source, "mag": source},
    )


def field_strength_for(
    mag_field_gauss: float | None,
    latitude_deg: float | None,
    longitude_deg: float | None,
    altitude_m: float | None,
    decimal_year: float,
) -> float | None:
    """The expected field strength B (gauss): the configured one, else the WMM at the site, else None
    (the fit then keeps det S = 1 and the report's scale factor is 1 by construction)."""
    if mag_field_gauss is not None:
        return float(mag_field_gauss)
    if latitude_deg is None or longitude_deg is None:
        return None
    from mav_ahrs.core.wmm import geomagnetic_field

    return (
        float(geomagnetic_field(latitude_deg, longitude_deg, altitude_m or 0.0, decimal_year).total_nt) * 1e-5
    )
