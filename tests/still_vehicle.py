"""A real estimator fed a still, level-ish vehicle at Canberra: the fixture several suites align on."""

from __future__ import annotations

from mav_ahrs import Estimator, EstimatorParams

PARAMS = EstimatorParams(latitude_deg=-35.36, longitude_deg=149.17, altitude_m=584.0)
DT_S = 0.005  # 200 Hz IMU; compass at 50 Hz, baro at 25 Hz


def still_estimator(seconds: float, output_every: int = 0) -> Estimator:
    """``seconds`` of constant samples; ``output_every`` > 0 asks for an output every that many IMU
    samples, as the service does (the validity timers run on the outputs)."""
    est = Estimator(PARAMS)
    for k in range(1, round(seconds / DT_S) + 1):
        t = k * DT_S
        est.push_imu(t, (0.001, -0.002, 0.0005), (0.1, -0.05, -9.79))
        if k % 4 == 0:
            est.push_mag(t, (0.23, 0.05, -0.53))
        if k % 8 == 0:
            est.push_baro(t, 94500.0)
        if output_every and k % output_every == 0:
            est.output()
    return est
