"""The service's taps on the sample path (mav_ahrs/pipeline: Taps): the BIT and the self-test judge
the raw sample (saturation is a property of the sensor's output), the compass calibration fits raw,
uncorrected readings, the wall clock notes the IMU's arrival; after an accepted IMU sample, power-on
may end. The estimator gets the sample calibrated, from the pipeline."""

from __future__ import annotations

from mav_ahrs.health.bit import BitMonitor
from mav_ahrs.health.selftest import SelfTest
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample
from mav_ahrs.pipeline import Taps
from mav_ahrs.service.health import Liveness
from mav_ahrs.service.magcal import MagCalLink
from mav_ahrs.service.modes import ModeControl


def service_taps(
    liveness: Liveness, bit: BitMonitor, selftest: SelfTest, magcal: MagCalLink, modes: ModeControl
) -> Taps:
    def imu(sample: ImuSample) -> None:
        liveness.imu_seen()
        bit.imu(sample)
        if selftest.collecting:
            selftest.imu(sample)

    def mag(sample: MagSample) -> None:
        magcal.raw_sample(sample)  # the compass calibration fits raw, uncorrected readings
        bit.mag(sample)
        if selftest.collecting:
            selftest.mag(sample)

    def baro(sample: BaroSample) -> None:
        bit.baro(sample)
        if selftest.collecting:
            selftest.baro(sample)

    return Taps(imu=imu, mag=mag, baro=baro, imu_accepted=modes.imu_accepted)
