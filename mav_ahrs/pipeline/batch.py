"""Run whole arrays through the sample pipeline the live service and the replay use (mag and baro
optional): the streams in timestamp order, the solution after every IMU sample."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray, quat_to_euler_array
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample
from mav_ahrs.pipeline.path import SamplePipeline

_IMU, _MAG, _BARO = 2, 0, 1  # at equal timestamps mag and baro go first, so the IMU step sees them


@dataclass(frozen=True)
class BatchResult:
    """Per-IMU-sample outputs, aligned with the input IMU timestamps."""

    t_s: FloatArray
    quat_wxyz: FloatArray  # (N, 4)
    euler_rad: FloatArray  # (N, 3)
    altitude_amsl_m: FloatArray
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
) -> BatchResult:
    """Feed the streams in timestamp order and record the solution after every IMU sample.

    ``on_sample(i, output)`` is called after IMU sample i (a live view hooks in here).
    """
    est = estimator if estimator is not None else Estimator(params)
    pipe = SamplePipeline(est)  # no calibration, taps, site learning or output clock: every sample
    imu_t = np.asarray(imu_t_s, dtype=float)
    n = imu_t.size
    times = [imu_t]
    kinds = [np.full(n, _IMU)]
    index = [np.arange(n)]
    if mag_t_s is not None and mag is not None:
        mt = np.asarray(mag_t_s, dtype=float)
        times.append(mt)
        kinds.append(np.full(mt.size, _MAG))
        index.append(np.arange(mt.size))
    if baro_t_s is not None and pressure_pa is not None:
        bt = np.asarray(baro_t_s, dtype=float)
        times.append(bt)
        kinds.append(np.full(bt.size, _BARO))
        index.append(np.arange(bt.size))
    all_t = np.concatenate(times)
    all_k = np.concatenate(kinds)
    all_i = np.concatenate(index)
    # NaN timestamps sort last; the estimator rejects them.
    order = np.lexsort((all_k, np.nan_to_num(all_t, nan=np.inf)))

    gyro = np.asarray(gyro_rad_s, dtype=float).tolist()
    accel = np.asarray(accel_m_s2, dtype=float).tolist()
    mag_list = np.asarray(mag, dtype=float).tolist() if mag is not None else []
    pressure = np.asarray(pressure_pa, dtype=float).tolist() if pressure_pa is not None else []
    mag_t = times[1].tolist() if mag is not None and mag_t_s is not None else []
    baro_t = np.asarray(baro_t_s, dtype=float).tolist() if baro_t_s is not None else []
    imu_tl = imu_t.tolist()

    quat = np.zeros((n, 4))
    alt = np.zeros(n)
    alt_rel = np.zeros(n)
    climb = np.zeros(n)
    sig = np.zeros((n, 3))
    sig_alt = np.zeros(n)
    bg = np.zeros((n, 3))
    ba = np.zeros((n, 3))
    bm = np.zeros((n, 3))
    flags = np.zeros(n, dtype=np.int64)
    accepted = np.zeros(n, dtype=bool)
    for j in order.tolist():
        kind = all_k[j]
        i = int(all_i[j])
        if kind == _IMU:
            accepted[i] = pipe.push_imu(ImuSample(imu_tl[i], tuple(gyro[i]), tuple(accel[i])))
            out = est.output(with_aid_status=False)
            quat[i] = out.quaternion_wxyz
            alt[i] = out.altitude_amsl_m
            alt_rel[i] = out.altitude_relative_m
            climb[i] = out.climb_rate_m_s
            sig[i] = (out.sigma_roll_rad, out.sigma_pitch_rad, out.sigma_yaw_rad)
            sig_alt[i] = out.sigma_altitude_m
            bg[i] = out.gyro_bias_rad_s
            ba[i] = out.accel_bias_m_s2
            bm[i] = out.mag_bias_gauss
            flags[i] = int(out.flags)
            if on_sample is not None:
                on_sample(i, out)
        elif kind == _MAG:
            pipe.push_mag(MagSample(mag_t[i], tuple(mag_list[i])))
        else:
            pipe.push_baro(BaroSample(baro_t[i], pressure[i]))
    return BatchResult(
        t_s=imu_t,
        quat_wxyz=quat,
        euler_rad=quat_to_euler_array(quat),
        altitude_amsl_m=alt,
        altitude_relative_m=alt_rel,
        climb_rate_m_s=climb,
        sigma_rpy_rad=sig,
        sigma_altitude_m=sig_alt,
        gyro_bias_rad_s=bg,
        accel_bias_m_s2=ba,
        mag_bias_gauss=bm,
        flags=flags,
        accepted=accepted,
        counters=est.counters,
    )
