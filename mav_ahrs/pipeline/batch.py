"""Run whole arrays through the sample pipeline the live service and the replay use (mag and baro
optional): the streams in timestamp order, the solution after every IMU sample."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray, quat_to_euler_array
from mav_ahrs.io.samples import AirspeedSample, BaroSample, GnssSample, ImuSample, MagSample
from mav_ahrs.pipeline.path import SamplePipeline

_IMU, _MAG, _BARO, _GNSS = 2, 0, 1, 3  # at equal timestamps mag and baro go first, so the IMU step sees them


@dataclass(frozen=True)
class BatchResult:
    """Per-IMU-sample outputs, aligned with the input IMU timestamps."""

    t_s: FloatArray
    quat_wxyz: FloatArray  # (N, 4)
    euler_rad: FloatArray  # (N, 3)
    altitude_amsl_m: FloatArray  # MSL (GNSS-datumed where a fix came)
    pressure_altitude_m: FloatArray  # the baro-inertial height
    altitude_relative_m: FloatArray
    climb_rate_m_s: FloatArray
    sigma_rpy_rad: FloatArray  # (N, 3)
    sigma_altitude_m: FloatArray
    gyro_bias_rad_s: FloatArray  # (N, 3)
    accel_bias_m_s2: FloatArray  # (N, 3)
    mag_bias_gauss: FloatArray  # (N, 3)
    flags: np.ndarray  # (N,) int64 HealthFlags values
    accepted: np.ndarray  # (N,) bool: IMU sample accepted
    counters: dict[str, int]


def _time_order(
    imu_t: FloatArray, mag_t: FloatArray | None, baro_t: FloatArray | None, gnss_t: FloatArray | None = None
) -> tuple[list[int], list[int]]:
    """(kind, index) of every sample in timestamp order; at equal times mag and baro first."""
    times = [imu_t]
    kinds = [np.full(imu_t.size, _IMU)]
    index = [np.arange(imu_t.size)]
    for t, kind in ((mag_t, _MAG), (baro_t, _BARO), (gnss_t, _GNSS)):
        if t is not None:
            times.append(t)
            kinds.append(np.full(t.size, kind))
            index.append(np.arange(t.size))
    all_t = np.concatenate(times)
    all_k = np.concatenate(kinds)
    all_i = np.concatenate(index)
    # NaN timestamps sort last; the estimator rejects them.
    order = np.lexsort((all_k, np.nan_to_num(all_t, nan=np.inf)))
    return all_k[order].tolist(), all_i[order].tolist()


def run_batch(
    params: EstimatorParams | None,
    imu_t_s: FloatArray,
    gyro_rad_s: FloatArray,
    accel_m_s2: FloatArray,
    mag_t_s: FloatArray | None = None,
    mag: FloatArray | None = None,
    baro_t_s: FloatArray | None = None,
    pressure_pa: FloatArray | None = None,
    estimator: Estimator | None = None,
    on_sample: Callable[[int, EstimatorOutput], None] | None = None,
    gnss: Sequence[GnssSample | AirspeedSample] = (),
    armed_from_s: float | None = None,
) -> BatchResult:
    """Feed the streams in timestamp order and record the solution after every IMU sample.

    ``on_sample(i, output)`` is called after IMU sample i (a live view hooks in here).
    ``gnss``: fixes (and airspeeds) to merge in, in time order; ``armed_from_s``: the vehicle is
    disarmed before, armed after (as its HEARTBEAT would say).
    """
    est = estimator if estimator is not None else Estimator(params)
    pipe = SamplePipeline(est)  # no calibration, taps, site learning or output clock: every sample
    imu_t = np.asarray(imu_t_s, dtype=float)
    n = imu_t.size
    mag_t = np.asarray(mag_t_s, dtype=float) if mag_t_s is not None and mag is not None else None
    baro_t = np.asarray(baro_t_s, dtype=float) if baro_t_s is not None and pressure_pa is not None else None
    gnss_t = np.array([g.t_s for g in gnss], dtype=float) if gnss else None
    kinds, indices = _time_order(imu_t, mag_t, baro_t, gnss_t)
    armed = None
    if armed_from_s is not None:
        armed = False
        est.set_armed(False)
    gyro = np.asarray(gyro_rad_s, dtype=float).tolist()
    accel = np.asarray(accel_m_s2, dtype=float).tolist()
    mag_list = np.asarray(mag, dtype=float).tolist() if mag_t is not None else []
    pressure = np.asarray(pressure_pa, dtype=float).tolist() if baro_t is not None else []
    mag_tl = mag_t.tolist() if mag_t is not None else []
    baro_tl = baro_t.tolist() if baro_t is not None else []
    imu_tl = imu_t.tolist()
    rows = _Rows(n)
    for kind, i in zip(kinds, indices, strict=True):
        if kind == _IMU:
            if armed is False and armed_from_s is not None and imu_tl[i] >= armed_from_s:
                armed = True
                est.set_armed(True)
            accepted = pipe.push_imu(ImuSample(imu_tl[i], tuple(gyro[i]), tuple(accel[i])))
            out = est.output(with_aid_status=False)
            rows.put(i, out, accepted)
            if on_sample is not None:
                on_sample(i, out)
        elif kind == _MAG:
            pipe.push_mag(MagSample(mag_tl[i], tuple(mag_list[i])))
        elif kind == _GNSS:
            pipe.push(gnss[i])
        else:
            pipe.push_baro(BaroSample(baro_tl[i], pressure[i]))
    return rows.result(imu_t, est.counters)


class _Rows:
    """The per-IMU-sample solution arrays."""

    def __init__(self, n: int) -> None:
        self.quat = np.zeros((n, 4))
        self.alt = np.zeros(n)
        self.alt_rel = np.zeros(n)
        self.alt_pressure = np.zeros(n)
        self.climb = np.zeros(n)
        self.sig = np.zeros((n, 3))
        self.sig_alt = np.zeros(n)
        self.bg = np.zeros((n, 3))
        self.ba = np.zeros((n, 3))
        self.bm = np.zeros((n, 3))
        self.flags = np.zeros(n, dtype=np.int64)
        self.accepted = np.zeros(n, dtype=bool)

    def put(self, i: int, out: EstimatorOutput, accepted: bool) -> None:
        self.accepted[i] = accepted
        self.quat[i] = out.quaternion_wxyz
        self.alt[i] = out.altitude_amsl_m
        self.alt_rel[i] = out.altitude_relative_m
        self.alt_pressure[i] = out.pressure_altitude_m
        self.climb[i] = out.climb_rate_m_s
        self.sig[i] = (out.sigma_roll_rad, out.sigma_pitch_rad, out.sigma_yaw_rad)
        self.sig_alt[i] = out.sigma_altitude_m
        self.bg[i] = out.gyro_bias_rad_s
        self.ba[i] = out.accel_bias_m_s2
        self.bm[i] = out.mag_bias_gauss
        self.flags[i] = int(out.flags)

    def result(self, imu_t: FloatArray, counters: dict[str, int]) -> BatchResult:
        return BatchResult(
            t_s=imu_t,
            quat_wxyz=self.quat,
            euler_rad=quat_to_euler_array(self.quat),
            altitude_amsl_m=self.alt,
            pressure_altitude_m=self.alt_pressure,
            altitude_relative_m=self.alt_rel,
            climb_rate_m_s=self.climb,
            sigma_rpy_rad=self.sig,
            sigma_altitude_m=self.sig_alt,
            gyro_bias_rad_s=self.bg,
            accel_bias_m_s2=self.ba,
            mag_bias_gauss=self.bm,
            flags=self.flags,
            accepted=self.accepted,
            counters=counters,
        )
