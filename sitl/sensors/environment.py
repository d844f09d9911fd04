"""Opt-in environment and vehicle-state models: wind, throttle and battery current, the local
magnetic field off the WMM, ArduPilot's common-mode gyro drift ramp, and the autopilot's IMU filter.

Each is off unless a scenario asks for it (see ``sitl/README.md``), so older scenarios are unchanged.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..scenario import DriftConfig, PowerConfig, WindConfig

Array = NDArray[np.float64]

N_TURB = 8  # sinusoids per axis


class Wind:
    """Mean wind plus turbulence as a sum of sinusoids per axis: periods log-spaced between the
    config's limits with random phases (drawn once, so the wind does not depend on the grid), smooth
    so the attitude that follows it stays smooth; scaled by ArduPilot's height profile where the
    config has one. Horizontal RMS ``turbulence_sigma_m_s`` per axis,
    vertical half of it (low-altitude turbulence is weaker vertically, MIL-F-8785C / Dryden)."""

    def __init__(self, cfg: WindConfig, rng: np.random.Generator) -> None:
        self.mean = np.asarray(cfg.mean_ned_m_s, dtype=float)
        lo, hi = cfg.turbulence_min_period_s, cfg.turbulence_max_period_s
        per = np.exp(rng.uniform(math.log(lo), math.log(hi), size=(3, N_TURB)))
        self.om = 2 * math.pi / per
        self.ph = rng.uniform(0.0, 2 * math.pi, size=(3, N_TURB))
        wgt = rng.uniform(0.5, 1.0, size=(3, N_TURB))
        sig = cfg.turbulence_sigma_m_s * np.array([1.0, 1.0, 0.5])
        # RMS of sum a_i sin = sqrt(sum a_i^2 / 2) = sig
        self.amp = sig[:, None] * math.sqrt(2.0) * wgt / np.linalg.norm(wgt, axis=1, keepdims=True)
        self.profile_height_m = cfg.profile_height_m
        self.roughness_m = cfg.profile_roughness_m

    def __call__(self, t: Array, height_agl_m: Array | None = None) -> Array:
        arg = self.om[None] * np.asarray(t)[:, None, None] + self.ph[None]
        out: Array = self.mean + np.sum(self.amp * np.sin(arg), axis=2)
        if self.profile_height_m > 0.0 and height_agl_m is not None:
            out = out * self.profile(np.asarray(height_agl_m, dtype=float))[:, None]
        return out

    def profile(self, height_agl_m: Array) -> Array:
        """The wind at each height over that at profile_height_m (1 above it)."""
        top = self.profile_height_m
        if self.roughness_m > 0.0:
            z0 = self.roughness_m
            h = np.clip(height_agl_m, z0, top)
            out: Array = np.log(h / z0) / math.log(top / z0)
            return out
        return np.sqrt(np.clip(height_agl_m / top, 0.0, 1.0))


def throttle_and_current(
    cfg: PowerConfig, thrust_m_s2: Array, ground_weight: Array, armed: Array, g: float
) -> tuple[Array, Array]:
    """Throttle (0..1) and battery current (A).

    Throttle is linear in thrust (ArduCopter's thrust curve with MOT_THST_EXPO ~ 0 is near linear
    and MOT_THST_HOVER scales it); idle while armed on the ground, zero disarmed. Current follows
    momentum theory: induced power ~ T^1.5, so I = I_hover (T / T_hover)^1.5 plus the avionics.
    """
    air = 1.0 - ground_weight
    ratio = np.maximum(thrust_m_s2 / g, 0.0)
    thr = armed * (cfg.idle_throttle * ground_weight + air * cfg.hover_throttle * ratio)
    thr = np.clip(thr, 0.0, 1.0)
    rel = thr / cfg.hover_throttle
    cur = cfg.avionics_current_a + cfg.hover_current_a * rel**1.5
    return thr, cur


def battery_voltage(cfg: PowerConfig, current_a: Array) -> Array:
    out: Array = cfg.battery_voltage_v - cfg.internal_resistance_ohm * current_a
    return out


def gyro_drift_rad_s(cfg: DriftConfig, t_s: Array) -> Array:
    """ArduPilot SITL's gyro drift (AP_InertialSensor_SITL gyro_drift(), parameters SIM_DRIFT_SPEED
    in deg/s per minute and SIM_DRIFT_TIME in minutes): a triangle wave in time since boot, rising at
    ``speed`` for ``time`` minutes and falling back over the next ``time``; the same on all three
    axes. Returns (n, 3) rad/s."""
    if cfg.speed_dps_per_min == 0.0 or cfg.time_min == 0.0:
        return np.zeros((len(t_s), 3))
    period = 2.0 * cfg.time_min
    minutes = np.mod(np.asarray(t_s) / 60.0, period)
    tri = np.where(minutes < cfg.time_min, minutes, period - minutes)
    d = np.radians(cfg.speed_dps_per_min) * tri
    return np.repeat(d[:, None], 3, axis=1)


def local_field(field_wmm_ned: Array, scale: float, dip_offset_deg: float) -> Array:
    """The true local field: the WMM vector scaled by ``scale`` and turned in its vertical plane so
    that |inclination| grows by ``dip_offset_deg`` (declination unchanged)."""
    h = math.hypot(field_wmm_ned[0], field_wmm_ned[1])
    inc = math.atan2(abs(field_wmm_ned[2]), h) + math.radians(dip_offset_deg)
    f = float(np.linalg.norm(field_wmm_ned)) * scale
    dec = math.atan2(field_wmm_ned[1], field_wmm_ned[0])
    down = math.copysign(f * math.sin(inc), field_wmm_ned[2] if field_wmm_ned[2] != 0 else 1.0)
    return np.array([f * math.cos(inc) * math.cos(dec), f * math.cos(inc) * math.sin(dec), down])


def lpf2p_impulse(cutoff_hz: float, sample_hz: float, n: int = 0) -> Array:
    """Impulse response of a 2nd-order Butterworth low-pass (bilinear transform with pre-warping),
    the form of ArduPilot's LowPassFilter2p used for INS_GYRO_FILTER / INS_ACCEL_FILTER."""
    ohm = math.tan(math.pi * cutoff_hz / sample_hz)
    c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
    b0 = ohm * ohm / c
    b = (b0, 2.0 * b0, b0)
    a1 = 2.0 * (ohm * ohm - 1.0) / c
    a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
    if n <= 0:  # until the envelope is below 1e-12 of the peak
        zeta_w = math.cos(math.pi / 4.0) * 2 * math.pi * cutoff_hz
        n = int(math.ceil(28.0 / zeta_w * sample_hz)) + 8
    h = np.zeros(n)
    x1 = x2 = y1 = y2 = 0.0
    for k in range(n):
        x0 = 1.0 if k == 0 else 0.0
        y0 = b[0] * x0 + b[1] * x1 + b[2] * x2 - a1 * y1 - a2 * y2
        h[k] = y0
        x2, x1, y2, y1 = x1, x0, y1, y0
    return h


def lpf2p(x: Array, cutoff_hz: float, sample_hz: float) -> Array:
    """Filter columns of ``x`` (n, k) as a filter started settled on the first sample would."""
    h = lpf2p_impulse(cutoff_hz, sample_hz)
    x0 = x[0]
    d = x - x0
    out = np.empty_like(x)
    for j in range(x.shape[1]):
        out[:, j] = np.convolve(d[:, j], h)[: len(x)]
    res: Array = out + x0
    return res
