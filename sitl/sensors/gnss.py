"""GNSS receiver (u-blox M8N class) as an ArduPilot autopilot reports it, and the autopilot's own
position output (GLOBAL_POSITION_INT).

A fix at time t describes the vehicle at t - lag (ArduPilot SIM_GPS_LAG_MS, default 100 ms): position
has a slow first-order Gauss-Markov error per axis (multipath / ionosphere, sigma 0.5 m horizontal,
1 m vertical, tau 60 s) plus white noise, velocity white noise (Doppler: ~0.05 m/s, u-blox M8 data
sheet "velocity accuracy 0.05 m/s"). During an outage the receiver reports fix type 1 (no fix) and
repeats its last values. GLOBAL_POSITION_INT is the autopilot EKF's estimate: truth plus the slow
position error (no lag, no white noise) and a slow heading error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .. import earth
from ..scenario import GnssConfig
from .common import gauss_markov

Array = NDArray[np.float64]


@dataclass(frozen=True)
class GnssSamples:
    t_s: Array  # (G,) fix times (arrival at the autopilot)
    lat_rad: Array
    lon_rad: Array
    alt_m: Array  # AMSL (= ellipsoidal height in this simulator)
    vel_ned_m_s: Array  # (G, 3)
    fix_type: NDArray[np.int64]
    satellites: NDArray[np.int64]
    h_acc_m: Array
    v_acc_m: Array
    vel_acc_m_s: Array
    hdop: Array
    vdop: Array
    pos_error_ned_m: Array  # (G, 3) position error applied (truth at t - lag + error = reported)


@dataclass(frozen=True)
class GlobalPositionSamples:
    t_s: Array
    lat_rad: Array
    lon_rad: Array
    alt_m: Array
    relative_alt_m: Array
    vel_ned_m_s: Array
    heading_rad: Array


def _offset_latlon(lat: Array, lon: Array, h: Array, dn: Array, de: Array) -> tuple[Array, Array]:
    rm, rn = earth.radii(lat)
    return lat + dn / (rm + h), lon + de / ((rn + h) * np.cos(lat))


def simulate_gnss(
    cfg: GnssConfig,
    t_fix: Array,
    truth_lagged: dict[str, Array],
    rng_gm: np.random.Generator,
    rng_white: np.random.Generator,
) -> GnssSamples:
    """``truth_lagged``: lat/lon/alt (rad, rad, m) and vel (n, 3) at ``t_fix - lag``."""
    n = len(t_fix)
    dt = 1.0 / cfg.rate_hz
    gm = gauss_markov(rng_gm, n, dt, 1.0, cfg.pos_gm_tau_s)
    err = gm * np.array([cfg.pos_gm_sigma_h_m, cfg.pos_gm_sigma_h_m, cfg.pos_gm_sigma_v_m])
    err = err + rng_white.standard_normal((n, 3)) * cfg.pos_noise_m
    vel_err = rng_white.standard_normal((n, 3)) * cfg.vel_noise_m_s * np.array([1.0, 1.0, 1.5])
    lat, lon = _offset_latlon(
        truth_lagged["lat"], truth_lagged["lon"], truth_lagged["alt"], err[:, 0], err[:, 1]
    )
    alt = truth_lagged["alt"] - err[:, 2]
    vel = truth_lagged["vel"] + vel_err
    fix = np.full(n, cfg.fix_type, dtype=np.int64)
    sats = np.full(n, cfg.satellites, dtype=np.int64)
    hdop = np.full(n, cfg.hdop)
    vdop = np.full(n, cfg.vdop)
    h_acc = np.full(n, cfg.h_acc_m)
    v_acc = np.full(n, cfg.v_acc_m)
    vel_acc = np.full(n, cfg.vel_acc_m_s)
    for a, b in cfg.outages:
        out = (t_fix >= a) & (t_fix < b)
        if not np.any(out):
            continue
        fix[out], sats[out] = 1, 3
        hdop[out], vdop[out] = 99.99, 99.99
        h_acc[out], v_acc[out], vel_acc[out] = 99.0, 99.0, 9.9
        last = int(np.flatnonzero(out)[0]) - 1  # hold the last good values (0 before any fix)
        for arr in (lat, lon, alt):
            arr[out] = arr[last] if last >= 0 else 0.0
        vel[out] = vel[last] if last >= 0 else 0.0
    return GnssSamples(t_fix, lat, lon, alt, vel, fix, sats, h_acc, v_acc, vel_acc, hdop, vdop, err)


def simulate_global_position(
    cfg: GnssConfig,
    t: Array,
    truth: dict[str, Array],
    ground_alt_m: float,
    rng: np.random.Generator,
) -> GlobalPositionSamples:
    n = len(t)
    dt = 1.0 / cfg.global_position_rate_hz
    gm = gauss_markov(rng, n, dt, 1.0, cfg.pos_gm_tau_s, dims=4)
    err = gm[:, :3] * np.array([cfg.pos_gm_sigma_h_m, cfg.pos_gm_sigma_h_m, cfg.pos_gm_sigma_v_m]) * 0.5
    lat, lon = _offset_latlon(truth["lat"], truth["lon"], truth["alt"], err[:, 0], err[:, 1])
    alt = truth["alt"] - err[:, 2]
    hdg = np.mod(truth["yaw"] + gm[:, 3] * math.radians(cfg.global_heading_error_deg), 2 * math.pi)
    return GlobalPositionSamples(t, lat, lon, alt, alt - ground_alt_m, truth["vel"].copy(), hdg)
