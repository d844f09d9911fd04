"""Magnetometer hard- and soft-iron calibration: a full ellipsoid fit with a coverage and fitness report.

Sensor model (what the calibration inverts)::

    u = S_si m + h + n          u raw reading, m the body-frame field, S_si soft iron, h hard iron

Correction (what the calibration applies)::

    m = S (u - h),   S = S_si^-1 (symmetric, positive definite)

Fit, step 1 (the classic algebraic least-squares ellipsoid fit, e.g. Vasconcelos et al., "Geometric approach
to strapdown magnetometer calibration in sensor frame", IEEE Trans. Aerosp. Electron. Syst. 47(2),
2011, eq. for the general quadric; and Li & Griffiths 2004 for the quadric form): the samples satisfy

    u^T A u + 2 v^T u = 1

with A symmetric (6 unknowns) and v (3 unknowns), solved by linear least squares on data centred
and scaled for conditioning. Then

    h = -A^-1 v,   k = 1 + h^T A h,   (u - h)^T (A / k) (u - h) = 1,   S = B sqrtm(A / k)

Step 2 refines h and S by Gauss-Newton on the geometric residual |S (u - h)| - B (the algebraic
fit is slightly biased by noise; ArduPilot likewise refines with Levenberg-Marquardt).

An ellipsoid fixes S^T S only, so S is unique only up to a rotation and a scale. We take the
symmetric square root (the rotation-free choice: a symmetric soft iron is recovered exactly) and
normalise the scale so that |S (u - h)| = B, the expected field strength (the WMM strength at the
site, a site parameter). Without B, the scale keeps det S = 1 (the volume of the cloud).

Acceptance, as ArduPilot's compass calibrator (``AP_Compass/CompassCalibrator``) decides it:
at least 300 samples (its COMPASS_CAL_NUM_SAMPLES), an RMS residual ("fitness") below a tolerance
(its COMPASS_CAL_FIT parameter, default 16 mGauss), an offset below a maximum (COMPASS_OFFS_MAX,
default 1800 mGauss), scale factors inside [1/1.5, 1.5] (COMPASS_MAX_SCALE_FACTOR 1.5) and enough of
the sphere covered. Our coverage is the fraction of 30 equal-area sectors of the unit sphere hit by
the corrected field directions (5 bands of equal height, hence equal area by Archimedes' hat-box
theorem, times 6 longitude sectors); ArduPilot uses an 80-triangle geodesic grid for its progress.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

N_BANDS = 5
N_SECTORS_PER_BAND = 6
N_SECTORS = N_BANDS * N_SECTORS_PER_BAND


@dataclass(frozen=True)
class MagCalibration:
    """m = S (u - h): ``offset_gauss`` is h (3,), ``matrix`` is S (3, 3), symmetric."""

    offset_gauss: FloatArray
    matrix: FloatArray

    def apply(self, raw_gauss: FloatArray) -> FloatArray:
        """Corrected field(s) m = S (u - h) for one (3,) or many (N, 3) raw readings u."""
        u = np.asarray(raw_gauss, dtype=float)
        out: FloatArray = (u - self.offset_gauss) @ self.matrix.T
        return out

    @property
    def soft_iron(self) -> FloatArray:
        """The sensor's soft-iron matrix S_si = S^-1 (the model u = S_si m + h)."""
        out: FloatArray = np.asarray(np.linalg.inv(self.matrix), dtype=np.float64)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "offset_gauss": [float(x) for x in self.offset_gauss],
            "matrix": [[float(x) for x in row] for row in self.matrix],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MagCalibration:
        off = np.array(d["offset_gauss"], dtype=float)
        mat = np.array(d["matrix"], dtype=float)
        if (
            off.shape != (3,)
            or mat.shape != (3, 3)
            or not (np.all(np.isfinite(off)) and np.all(np.isfinite(mat)))
        ):
            raise ValueError("mag calibration: offset_gauss must be 3 finite numbers, matrix 3x3 finite")
        return cls(off, mat)


@dataclass(frozen=True)
class MagAcceptance:
    """Pass/fail limits (defaults after ArduPilot's compass calibrator, see the module docstring)."""

    min_samples: int = 300
    max_fitness_gauss: float = 0.016  # RMS of |S (u - h)| - B
    max_offset_gauss: float = 1.8
    min_scale: float = 1.0 / 1.5  # eigenvalues of S
    max_scale: float = 1.5
    min_coverage: float = 0.8  # fraction of the 30 sectors
    min_samples_per_sector: int = 2


