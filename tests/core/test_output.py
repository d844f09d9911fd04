"""EstimatorOutput as Estimator.output() builds it (positionally, through the slots: make_output):
every field what its name says, the object as immutable as the dataclass promises."""

from __future__ import annotations

import dataclasses
import math

import pytest

from mav_ahrs import Estimator, EstimatorOutput, HealthFlags
from mav_ahrs.core.estimator_state import make_output
from mav_ahrs.core.rotation import quat_to_euler
from mav_ahrs.core.state import POS_D, VEL_D
from mav_ahrs.replay.sitl_eval import params_for_site
from sitl import simulate


def _flown(seconds: float = 20.0) -> Estimator:
    run = simulate("maneuver", seed=3, duration_s=seconds)
    est = Estimator(params_for_site(run))
    events = sorted(
        [(t, 2, i) for i, t in enumerate(run.imu.t_s)]
        + [(t, 0, i) for i, t in enumerate(run.mag.t_s)]
        + [(t, 1, i) for i, t in enumerate(run.baro.t_s)]
    )
    for t, kind, i in events:
        if kind == 2:
            est.push_imu(t, run.imu.gyro_rad_s[i], run.imu.accel_m_s2[i])
        elif kind == 0:
            est.push_mag(t, run.mag.field_gauss[i])
        else:
            est.push_baro(t, run.baro.pressure_pa[i])
    assert est.aligned
    return est


def test_every_output_field_is_what_its_name_says() -> None:
    est = _flown()
    s = est._s
    x = s.nominal
    out = est.output()
    assert out.time_s == s.imu_time_s
    assert out.quaternion_wxyz == x.quat_wxyz
    assert out.euler_rad == quat_to_euler(x.quat_wxyz)
    assert out.angular_rate_rad_s == s.last_rate_rad_s
    assert out.altitude_amsl_m == x.height_m  # no GNSS in this flight: no datum (test_amsl_datum)
    assert out.pressure_altitude_m == x.height_m
    assert out.altitude_relative_m == x.height_m - s.power_on_height_m
    assert out.climb_rate_m_s == -x.velocity_ned_m_s[2]
    assert out.velocity_ned_m_s == x.velocity_ned_m_s
    assert out.gyro_bias_rad_s == x.gyro_bias_rad_s
    assert out.accel_bias_m_s2 == x.accel_bias_m_s2
    assert out.mag_bias_gauss == x.mag_bias_gauss
    assert (out.sigma_roll_rad, out.sigma_pitch_rad, out.sigma_yaw_rad) == est._sigmas()
    cov = est.covariance
    assert out.sigma_altitude_m == math.sqrt(cov[POS_D, POS_D])
    assert out.sigma_climb_rate_m_s == math.sqrt(cov[VEL_D, VEL_D])
    assert isinstance(out.flags, HealthFlags) and out.attitude_valid
    assert set(out.aid_status) >= {"gravity", "mag_heading", "baro_height"}
    assert est.output(with_aid_status=False).aid_status == {}


def test_make_output_builds_the_same_immutable_object_the_dataclass_does() -> None:
    out = _flown(8.0).output()
    values = [getattr(out, f.name) for f in dataclasses.fields(EstimatorOutput)]
    made = make_output(*values)
    assert type(made) is EstimatorOutput
    assert made == out == EstimatorOutput(*values)
    with pytest.raises(dataclasses.FrozenInstanceError):
        made.time_s = 0.0  # type: ignore[misc]
    with pytest.raises(TypeError, match="fields"):
        make_output(*values[:-1])


def test_flags_are_health_flags_equal_to_their_value() -> None:
    est = _flown(8.0)
    a, b = est.output().flags, est.output().flags
    assert a == b and HealthFlags(int(a)) == a and isinstance(a, HealthFlags)
    assert HealthFlags.ATTITUDE_VALID in a
