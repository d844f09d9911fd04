"""Low-cost MEMS IMU error model (MPU-6000 / ICM-20602 class).

Output model per sample k (integrating output: the input is the MEAN of the true quantity over
(t_{k-1}, t_k], so white noise is sigma = ND * sqrt(f_s) with ND read as the random-walk coefficient):

    y_k = sat(quant( M (x_k + vib_k) + b_k + n_k )),   b_k = b_on + b_gm(t_k) + c (T(t_k) - T_ref)

with M = I + diag(scale error) + off-diagonal misalignment (drawn once per seed), b_on a turn-on bias,
b_gm a first-order Gauss-Markov process and c a linear temperature coefficient (drawn per seed).

Default numbers (class values; datasheets: InvenSense PS-MPU-6000A-00 rev 3.4, TDK DS-000176 rev 1.0):
  gyro noise density 0.007 deg/s/rtHz   (MPU-6000 0.005, ICM-20602 0.004 typ; + board noise)
  gyro turn-on bias sigma 0.4 deg/s     (MPU-6000 initial ZRO +/-20 deg/s raw; residual after factory
                                          trim / a typical power-on spread)
  gyro GM bias sigma 0.01 deg/s, tau 200 s   (in-run bias instability of this class, Allan-plot order)
  gyro bias tempco sigma 0.01 deg/s/degC (MPU-6000 bound: +/-20 deg/s over -40..85 degC = 0.16/degC)
  accel noise density 200 ug/rtHz       (MPU-6000 400, ICM-20602 100 typ)
  accel turn-on bias sigma 30 mg        (MPU-6000 zero-g tolerance +/-50 mg XY, +/-80 mg Z)
  accel GM bias sigma 3 mg, tau 300 s
  accel bias tempco sigma 0.3 mg/degC   (MPU-6000 bound: +/-35 mg XY / +/-60 mg Z over 0..70 degC)
  scale-factor error sigma 0.3 %        (datasheet +/-3 % raw, +/-1 % ICM-20602: residual after cal)
  misalignment / cross-axis sigma 2 mrad (datasheet cross-axis +/-2 % raw: residual after cal)
  full scale +/-2000 deg/s and +/-16 g, 16-bit (LSB 0.061 deg/s, 0.488 mg)
  temperature sensor 1/340 degC LSB (MPU-6000), 0.02 degC noise
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from .common import gauss_markov, quantise, round_to, spawn_rngs

Array = NDArray[np.float64]

G0 = 9.80665  # standard gravity: unit conversion for mg and g ranges only
DEG = math.pi / 180.0


@dataclass(frozen=True)
class ImuConfig:
    gyro_range_dps: float = 2000.0  # deg/s full scale
    gyro_bits: int = 16  # ADC word length (0: no quantisation)
    gyro_noise_density_dps_rthz: float = 0.007  # deg/s/sqrt(Hz)
    gyro_turn_on_bias_sigma_dps: float = 0.4  # deg/s per axis, per power-on (seed)
    gyro_gm_sigma_dps: float = 0.01  # deg/s, Gauss-Markov in-run bias
    gyro_gm_tau_s: float = 200.0  # s
    gyro_bias_tempco_sigma_dps_per_c: float = 0.01  # deg/s/degC per axis
    gyro_scale_error_sigma: float = 0.003  # fraction
    gyro_misalignment_sigma_mrad: float = 2.0  # mrad, each off-diagonal term
    accel_range_g: float = 16.0  # g full scale
    accel_bits: int = 16
    accel_noise_density_ug_rthz: float = 200.0  # micro-g/sqrt(Hz)
    # mg per axis, per power-on (seed): the residual after the autopilot's six-position calibration
    # (ArduPilot's RAW_IMU is already calibrated); an uncalibrated ICM-20602 is +/-25 mg.
    accel_turn_on_bias_sigma_mg: float = 10.0
    accel_gm_sigma_mg: float = 3.0  # mg
    accel_gm_tau_s: float = 300.0  # s
    accel_bias_tempco_sigma_mg_per_c: float = 0.3  # mg/degC per axis
    accel_scale_error_sigma: float = 0.003  # fraction
    accel_misalignment_sigma_mrad: float = 2.0  # mrad
    temp_reference_c: float = 25.0  # degC where the tempco term is zero
    temperature_noise_c: float = 0.02  # degC RMS on the reported die temperature
    temperature_resolution_c: float = 1.0 / 340.0  # degC LSB (MPU-6000: 340 LSB/degC)
    # Bias shift with the motors running, at hover throttle, scaled by throttle / hover throttle
    # (vibration rectification, g-sensitivity, motor-current fields in the IMU): a real Pixhawk's
    # two IMUs (log171, 10 s means) differ by 0.03 m/s^2 on y and mostly 0.04 deg/s on x at rest, by
    # up to 0.2 m/s^2 and 0.3-1.2 deg/s in flight. Needs a [power] model (0: off).
    motor_accel_bias_mg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    motor_gyro_bias_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # 0: integrating output (interval mean). > 0: the autopilot's 2nd-order low-pass at this cutoff
    # (ArduCopter INS_GYRO_FILTER / INS_ACCEL_FILTER default 20 Hz) run at the truth rate, then
    # point-sampled at the output rate, as ArduPilot's RAW_IMU is (vibration above Nyquist aliases).
    lpf_hz: float = 0.0
    # Where the IMU sits relative to the centre of rotation, body FRD (m): it then senses
    # dw/dt x r + w x (w x r) on top of the vehicle's specific force. A flight controller on top of
    # a frame sits a few cm off. With log171's +-25 deg pitch swings (2.7 rad/s peaks, about 1 Hz),
    # 5 cm gives up to 0.36 m/s^2 of w^2 r (0.18 on average: it does not cancel) and up to 0.85 m/s^2
    # of dw/dt r.
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


def lever_arm_specific_force(rate_rad_s: Array, rate_hz: float, lever_arm_m: tuple[float, ...]) -> Array:
    """(N, 3) specific force an IMU at ``lever_arm_m`` from the centre of rotation adds, from the body
    rate sampled at ``rate_hz``: tangential dw/dt x r plus centripetal w x (w x r)."""
    r = np.asarray(lever_arm_m, dtype=float)
    w_dot = np.gradient(rate_rad_s, 1.0 / rate_hz, axis=0) if len(rate_rad_s) > 2 else 0.0 * rate_rad_s
    out: Array = np.cross(w_dot, r) + np.cross(rate_rad_s, np.cross(rate_rad_s, r))
    return out


def ideal_imu_config(cfg: ImuConfig) -> ImuConfig:
    """Same ranges, every error switched off (saturation kept, no quantisation)."""
    return replace(
        cfg,
        gyro_bits=0,
        gyro_noise_density_dps_rthz=0.0,
        gyro_turn_on_bias_sigma_dps=0.0,
        gyro_gm_sigma_dps=0.0,
        gyro_bias_tempco_sigma_dps_per_c=0.0,
        gyro_scale_error_sigma=0.0,
        gyro_misalignment_sigma_mrad=0.0,
        accel_bits=0,
        accel_noise_density_ug_rthz=0.0,
        accel_turn_on_bias_sigma_mg=0.0,
        accel_gm_sigma_mg=0.0,
        accel_bias_tempco_sigma_mg_per_c=0.0,
        accel_scale_error_sigma=0.0,
        accel_misalignment_sigma_mrad=0.0,
        temperature_noise_c=0.0,
        temperature_resolution_c=0.0,
        motor_accel_bias_mg=(0.0, 0.0, 0.0),
        motor_gyro_bias_dps=(0.0, 0.0, 0.0),
        lpf_hz=0.0,
        lever_arm_m=(0.0, 0.0, 0.0),
    )


@dataclass(frozen=True)
class ImuErrors:
    """Per-seed draws (SI units)."""

    gyro_turn_on_bias_rad_s: Array
    accel_turn_on_bias_m_s2: Array
    gyro_matrix: Array  # M_g = I + scale + misalignment
    accel_matrix: Array
    gyro_tempco_rad_s_per_c: Array
    accel_tempco_m_s2_per_c: Array


def _sensor_matrix(rng: np.random.Generator, sf_sigma: float, mis_sigma_rad: float) -> Array:
    m = np.eye(3) + np.diag(rng.normal(0.0, 1.0, 3) * sf_sigma)
    off = rng.normal(0.0, 1.0, (3, 3)) * mis_sigma_rad
    np.fill_diagonal(off, 0.0)
    return m + off


def draw_imu_errors(cfg: ImuConfig, rng: np.random.Generator) -> ImuErrors:
    """Draw the constant per-power-on errors (fixed number of draws whatever the config)."""
    mg = 1e-3 * G0
    return ImuErrors(
        gyro_turn_on_bias_rad_s=rng.normal(0.0, 1.0, 3) * cfg.gyro_turn_on_bias_sigma_dps * DEG,
        accel_turn_on_bias_m_s2=rng.normal(0.0, 1.0, 3) * cfg.accel_turn_on_bias_sigma_mg * mg,
        gyro_matrix=_sensor_matrix(rng, cfg.gyro_scale_error_sigma, cfg.gyro_misalignment_sigma_mrad * 1e-3),
        accel_matrix=_sensor_matrix(
            rng, cfg.accel_scale_error_sigma, cfg.accel_misalignment_sigma_mrad * 1e-3
        ),
        gyro_tempco_rad_s_per_c=rng.normal(0.0, 1.0, 3) * cfg.gyro_bias_tempco_sigma_dps_per_c * DEG,
        accel_tempco_m_s2_per_c=rng.normal(0.0, 1.0, 3) * cfg.accel_bias_tempco_sigma_mg_per_c * mg,
    )


@dataclass(frozen=True)
class ImuOutput:
    gyro_rad_s: Array
    accel_m_s2: Array
    temperature_c: Array
    gyro_bias_rad_s: Array
    accel_bias_m_s2: Array


def simulate_imu(
    cfg: ImuConfig,
    err: ImuErrors,
    rate_hz: float,
    gyro_true: Array,
    accel_true: Array,
    temp_c: Array,
    seq: np.random.SeedSequence,
    extra_gyro_bias_rad_s: Array | None = None,
    throttle_rel: Array | None = None,
) -> ImuOutput:
    """Apply the error model to interval-mean truth (N, 3). ``seq`` feeds the time series only;
    one child stream per quantity so each series is independent of the others' settings."""
    n = len(gyro_true)
    dt = 1.0 / rate_hz
    r_gm_g, r_gm_a, r_n_g, r_n_a, r_t = spawn_rngs(seq, 5)
    mg = 1e-3 * G0
    dtemp = (temp_c - cfg.temp_reference_c)[:, None]
    b_g = (
        err.gyro_turn_on_bias_rad_s
        + gauss_markov(r_gm_g, n, dt, cfg.gyro_gm_sigma_dps * DEG, cfg.gyro_gm_tau_s)
        + dtemp * err.gyro_tempco_rad_s_per_c
    )
    if extra_gyro_bias_rad_s is not None:  # e.g. ArduPilot SITL's drift ramp
        b_g = b_g + extra_gyro_bias_rad_s
    b_a = (
        err.accel_turn_on_bias_m_s2
        + gauss_markov(r_gm_a, n, dt, cfg.accel_gm_sigma_mg * mg, cfg.accel_gm_tau_s)
        + dtemp * err.accel_tempco_m_s2_per_c
    )
    if throttle_rel is not None:  # (N,) throttle / hover throttle, 0 with the motors stopped
        b_g = b_g + throttle_rel[:, None] * (np.asarray(cfg.motor_gyro_bias_dps) * DEG)
        b_a = b_a + throttle_rel[:, None] * (np.asarray(cfg.motor_accel_bias_mg) * mg)
    sig_g = cfg.gyro_noise_density_dps_rthz * DEG * math.sqrt(rate_hz)
    sig_a = cfg.accel_noise_density_ug_rthz * 1e-6 * G0 * math.sqrt(rate_hz)
    gyro = gyro_true @ err.gyro_matrix.T + b_g + r_n_g.standard_normal((n, 3)) * sig_g
    accel = accel_true @ err.accel_matrix.T + b_a + r_n_a.standard_normal((n, 3)) * sig_a
    gyro = quantise(gyro, cfg.gyro_range_dps * DEG, cfg.gyro_bits)
    accel = quantise(accel, cfg.accel_range_g * G0, cfg.accel_bits)
    t_out = round_to(temp_c + r_t.standard_normal(n) * cfg.temperature_noise_c, cfg.temperature_resolution_c)
    return ImuOutput(gyro, accel, t_out, b_g, b_a)
