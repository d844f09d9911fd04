"""Accelerometer six-position calibration: bias, scale and misalignment (a 3x3 + offset model).

Sensor model (what the calibration inverts)::

    y = M a + b + n          y reading, a true specific force (body), M = I + scale + misalignment

Correction::

    a = C (y - b),   C = M^-1

Fit (the classic six-position method, e.g. IEEE Std 1293 / Titterton & Weston §8; also what
ArduPilot's accelerometer calibration asks the user to do): the sensor rests with each body axis
pointing up and then down, so the true specific force is a = -g e_i (axis i down along gravity... the
sign is whichever the pose gives, +/- g e_i). With y_i+ and y_i- the mean readings in the two poses
of axis i (a = +g e_i and a = -g e_i)::

    b = (1/3) sum_i (y_i+ + y_i-) / 2,      M[:, i] = (y_i+ - y_i-) / (2 g)

which is the least-squares solution of y = M a + b over the six poses. Every column of M (scale on
the diagonal, cross-axis misalignment off it) comes out, not only the diagonal. The poses need not be
labelled: static stretches are found from the data (low gyro rate, low accel spread) and each is
assigned to the body axis its reading is closest to. Bench tilt from the ideal pose appears as
misalignment, so level the bench (a tilt of e rad gives an error of about e in an off-diagonal).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

STANDARD_GRAVITY = 9.80665
POSE_NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")  # the body axis along +g (the reading's sign)


@dataclass(frozen=True)
class AccelCalibration:
    """a = C (y - b): ``bias_m_s2`` is b (3,), ``matrix`` is C = M^-1 (3, 3)."""

    bias_m_s2: FloatArray
    matrix: FloatArray

    def apply(self, raw_m_s2: FloatArray) -> FloatArray:
        y = np.asarray(raw_m_s2, dtype=float)
        out: FloatArray = (y - self.bias_m_s2) @ self.matrix.T
        return out

    @property
    def sensor_matrix(self) -> FloatArray:
        """M = C^-1 (the model y = M a + b): scale errors on the diagonal, misalignment off it."""
        out: FloatArray = np.asarray(np.linalg.inv(self.matrix), dtype=np.float64)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "bias_m_s2": [float(x) for x in self.bias_m_s2],
            "matrix": [[float(x) for x in row] for row in self.matrix],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AccelCalibration:
        b = np.array(d["bias_m_s2"], dtype=float)
        c = np.array(d["matrix"], dtype=float)
        if b.shape != (3,) or c.shape != (3, 3) or not (np.all(np.isfinite(b)) and np.all(np.isfinite(c))):
            raise ValueError("accel calibration: bias_m_s2 must be 3 finite numbers, matrix 3x3 finite")
        return cls(b, c)


@dataclass(frozen=True)
class StaticWindow:
    start_s: float
    end_s: float
    mean_accel_m_s2: FloatArray
    mean_gyro_rad_s: FloatArray
    mean_temperature_c: float


def find_static_windows(
    t_s: FloatArray,
    gyro_rad_s: FloatArray,
    accel_m_s2: FloatArray,
    temperature_c: FloatArray | None = None,
    *,
    block_s: float = 0.5,
    max_gyro_rad_s: float = math.radians(3.0),
    max_accel_std_m_s2: float = 0.15,
    min_duration_s: float = 2.0,
    trim_s: float = 0.5,
) -> list[StaticWindow]:
    """Stretches where the sensor rests: consecutive ``block_s`` blocks whose mean gyro rate is below
    ``max_gyro_rad_s`` and whose accel spread (per-axis std) is below ``max_accel_std_m_s2``, and whose
    mean accel does not change direction from block to block. ``trim_s`` is dropped at each end."""
    t = np.asarray(t_s, dtype=float)
    if len(t) < 2:
        return []
    g = np.asarray(gyro_rad_s, dtype=float)
    a = np.asarray(accel_m_s2, dtype=float)
    temp = np.asarray(temperature_c, dtype=float) if temperature_c is not None else np.full(len(t), math.nan)
    edges = np.arange(t[0], t[-1] + block_s, block_s)
    idx = np.searchsorted(t, edges)
    blocks: list[tuple[int, int, bool, FloatArray]] = []
    for i0, i1 in itertools.pairwise(idx):
        if i1 - i0 < 3:
            continue
        am = a[i0:i1].mean(axis=0)
        still = bool(
            np.linalg.norm(g[i0:i1].mean(axis=0)) < max_gyro_rad_s
            and np.max(a[i0:i1].std(axis=0)) < max_accel_std_m_s2
        )
        blocks.append((int(i0), int(i1), still, am))
    runs: list[tuple[int, int]] = []
    start: int | None = None
    prev: FloatArray | None = None
    for k, (_, _, still, am) in enumerate(blocks):
        same_dir = prev is not None and float(am @ prev) > np.linalg.norm(am) * np.linalg.norm(
            prev
        ) * math.cos(math.radians(2.0))
        if still and (start is None or same_dir):
            start = k if start is None else start
        else:
            if start is not None:
                runs.append((start, k))
            start = k if still else None
        prev = am
    if start is not None:
        runs.append((start, len(blocks)))
    out: list[StaticWindow] = []
    for k0, k1 in runs:
        i0, i1 = blocks[k0][0], blocks[k1 - 1][1]
        t0, t1 = t[i0] + trim_s, t[i1 - 1] - trim_s
        if t1 - t0 < min_duration_s:
            continue
        m = (t >= t0) & (t <= t1)
        tt = temp[m]
        out.append(
            StaticWindow(
                float(t0),
                float(t1),
                a[m].mean(axis=0),
                g[m].mean(axis=0),
                float(np.mean(tt)) if np.all(np.isfinite(tt)) else math.nan,
            )
        )
    return out


@dataclass(frozen=True)
class SixPositionReport:
    calibration: AccelCalibration | None
    poses: dict[str, StaticWindow]
    gravity_m_s2: float
    residual_rms_m_s2: float  # | |C (y - b)| - g | over the six poses
    passed: bool
    reasons: tuple[str, ...] = field(default_factory=tuple)

    def metrics(self) -> dict[str, float]:
        out = {
            "gravity_m_s2": self.gravity_m_s2,
            "residual_rms_m_s2": self.residual_rms_m_s2,
            "n_poses": float(len(self.poses)),
        }
        if self.calibration is not None:
            M = self.calibration.sensor_matrix
            out["max_scale_error"] = float(np.max(np.abs(np.diag(M) - 1.0)))
            out["max_misalignment"] = float(np.max(np.abs(M - np.diag(np.diag(M)))))
        return out

    def text(self) -> str:
        lines = [
            (f"accelerometer six-position calibration: {len(self.poses)}/6 poses, "
            f"g = {self.gravity_m_s2:.5f} m/s^2")
        ]
        for name, w in self.poses.items():
            y = w.mean_accel_m_s2
            lines.append(
                f"  pose {name}  {w.start_s:7.1f}-{w.end_s:7.1f} s  y = {y[0]:+.4f} {y[1]:+.4f} {y[2]:+.4f}"
            )
        if self.calibration is not None:
            b = self.calibration.bias_m_s2
            M = self.calibration.sensor_matrix
            lines.append("  bias b (mg)          " + " ".join(f"{x / 9.80665e-3:+.2f}" for x in b))
            d = 100 * (np.diag(M) - 1.0)
            lines.append(f"  scale error (%)      {d[0]:+.3f} {d[1]:+.3f} {d[2]:+.3f}")
            lines.append(
                "  misalignment (mrad)  "
                + " ".join(f"{1e3 * M[i, j]:+.2f}" for i in range(3) for j in range(3) if i != j)
            )
            lines.append(f"  residual (RMS)       {1e3 * self.residual_rms_m_s2:.2f} mm/s^2")
        lines.append(f"  result               {'PASS' if self.passed else 'FAIL'}")
        lines.extend(f"    - {r}" for r in self.reasons)
        return "\n".join(lines)


def fit_six_position(
    windows: list[StaticWindow],
    gravity_m_s2: float = STANDARD_GRAVITY,
    *,
    max_pose_error_deg: float = 15.0,
    max_residual_m_s2: float = 0.05,
    max_bias_m_s2: float = 3.0,
) -> SixPositionReport:
    """Six-position fit from static windows (see the module docstring). Per pose, the longest window
    within ``max_pose_error_deg`` of the pose is used. Fails with reasons if a pose is missing."""
    poses: dict[str, StaticWindow] = {}
    reasons: list[str] = []
    for w in windows:
        y = w.mean_accel_m_s2
        i = int(np.argmax(np.abs(y)))
        if abs(y[i]) < np.linalg.norm(y) * math.cos(math.radians(max_pose_error_deg)):
            continue
        name = POSE_NAMES[2 * i + (0 if y[i] > 0 else 1)]
        if name not in poses or (w.end_s - w.start_s) > (poses[name].end_s - poses[name].start_s):
            poses[name] = w
    missing = [p for p in POSE_NAMES if p not in poses]
    if missing:
        reasons.append(
            f"missing pose(s) {', '.join(missing)}: hold each body axis up and down, still, for a few seconds"
        )
        return SixPositionReport(None, poses, gravity_m_s2, math.nan, False, tuple(reasons))
    yp = np.array([poses[POSE_NAMES[2 * i]].mean_accel_m_s2 for i in range(3)])  # row i: axis i at +g
    ym = np.array([poses[POSE_NAMES[2 * i + 1]].mean_accel_m_s2 for i in range(3)])
    b = np.asarray(np.mean((yp + ym) / 2.0, axis=0), dtype=np.float64)
    M = ((yp - ym) / (2.0 * gravity_m_s2)).T  # column i from the axis-i pair
    C = np.asarray(np.linalg.inv(M), dtype=np.float64)
    cal = AccelCalibration(b, C)
    corrected = cal.apply(np.vstack([yp, ym]))
    res = np.linalg.norm(corrected, axis=1) - gravity_m_s2
    rms = float(np.sqrt(np.mean(res**2)))
    if rms > max_residual_m_s2:
        reasons.append(
            f"high residuals: RMS {rms:.4f} m/s^2 > {max_residual_m_s2} (not still or not axis-aligned?)"
        )
    if float(np.max(np.abs(b))) > max_bias_m_s2:
        reasons.append(f"bias too large: {np.max(np.abs(b)):.3f} m/s^2 > {max_bias_m_s2}")
    return SixPositionReport(cal, poses, gravity_m_s2, rms, not reasons, tuple(reasons))
