"""Gyro bias at rest and temperature compensation of gyro and accel biases.

Model, per axis j (a polynomial of configurable order K in the temperature offset)::

    b_j(T) = sum_{k=0..K} c_jk (T - T_ref)^k

Correction at run time, from the IMU's own temperature field::

    x = y - b(T)

Fit: ordinary least squares of the stationary readings minus the known true input (the earth rate
for a gyro, the specific force of gravity for an accel, in the body frame of the known bench
orientation; zero if unknown) on the Vandermonde matrix of (T - T_ref) / T_scale (scaled for
conditioning). The temperature is clipped to the calibrated range when the model is applied, so a
polynomial is never extrapolated (outside the range the bias is held at its end value).

A gyro bias at rest is the K = 0 case over a still stretch (:func:`gyro_bias_at_rest`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ThermalBiasModel:
    """b(T) = sum_k coeffs[:, k] (clip(T, t_min, t_max) - t_ref)^k, per axis (3, K + 1), in the
    sensor's unit (rad/s for a gyro, m/s^2 for an accel)."""

    coeffs: FloatArray
    t_ref_c: float
    t_min_c: float
    t_max_c: float

    @property
    def order(self) -> int:
        return int(self.coeffs.shape[1]) - 1

    def bias(self, temperature_c: FloatArray | float) -> FloatArray:
        """b(T): (3,) for a scalar T, (N, 3) for an array of N temperatures."""
        t = np.clip(np.asarray(temperature_c, dtype=float), self.t_min_c, self.t_max_c) - self.t_ref_c
        powers = t[..., None] ** np.arange(self.order + 1)
        out: FloatArray = powers @ self.coeffs.T
        return out

    def apply(self, raw: FloatArray, temperature_c: FloatArray | float) -> FloatArray:
        """x = y - b(T)."""
        out: FloatArray = np.asarray(raw, dtype=float) - self.bias(temperature_c)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "coeffs": [[float(x) for x in row] for row in self.coeffs],
            "t_ref_c": self.t_ref_c,
            "t_min_c": self.t_min_c,
            "t_max_c": self.t_max_c,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ThermalBiasModel:
        c = np.array(d["coeffs"], dtype=float)
        vals = (float(d["t_ref_c"]), float(d["t_min_c"]), float(d["t_max_c"]))
        if c.ndim != 2 or c.shape[0] != 3 or c.shape[1] < 1 or not np.all(np.isfinite(c)):
            raise ValueError("thermal model: coeffs must be 3 rows of K + 1 finite numbers")
        if not all(math.isfinite(v) for v in vals) or vals[1] > vals[2]:
            raise ValueError("thermal model: t_ref_c, t_min_c <= t_max_c must be finite")
        return cls(c, *vals)


@dataclass(frozen=True)
class ThermalFitReport:
    model: ThermalBiasModel
    residual_rms: float  # of the 1 s means after compensation, per-axis RMS
    temperature_span_c: float
    passed: bool
    reasons: tuple[str, ...]

    def metrics(self, prefix: str) -> dict[str, float]:
        return {
            f"{prefix}_residual_rms": self.residual_rms,
            f"{prefix}_order": float(self.model.order),
            f"{prefix}_t_min_c": self.model.t_min_c,
            f"{prefix}_t_max_c": self.model.t_max_c,
        }


def block_means(t_s: FloatArray, values: FloatArray, block_s: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """Means of ``values`` (N, ...) over consecutive blocks of ``block_s``: (block times, means)."""
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(values, dtype=float)
    k = np.floor((t - t[0]) / block_s).astype(np.int64)
    n = int(k[-1]) + 1
    cnt = np.bincount(k, minlength=n).astype(float)
    ok = cnt > 0
    tm = np.bincount(k, weights=t, minlength=n)[ok] / cnt[ok]
    flat = v.reshape(len(v), -1)
    means = np.stack(
        [np.bincount(k, weights=flat[:, j], minlength=n)[ok] / cnt[ok] for j in range(flat.shape[1])], axis=1
    )
    return tm, means.reshape((len(tm), *v.shape[1:]))


def fit_thermal_bias(
    t_s: FloatArray,
    raw: FloatArray,
    temperature_c: FloatArray,
    reference: FloatArray | None = None,
    *,
    order: int = 2,
    t_ref_c: float | None = None,
    min_span_c: float = 10.0,
    block_s: float = 1.0,
) -> ThermalFitReport:
    """Fit b(T) (see the module docstring) to stationary readings ``raw`` (N, 3) at ``temperature_c``
    (N,); ``reference`` is the true input (N, 3) or (3,) (default zero). The fit is on ``block_s``
    means (noise averaged, equal weight in time). Fails with a reason if the span is under
    ``min_span_c`` for an order >= 1 (the slope would be noise)."""
    if order < 0 or order > 6:
        raise ValueError("order must be 0..6")
    y = np.asarray(raw, dtype=float)
    if reference is not None:
        y = y - np.asarray(reference, dtype=float)
    temp = np.asarray(temperature_c, dtype=float)
    tb, yb = block_means(t_s, y, block_s)
    _, Tb = block_means(t_s, temp, block_s)
    Tb = Tb.reshape(-1)
    t_min, t_max = float(Tb.min()), float(Tb.max())
    t_ref = float(0.5 * (t_min + t_max)) if t_ref_c is None else float(t_ref_c)
    scale = max(0.5 * (t_max - t_min), 1.0)
    reasons: list[str] = []
    if order >= 1 and t_max - t_min < min_span_c:
        reasons.append(
            f"temperature span {t_max - t_min:.1f} degC < {min_span_c} degC: too small for order {order}"
        )
    if len(tb) < 3 * (order + 1):
        reasons.append(f"too few {block_s} s blocks ({len(tb)}) for order {order}")
    V = ((Tb - t_ref) / scale)[:, None] ** np.arange(order + 1)
    c_scaled, *_ = np.linalg.lstsq(V, yb, rcond=None)  # (K + 1, 3)
    coeffs = (c_scaled / scale ** np.arange(order + 1)[:, None]).T
    model = ThermalBiasModel(coeffs, t_ref, t_min, t_max)
    res = yb - model.bias(Tb)
    rms = float(np.sqrt(np.mean(res**2)))
    return ThermalFitReport(model, rms, t_max - t_min, not reasons, tuple(reasons))


def gyro_bias_at_rest(gyro_rad_s: FloatArray, reference_rad_s: FloatArray | None = None) -> FloatArray:
    """Bias at rest: b = mean(y - w_ref) over a still stretch (w_ref the earth rate in the body
    frame if the orientation is known, else zero: an error of at most 7.3e-5 rad/s = 15 deg/h)."""
    y = np.asarray(gyro_rad_s, dtype=float)
    if reference_rad_s is not None:
        y = y - np.asarray(reference_rad_s, dtype=float)
    out: FloatArray = y.mean(axis=0)
    return out
