"""Smooth transition profiles used by the segment interpreter.

A 7th-order "smootherstep" has zero 1st..3rd derivatives at both ends, so a displacement shaped by it
has continuous velocity, acceleration and jerk; a velocity or angle shaped by it has continuous
acceleration/rate and jerk/angular acceleration (hence finite, continuous gyro and accel truth).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# max of s7' and |s7''| over [0, 1]: used to size segments for a wanted peak rate/acceleration.
S7_PEAK_D1 = 2.1875
S7_PEAK_D2 = 7.5132


def s7(tau: ArrayLike) -> Array:
    """0 -> 1 on tau in [0, 1] (clipped outside)."""
    x = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return np.asarray(x**4 * (35.0 - 84.0 * x + 70.0 * x**2 - 20.0 * x**3), dtype=np.float64)


def s7_d1(tau: ArrayLike) -> Array:
    """d s7 / d tau (zero outside [0, 1])."""
    x = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return np.asarray(140.0 * x**3 * (1.0 - x) ** 3, dtype=np.float64)


def window(t: ArrayLike, duration: float, ramp: float) -> tuple[Array, Array]:
    """Envelope rising over ``ramp`` at the start and falling over ``ramp`` at the end, and its time
    derivative. Zero (with three zero derivatives) at t = 0 and t = duration."""
    t = np.asarray(t, dtype=float)
    r = max(min(ramp, 0.5 * duration), 1e-9)
    up, dup = s7(t / r), s7_d1(t / r) / r
    dn, ddn = s7((duration - t) / r), -s7_d1((duration - t) / r) / r
    return up * dn, dup * dn + up * ddn