@dataclass(frozen=True)
class MagFitReport:
    calibration: MagCalibration | None
    n_samples: int
    field_strength_gauss: float
    fitness_gauss: float  # RMS residual
    max_residual_gauss: float
    coverage: float  # fraction of sectors hit
    sectors_hit: int
    passed: bool
    reasons: tuple[str, ...] = field(default_factory=tuple)

    def metrics(self) -> dict[str, float]:
        return {
            "n_samples": float(self.n_samples),
            "field_strength_gauss": self.field_strength_gauss,
            "fitness_gauss": self.fitness_gauss,
            "max_residual_gauss": self.max_residual_gauss,
            "coverage": self.coverage,
        }

    def text(self) -> str:
        lines = [
            f"magnetometer ellipsoid fit: {self.n_samples} samples, field {self.field_strength_gauss:.4f} G"
        ]
        if self.calibration is not None:
            h = self.calibration.offset_gauss
            lines.append(f"  hard iron h (G)      {h[0]:+.4f} {h[1]:+.4f} {h[2]:+.4f}")
            for i, row in enumerate(self.calibration.matrix):
                lines.append(
                    f"  {'S (m = S(u-h))' if i == 0 else '':<20} {row[0]:+.4f} {row[1]:+.4f} {row[2]:+.4f}"
                )
        lines.append(
            f"  fitness (RMS)        {1e3 * self.fitness_gauss:.2f} mG "
            f"(max {1e3 * self.max_residual_gauss:.2f})"
        )
        lines.append(
            f"  coverage             {self.sectors_hit}/{N_SECTORS} sectors ({100 * self.coverage:.0f} %)"
        )
        lines.append(f"  result               {'PASS' if self.passed else 'FAIL'}")
        lines.extend(f"    - {r}" for r in self.reasons)
        return "\n".join(lines)


def _sectors_needed(acc: MagAcceptance) -> int:
    """Sectors to hit for min_coverage, as an integer (the same number the reason prints)."""
    return math.ceil(acc.min_coverage * N_SECTORS - 1e-9)


def sphere_sectors(directions: FloatArray) -> NDArray[np.int64]:
    """Equal-area sector index (0 .. 29) of each direction (N, 3): 5 bands of equal z height x 6."""
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    band = np.clip(((d[:, 2] + 1.0) / 2.0 * N_BANDS).astype(np.int64), 0, N_BANDS - 1)
    lon = np.arctan2(d[:, 1], d[:, 0]) + math.pi
    sec = np.clip((lon / (2 * math.pi) * N_SECTORS_PER_BAND).astype(np.int64), 0, N_SECTORS_PER_BAND - 1)
    out: NDArray[np.int64] = band * N_SECTORS_PER_BAND + sec
    return out


def coverage(directions: FloatArray, min_per_sector: int = 1) -> tuple[float, int]:
    """(fraction, count) of the 30 equal-area sectors holding at least ``min_per_sector`` directions."""
    if len(directions) == 0:
        return 0.0, 0
    counts = np.bincount(sphere_sectors(directions), minlength=N_SECTORS)
    hit = int(np.sum(counts >= min_per_sector))
    return hit / N_SECTORS, hit


def _algebraic_fit(u: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """(h, Q) with (u - h)^T Q (u - h) = 1 from the linear least-squares quadric fit; None if the
    quadric is not an ellipsoid (degenerate data)."""
    c = u.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((u - c) ** 2, axis=1))))
    if not s > 0:
        return None
    x = (u - c) / s
    X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
    D = np.column_stack([X * X, Y * Y, Z * Z, 2 * X * Y, 2 * X * Z, 2 * Y * Z, 2 * X, 2 * Y, 2 * Z])
    p, *_ = np.linalg.lstsq(D, np.ones(len(x)), rcond=None)
    A = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
    v = p[6:9]
    try:
        hx = -np.linalg.solve(A, v)
    except np.linalg.LinAlgError:
        return None
    k = 1.0 + float(hx @ A @ hx)
    if not k > 0:
        return None
    Qx = A / k
    if not np.all(np.linalg.eigvalsh(Qx) > 0):
        return None
    return c + s * hx, Qx / s**2


def _sym_sqrt(Q: FloatArray) -> FloatArray:
    w, V = np.linalg.eigh(Q)
    out: FloatArray = (V * np.sqrt(w)) @ V.T
    return out


