"""What a replay takes and gives: its options, the solution and reference series, the stream rates,
the verdict on the IMU stream (is it dense enough to propagate?), and the result."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.io.logs.records import Event, ReadStats
from mav_ahrs.replay.timing import StreamTiming

MIN_IMU_RATE_HZ = 20.0
AID_NAMES = ("gravity", "mag_heading", "baro_height")
FloatArray = np.ndarray


# ---------------------------------------------------------------------------- options
@dataclass(frozen=True)
class ReplayOptions:
    """How to replay. ``estimator`` / ``ingest`` are ``key=value`` overrides as ``mav-ahrs run --set``."""

    rate_hz: float = 50.0
    """Solution recording rate in sample time; 0 records after every IMU sample."""
    min_imu_rate_hz: float = MIN_IMU_RATE_HZ
    """Below this IMU rate the input is too sparse for inertial propagation (the estimator is not run)."""
    imu: str | None = None
    """IMU stream by its source label, e.g. ``IMU[1]`` (.bin); None: instance 0 / the survey's choice."""
    mag: str | None = None
    baro: str | None = None
    window_s: tuple[float, float] | None = None
    """Metrics over this span of seconds from the first IMU sample (plots show the whole log)."""
    overrides: tuple[str, ...] = ()
    """``estimator.key=value`` and ``ingest.key=value`` (TOML values), as in the service config."""
    truth: bool = True
    """Use ``NAME.truth.csv`` beside a SITL ``NAME.tlog`` as a reference (and its site)."""
    progress: Callable[[float], None] | None = None
    """Called with the fraction of the file read, now and then."""
    calibration: str | None = None
    """A calibration store file (docs/calibration.md) applied to the samples exactly as the live service
    applies it (gyro/accel with the IMU temperature, hard/soft iron): replay a raw factory recording."""
    background: bool | None = None
    """Decode in a second process while this one fuses (mav_ahrs.replay.background). None: when there
    are two cores, no per-message hook, and this is not a daemonic worker (a fleet's)."""
    compare: tuple[str, ...] = ()
    """Open filters run on the same samples beside ours (mav_ahrs.replay.compare): "vqf", "fusion"."""
    kernels: str | None = None
    """The filter's kernels: "numpy" (the reference), "numba" (compiled, the ``fast`` extra), "auto"
    (numba when the log is long enough to pay back their load time, FAST_MIN_IMU_SAMPLES, and numba
    is installed; else numpy), or None: as this process already chose (mav_ahrs.core.kernels.load)."""


# ---------------------------------------------------------------------------- results
@dataclass
class StreamRates:
    """Sample timing of one input stream (times from the autopilot's clock)."""

    name: str
    source: str
    count: int
    median_dt_s: float
    rate_hz: float
    p99_dt_s: float
    max_gap_s: float
    gaps: int  # intervals longer than the gap threshold
    gap_threshold_s: float
    gap_time_s: float

    @staticmethod
    def of(name: str, source: str, timing: StreamTiming) -> StreamRates:
        thr = timing.gap_threshold_s
        if timing.intervals == 0:
            return StreamRates(name, source, timing.count, math.nan, 0.0, math.nan, math.nan, 0, thr, 0.0)
        med = timing.percentile_dt_s(50.0)
        return StreamRates(
            name, source, timing.count, med, 1.0 / med, timing.percentile_dt_s(99.0), timing.max_dt_s,
            timing.gaps, thr, timing.gap_time_s,
        )  # fmt: skip


@dataclass
class Verdict:
    """Whether the inertial solution could be computed, and why not."""

    ok: bool
    reason: str  # "" when ok
    imu_source: str
    imu_rate_hz: float
    median_dt_s: float


@dataclass
class Series:
    """A reference time series. ``kind``: attitude (roll, pitch, yaw rad) or altitude (m)."""

    name: str
    kind: str
    t_s: FloatArray
    values: FloatArray  # (N, 3) attitude or (N,) altitude
    absolute: bool = True  # altitude: AMSL (else relative to its own zero)
    truth: bool = False


