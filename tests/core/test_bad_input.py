"""Property tests: whatever arrives (NaN, inf, absurd values, time going backwards, zero intervals),
the estimator never raises, never outputs NaN, and counts and flags what it rejected."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from still_vehicle import PARAMS, still_estimator

from mav_ahrs import Estimator, HealthFlags

weird_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e6, 1e6),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324]),
)
sane_gyro = st.floats(-0.5, 0.5)
sane_accel = st.floats(-12.0, 12.0)


def _align() -> Estimator:
    est = still_estimator(3.0)
    assert est.aligned
    return est


_ALIGNED = _align().get_state()


def aligned_estimator() -> Estimator:
    est = Estimator(PARAMS)
    est.set_state(_ALIGNED)
    return est


def assert_finite_output(est: Estimator) -> None:
    out = est.output()
    values = (
        *out.quaternion_wxyz,
        *out.euler_rad,
        out.altitude_amsl_m,
        out.climb_rate_m_s,
        out.sigma_roll_rad,
        out.sigma_pitch_rad,
        out.sigma_yaw_rad,
        out.sigma_altitude_m,
        *out.gyro_bias_rad_s,
        *out.accel_bias_m_s2,
        *out.mag_bias_gauss,
    )
    assert all(math.isfinite(v) for v in values), values
    assert abs(math.fsum(c * c for c in out.quaternion_wxyz) - 1.0) < 1e-9


event = st.one_of(
    st.tuples(
        st.just("imu"),
        st.floats(-0.02, 0.05),
        st.tuples(weird_float, sane_gyro, sane_gyro),
        st.tuples(sane_accel, sane_accel, weird_float),
    ),
    st.tuples(
        st.just("imu_ok"),
        st.floats(-0.001, 0.03),
        st.tuples(sane_gyro, sane_gyro, sane_gyro),
        st.tuples(sane_accel, sane_accel, sane_accel),
    ),
    st.tuples(
        st.just("mag"),
        st.floats(-0.05, 0.05),
        st.tuples(weird_float, weird_float, weird_float),
        st.just(None),
    ),
    st.tuples(st.just("baro"), st.floats(-0.05, 0.05), weird_float, st.just(None)),
    st.tuples(
        st.just("bad_time"),
        st.sampled_from([math.nan, math.inf, -math.inf, -1e9]),
        st.just(None),
        st.just(None),
    ),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(event, min_size=1, max_size=60))
def test_any_input_sequence_never_crashes_or_outputs_nan(events: list[tuple]) -> None:
    est = aligned_estimator()
    t = 3.0
    rejected_before = sum(v for k, v in est.counters.items() if "rejected" in k or "time_resets" in k)
    rejections = 0
    for kind, dt_or_t, a, b in events:
        if kind == "bad_time":
            ok = est.push_imu(dt_or_t, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8))
            assert not ok
            rejections += 1
            continue
        t += dt_or_t
        if kind in ("imu", "imu_ok"):
            est.push_imu(t, a, b)
        elif kind == "mag":
            est.push_mag(t, a)
        else:
            est.push_baro(t, a)
        assert_finite_output(est)
    rejected_after = sum(v for k, v in est.counters.items() if "rejected" in k or "time_resets" in k)
    assert rejected_after - rejected_before >= rejections


def test_each_bad_value_has_its_own_counter_and_flag() -> None:
    est = aligned_estimator()
    t = 3.0
    assert not est.push_imu(t + 0.005, (math.nan, 0.0, 0.0), (0.0, 0.0, -9.8))
    assert est.counters["imu_rejected_nonfinite"] == 1
    assert not est.push_imu(t + 0.005, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8e6))
    assert est.counters["imu_rejected_range"] == 1
    assert not est.push_mag(t + 0.005, (math.inf, 0.0, 0.0))
    assert est.counters["mag_rejected_nonfinite"] == 1
    assert not est.push_mag(t + 0.005, (50.0, 0.0, 0.0))
    assert est.counters["mag_rejected_range"] == 1
    assert not est.push_baro(t + 0.005, -5.0)
    assert est.counters["baro_rejected_range"] == 1
    assert not est.push_baro(t + 0.005, math.nan)
    assert est.counters["baro_rejected_nonfinite"] == 1
    assert not est.push_imu("soon", (0.0, 0.0, 0.0), (0.0, 0.0, -9.8))  # type: ignore[arg-type]
    assert est.output().flags & HealthFlags.BAD_INPUT
    # Clipping is used but flagged.
    assert est.push_imu(t + 0.01, (0.0, 0.0, math.radians(2000.0)), (0.0, 0.0, -9.8))
    assert est.counters["imu_clipped"] == 1
    assert est.output().flags & HealthFlags.IMU_CLIPPING
    assert_finite_output(est)