def _refine(
    u: FloatArray, h: FloatArray, S: FloatArray, B: float, iters: int = 6
) -> tuple[FloatArray, FloatArray]:
    """Gauss-Newton on the geometric residual r_i = |S (u_i - h)| - B over h (3) and symmetric S (6),
    started from the algebraic fit (which is biased by noise; this is the refinement ArduPilot does
    with Levenberg-Marquardt). A step is kept only if it lowers the RMS and S stays positive definite."""

    def rms(hh: FloatArray, SS: FloatArray) -> float:
        return float(np.sqrt(np.mean((np.linalg.norm((u - hh) @ SS.T, axis=1) - B) ** 2)))

    best = rms(h, S)
    for _ in range(iters):
        d = u - h
        w = d @ S.T
        nrm = np.linalg.norm(w, axis=1)
        n = w / nrm[:, None]
        J = np.column_stack(
            [
                -(n @ S),
                n[:, 0] * d[:, 0],
                n[:, 1] * d[:, 1],
                n[:, 2] * d[:, 2],
                n[:, 0] * d[:, 1] + n[:, 1] * d[:, 0],
                n[:, 0] * d[:, 2] + n[:, 2] * d[:, 0],
                n[:, 1] * d[:, 2] + n[:, 2] * d[:, 1],
            ]
        )
        step, *_ = np.linalg.lstsq(J, -(nrm - B), rcond=None)
        h_new = h + step[:3]
        a, b, c, xy, xz, yz = step[3:]
        S_new = S + np.array([[a, xy, xz], [xy, b, yz], [xz, yz, c]])
        if not np.all(np.linalg.eigvalsh(S_new) > 0):
            break
        r_new = rms(h_new, S_new)
        if not r_new < best:
            break
        h, S, best = h_new, S_new, r_new
        if float(np.max(np.abs(step))) < 1e-10:
            break
    return h, S


def fit_mag(
    raw_gauss: FloatArray,
    field_strength_gauss: float | None = None,
    acceptance: MagAcceptance | None = None,
    *,
    refine: bool = True,
) -> MagFitReport:
    """Fit m = S (u - h) to raw readings ``raw_gauss`` (N, 3) taken while turning through all
    orientations in a uniform field of strength ``field_strength_gauss`` (None: det S = 1). With
    ``refine`` the algebraic fit is polished by Gauss-Newton on the geometric residual.
    Returns the fit with its report; it never raises on bad data, it fails with reasons."""
    acc = acceptance or MagAcceptance()
    u = np.asarray(raw_gauss, dtype=float)
    u = u[np.all(np.isfinite(u), axis=1)] if u.ndim == 2 and u.shape[1] == 3 else np.zeros((0, 3))
    n = len(u)
    reasons: list[str] = []
    if n < acc.min_samples:
        reasons.append(f"too few samples: {n} < {acc.min_samples}")
    fit = _algebraic_fit(u) if n >= 9 else None
    B = float(field_strength_gauss) if field_strength_gauss is not None else math.nan
    if fit is None:
        reasons.append("the samples do not define an ellipsoid (rotate through all orientations)")
        cov, hit = coverage(u - u.mean(axis=0), acc.min_samples_per_sector) if n else (0.0, 0)
        need = _sectors_needed(acc)
        if hit < need:  # a reason only when it is one ("24/30 sectors (need 24)" is not)
            reasons.append(f"poor coverage: {hit}/{N_SECTORS} sectors of the sphere (need {need})")
        return MagFitReport(None, n, B, math.nan, math.nan, cov, hit, False, tuple(reasons))
    h, Q = fit
    S = _sym_sqrt(Q)
    if field_strength_gauss is None:
        B = float(np.linalg.det(S)) ** (-1.0 / 3.0)
    S = B * S
    if refine:
        h, S = _refine(u, h, S, B)
        if field_strength_gauss is None:  # keep det S = 1 (B follows)
            c = float(np.linalg.det(S)) ** (-1.0 / 3.0)
            S, B = c * S, c * B
    cal = MagCalibration(h, S)
    m = cal.apply(u)
    r = np.linalg.norm(m, axis=1) - B
    fitness = float(np.sqrt(np.mean(r**2)))
    cov, hit = coverage(m, acc.min_samples_per_sector)
    if fitness > acc.max_fitness_gauss:
        reasons.append(f"high residuals: RMS {1e3 * fitness:.1f} mG > {1e3 * acc.max_fitness_gauss:.1f} mG")
    if float(np.linalg.norm(h)) > acc.max_offset_gauss:
        reasons.append(f"offset too large: {np.linalg.norm(h):.3f} G > {acc.max_offset_gauss:.3f} G")
    ev = np.linalg.eigvalsh(S)
    if ev.min() < acc.min_scale or ev.max() > acc.max_scale:
        reasons.append(
            f"scale factors {ev.min():.3f}..{ev.max():.3f} outside [{acc.min_scale:.3f}, {acc.max_scale:.3f}]"
        )
    if hit < _sectors_needed(acc):
        reasons.append(
            f"poor coverage: {hit}/{N_SECTORS} sectors of the sphere (need {_sectors_needed(acc)}); "
            "rotate through all orientations"
        )
    return MagFitReport(cal, n, B, fitness, float(np.max(np.abs(r))), cov, hit, not reasons, tuple(reasons))