@dataclass
class Solution:
    """Our solution at the recorded instants."""

    t_s: FloatArray
    quat_wxyz: FloatArray  # (N, 4)
    euler_rad: FloatArray  # (N, 3)
    altitude_amsl_m: FloatArray  # MSL (GNSS-datumed where a fix came)
    altitude_relative_m: FloatArray
    climb_rate_m_s: FloatArray
    sigma_rpy_rad: FloatArray  # (N, 3)
    sigma_altitude_m: FloatArray
    gyro_bias_rad_s: FloatArray  # (N, 3)
    flags: FloatArray  # (N,) int64
    test_ratio: FloatArray  # (N, 3) gravity, mag_heading, baro_height (NaN: not active)
    fused: FloatArray  # (N, 3) bool: that aid fused at its latest observation
    pressure_altitude_m: FloatArray  # the baro-inertial height (ISA pressure altitude)

    @staticmethod
    def empty() -> Solution:
        z = np.zeros(0)
        z3 = np.zeros((0, 3))
        return Solution(
            z, np.zeros((0, 4)), z3, z, z, z, z3, z, z3, np.zeros(0, np.int64), z3, np.zeros((0, 3), bool), z
        )


@dataclass
class ReplayResult:
    path: Path
    format: str
    stats: ReadStats
    reader_counters: dict[str, int]
    estimator_counters: dict[str, int]
    params: EstimatorParams | None
    site: str  # where the site came from
    date: str  # where the date came from
    verdict: Verdict
    rates: list[StreamRates]
    solution: Solution
    references: list[Series]
    events: list[Event]
    t0_s: float  # first IMU sample time (window origin)
    t_end_s: float
    timing: dict[str, StreamTiming]  # imu / mag / baro: rates, gaps, per-second counts (bounded)
    notes: list[str] = field(default_factory=list)
    streams: dict[str, str] = field(default_factory=dict)  # imu/mag/baro -> source label
    warnings: list[str] = field(default_factory=list)  # loud: printed, in summary.json, in faults.sqlite
    sensor_faults: dict[str, int] = field(default_factory=dict)  # e.g. MAG_ALL_REJECTED -> rejections
    sensor_rates: dict[str, float] = field(default_factory=dict)  # mag/baro true rate from value changes
    peers: dict[str, Any] = field(default_factory=dict)  # --compare: name -> compare.PeerSeries
    cpu_s: float = 0.0
    wall_s: float = 0.0


def imu_verdict(
    label: str | None, count: int, med: float, params: EstimatorParams, min_rate_hz: float
) -> Verdict:
    """``med``: the IMU stream's median interval (inf: none)."""
    if label is None or count < 10:
        return Verdict(False, "no IMU stream in the log: nothing to propagate", label or "-", 0.0, math.nan)
    rate = 1.0 / med if med > 0 else 0.0
    if med > params.imu_max_dt_s or rate < min_rate_hz:
        reason = (
            f"insufficient IMU rate: {label} arrives at {rate:.1f} Hz (median interval {med:.2f} s). "
            f"Inertial propagation needs at least {min_rate_hz:.0f} Hz, and the estimator integrates no "
            f"interval longer than imu_max_dt_s = {params.imu_max_dt_s:g} s: at this rate every interval "
            "is a time jump, the rotation between samples is unobserved, and any attitude shown would "
            "be the power-on alignment, not the flight. The estimator was not run; the autopilot's "
            "references and the input rates are reported. (Ground-station tlogs carry raw sensors at "
            "the telemetry stream rate, often 1-4 Hz: replay the on-board log, or raise the RAW_SENSORS "
            "stream rate to 50 Hz or more when recording.)"
        )
        return Verdict(False, reason, label, rate, med)
    return Verdict(True, "", label, rate, med)
