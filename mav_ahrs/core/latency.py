"""Sensor latency learned from the data.

A measurement that describes the vehicle some time L before its stamp looks, to a filter that
assumes another lag, like an error that grows with how fast the measured quantity changes: a GNSS
velocity 0.2 s late rotates by 2 deg in a 10 deg/s turn, a compass 0.1 s late reads 1 deg behind.
ArduPilot's SITL delivers GPS_RAW_INT 0.17-0.30 s and the RAW_IMU compass 50 ms behind the IMU
stamp they arrive with; real receivers and buses differ again, so the lag is learned, not guessed.

Each observation scores every candidate lag by its squared, noise-normalised residual, forgotten
exponentially over ``memory_s``. The best candidate is adopted once it beats the configured
default by a chi-square margin of 9 (the data have separated them); the default stands until then.
"""

from __future__ import annotations

import math
from collections.abc import Callable


class LagEstimator:
    STEP_S = 0.025
    MARGIN = 9.0

    def __init__(self, default_s: float, max_s: float, memory_s: float = 120.0) -> None:
        n = int(round(max_s / self.STEP_S)) + 1
        self.default_s = default_s
        self.candidates = [k * self.STEP_S for k in range(n)]
        self.default_index = min(range(n), key=lambda k: abs(self.candidates[k] - default_s))
        self.memory_s = memory_s
        self.scores = [0.0] * n
        self.last_s: float | None = None
        self.lag_s = default_s

    def update(self, t_s: float, residual_at: Callable[[float], float], variance: float) -> None:
        """``residual_at(lag)``: the observation's residual had the lag been ``lag``."""
        keep = math.exp(-max(t_s - self.last_s, 0.0) / self.memory_s) if self.last_s is not None else 0.0
        self.last_s = t_s
        for k, lag in enumerate(self.candidates):
            r = residual_at(lag)
            self.scores[k] = keep * self.scores[k] + r * r / variance
        best = min(range(len(self.scores)), key=self.scores.__getitem__)
        if self.scores[self.default_index] - self.scores[best] > self.MARGIN:
            self.lag_s = self.candidates[best]
        elif self.scores[best] >= self.scores[self.default_index] - 1.0:
            self.lag_s = self.default_s

