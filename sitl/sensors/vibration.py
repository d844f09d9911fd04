"""Motor/propeller vibration seen by the IMU (a physical input, so it passes through the sensor
model and is averaged by the integrating output -> aliasing at the output rate).

Each line is a sinusoid per body axis with a random phase per axis and a slow +/-wobble of its
frequency (throttle changes). Means over each truth-grid step are computed exactly for a phase
that is linear within the step: mean(sin) = (cos(phi_0) - cos(phi_1)) / (phi_1 - phi_0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from ..scenario import VibrationEvent
from ..smooth import window

Array = NDArray[np.float64]

DEG = math.pi / 180.0


def vibration_step_means(
    events: Sequence[VibrationEvent],
    t_grid: Array,
    rng: np.random.Generator,
    throttle_rel: Array | None = None,
) -> tuple[Array, Array]:
    """Mean vibration (accel m/s^2, gyro rad/s) over each grid step (len(t_grid) - 1, 3).

    ``throttle_rel`` (len(t_grid),): throttle / hover throttle, for ``throttle_scaled`` events: the
    line frequency is f sqrt(rel) (thrust ~ rpm^2) and the amplitude a rel (imbalance ~ rpm^2)."""
    n = len(t_grid) - 1
    acc = np.zeros((n, 3))
    gyr = np.zeros((n, 3))
    t_mid = 0.5 * (t_grid[:-1] + t_grid[1:])
    for ev in events:
        env = window(t_mid - ev.start_s, ev.duration_s, ev.ramp_s)[0]
        idx = np.nonzero(env > 0)[0]
        for line in ev.lines:
            # Fixed number of draws per line, independent of the grid.
            ph_a = rng.uniform(0, 2 * math.pi, 3)
            ph_g = rng.uniform(0, 2 * math.pi, 3)
            ph_w = rng.uniform(0, 2 * math.pi)
            if len(idx) == 0:
                continue
            tg = t_grid[idx[0] : idx[-1] + 2]
            w_om = 2 * math.pi / ev.wobble_period_s
            f0, df = line.freq_hz, line.freq_hz * ev.freq_wobble_frac
            # phase = 2 pi * integral of f(t) = f0 (1 + a sin(w t + c)); closed form, no drift.
            phase = 2 * math.pi * (f0 * tg - df / w_om * np.cos(w_om * tg + ph_w))
            sl = slice(idx[0], idx[-1] + 1)
            e = env[sl]
            if ev.throttle_scaled and throttle_rel is not None:
                rel = throttle_rel[idx[0] : idx[-1] + 2]
                f_t = f0 * np.sqrt(rel) * (1.0 + ev.freq_wobble_frac * np.sin(w_om * tg + ph_w))
                phase = (
                    2 * math.pi * np.concatenate([[0.0], np.cumsum(0.5 * (f_t[1:] + f_t[:-1]) * np.diff(tg))])
                )
                e = e * 0.5 * (rel[1:] + rel[:-1])
            p0, p1 = phase[:-1], phase[1:]
            dphi = np.where(np.abs(p1 - p0) > 1e-12, p1 - p0, 1e-12)
            for ax in range(3):
                m_a = (np.cos(p0 + ph_a[ax]) - np.cos(p1 + ph_a[ax])) / dphi
                m_g = (np.cos(p0 + ph_g[ax]) - np.cos(p1 + ph_g[ax])) / dphi
                acc[sl, ax] += e * line.accel_amp_m_s2[ax] * m_a
                gyr[sl, ax] += e * line.gyro_amp_dps[ax] * DEG * m_g
    return acc, gyr
