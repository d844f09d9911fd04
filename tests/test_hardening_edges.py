"""Issue 9, the edges: wire encoders under extreme values (property test, decoded back with pymavlink),
config bounds, start-up errors as one line, the factory key from a file or the environment, and
replay of a file that is not a regular file.

The CLI cases run the real ``mav-ahrs`` console script in a subprocess and check its exit status and
that stderr is exactly one line with no traceback.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
from typing import Any

from conftest import MAV_AHRS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs import Estimator, EstimatorParams, HealthFlags
from mav_ahrs.io.mavlink_out import NonFiniteOutput, OutputEncoder, wire_times

# ---------------------------------------------------------------------------------------- encoders
PARAMS = EstimatorParams(latitude_deg=-35.36, longitude_deg=149.17, altitude_m=584.0)
_FLT_MAX = 3.4028234663852886e38


def _aligned() -> Any:
    est = Estimator(PARAMS)
    for k in range(1, 801):
        t = k * 0.005
        est.push_imu(t, (0.001, -0.002, 0.0005), (0.1, -0.05, -9.79))
        if k % 4 == 0:
            est.push_mag(t, (0.23, 0.05, -0.53))
        if k % 8 == 0:
            est.push_baro(t, 94500.0)
    return est.output()


ALIGNED = _aligned()
EXTREMES = [
    math.nan, math.inf, -math.inf, 0.0, -0.0, 1e39, -1e39, _FLT_MAX, 5e-324, 2.0**64, -(2.0**64),
    float(2**64 - 1), 1e308, -1.0, 32767.0, 32768.0, -32769.0, 65536.0, 2.0**31, 2.0**32,
]  # fmt: skip
floats = st.one_of(st.sampled_from(EXTREMES), st.floats(allow_nan=True, allow_infinity=True))
ints = st.one_of(
    st.sampled_from([0, -1, 255, 256, 65535, 65536, 2**31, 2**32, 2**63, 2**64 - 1, 2**64, -(2**64), 10**30]),
    st.integers(),
)
numbers = st.one_of(ints, floats)


def _finite32(v: float) -> bool:
    return math.isfinite(v) and abs(v) <= _FLT_MAX


def _decoded_and_finite(data: bytes) -> Any:
    """Parse the frame back with a plain pymavlink receiver; every float field must be finite."""
    msgs = mavlink2.MAVLink(None).parse_buffer(data)
    assert msgs is not None and len(msgs) == 1, data
    msg = msgs[0]
    assert msg.get_type() != "BAD_DATA"
    for name in msg.get_fieldnames():
        value = getattr(msg, name)
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, float):
                assert math.isfinite(v), (msg.get_type(), name, v)
    return msg


def _call_all(enc: OutputEncoder, out: Any, ints_: list[Any], fl: list[float]) -> list[tuple[str, Any]]:
    """Every encoder method with hostile arguments: (name, bytes or the NonFiniteOutput refusal)."""
    calls = {
        "HEARTBEAT": lambda: enc.heartbeat(ints_[0], ints_[1]),
        "ATTITUDE_QUATERNION": lambda: enc.attitude_quaternion(out, ints_[2]),
        "ATTITUDE": lambda: enc.attitude(out, ints_[3]),
        "ALTITUDE": lambda: enc.altitude(out, ints_[4]),
        "SYS_STATUS": lambda: enc.sys_status(out, ints_[5], ints_[6], ints_[7], ints_[8]),
        "ESTIMATOR_STATUS": lambda: enc.estimator_status(out, ints_[9], ints_[10], ints_[11], fl[0]),
        "STATUSTEXT": lambda: enc.statustext(ints_[12], "\ud800 lone surrogate" + "é" * 40),
        "COMMAND_ACK": lambda: enc.command_ack(ints_[13], ints_[14], ints_[15], ints_[16]),
        "MAG_CAL_PROGRESS": lambda: enc.mag_cal_progress(
            ints_[0], ints_[1], ints_[2], ints_[3], ints_[4], bytes(3), (fl[1], fl[2], fl[3])
        ),
        "MAG_CAL_REPORT": lambda: enc.mag_cal_report(
            ints_[5], ints_[6], ints_[7], True,
            dict(zip(
                ("fitness", "ofs_x", "ofs_y", "ofs_z", "diag_x", "diag_y", "diag_z", "offdiag_x",
                 "offdiag_y", "offdiag_z", "scale_factor"),
                fl[4:15], strict=True,
            )),
        ),
    }  # fmt: skip
    results = []
    for name, call in calls.items():
        try:
            results.append((name, call()))
        except NonFiniteOutput as e:
            results.append((name, e))
    return results


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    ints_=st.lists(numbers, min_size=17, max_size=17),
    fl=st.lists(floats, min_size=15, max_size=15),
    quat=st.lists(floats, min_size=4, max_size=4),
    vec=st.lists(floats, min_size=6, max_size=6),
    alt=st.lists(floats, min_size=3, max_size=3),
    ratio=floats,
    flag_bits=st.integers(min_value=0, max_value=2**20),
)
def test_every_encoder_survives_extreme_values_and_puts_nothing_non_finite_on_the_wire(
    ints_: list[Any], fl: list[float], quat: list[float], vec: list[float], alt: list[float],
    ratio: float, flag_bits: int,
) -> None:  # fmt: skip
    # GIVEN an output with hostile floats everywhere and hostile integer arguments
    status = dict(ALIGNED.aid_status)
    status["mag_heading"] = dataclasses.replace(status["mag_heading"], test_ratio=ratio)
    out = dataclasses.replace(
        ALIGNED,
        time_s=fl[0],
        quaternion_wxyz=tuple(quat),
        euler_rad=tuple(vec[:3]),
        angular_rate_rad_s=tuple(vec[3:]),
        altitude_amsl_m=alt[0],
        altitude_relative_m=alt[1],
        sigma_altitude_m=alt[2],
        flags=HealthFlags(flag_bits & sum(HealthFlags)),
        aid_status=status,
    )
    enc = OutputEncoder(1)
    # WHEN every encoder is called: THEN none raises anything but the documented refusal
    results = _call_all(enc, out, ints_, fl)
    refused = {name for name, r in results if isinstance(r, NonFiniteOutput)}
    # AND each refusal is counted, and only a message with a non-finite required float is refused
    assert enc.refused == dict.fromkeys(refused, 1)
    assert refused <= {"ATTITUDE_QUATERNION", "ATTITUDE", "ALTITUDE", "ESTIMATOR_STATUS", "MAG_CAL_REPORT"}
    if all(_finite32(v) for v in (*quat, *vec[3:])):
        assert "ATTITUDE_QUATERNION" not in refused
    if all(_finite32(v) for v in alt[:2]):
        assert "ALTITUDE" not in refused
    # AND every frame sent decodes back with finite floats and integers in range
    for name, r in results:
        if isinstance(r, bytes):
            msg = _decoded_and_finite(r)
            assert msg.get_type() == name
            if name == "STATUSTEXT":
                assert 0 <= msg.severity <= 7


def test_the_issue_packet_time_2_64_minus_1_us_is_clamped_not_raised() -> None:
    # GIVEN the RAW_IMU stamp 2^64-1 us as the service sees it: seconds as a float, back to us
    t_s = (2**64 - 1) * 1e-6
    t_us = int(t_s * 1e6)
    assert t_us >= 2**64  # the rounding that used to raise ValueError in the health task
    enc = OutputEncoder(1)
    # THEN ESTIMATOR_STATUS and ALTITUDE go out with the largest uint64, and wire_times agrees
    for data in (enc.estimator_status(ALIGNED, t_us), enc.altitude(ALIGNED, t_us)):
        assert _decoded_and_finite(data).time_usec == 2**64 - 1
    assert wire_times(t_s)[1] == 2**64 - 1
    assert wire_times(math.nan) == (0, 0) and wire_times(-5.0) == (0, 0)
    assert wire_times(math.inf) == (0xFFFFFFFF, 2**64 - 1)
    assert wire_times(4294967.296) == (0, 4294967296000)  # time_boot_ms wraps like a uint32
    # AND negative or NaN stamps are sent as 0, never raised
    assert _decoded_and_finite(enc.altitude(ALIGNED, -1)).time_usec == 0
    assert _decoded_and_finite(enc.attitude(ALIGNED, math.nan)).time_boot_ms == 0  # type: ignore[arg-type]


def test_mag_cal_progress_direction_is_a_display_hint_sent_as_zero_when_not_finite() -> None:
    msg = _decoded_and_finite(
        OutputEncoder(1).mag_cal_progress(0, 1, 2, 1, 250, bytes([0x1FF % 256] * 12), (math.nan, 1e39, 0.5))
    )
    assert (msg.direction_x, msg.direction_y, msg.direction_z) == (0.0, 0.0, 0.5)
    assert msg.completion_pct == 100


# ------------------------------------------------------------------------------------ CLI helpers
def run_cli(
    *args: str, env: dict[str, str] | None = None, timeout: float = 60.0
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [MAV_AHRS, *args], capture_output=True, text=True, timeout=timeout, env=env, stdin=subprocess.DEVNULL
    )


def one_line_error(proc: subprocess.CompletedProcess[str], *words: str, status: int = 2) -> str:
    """The process failed with ``status``, printing exactly one stderr line, no traceback."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == status, (proc.returncode, proc.stderr)
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


QUIET = ("--set", "faults.db=none", "--set", "params_file=none", "--set", "selftest.enabled=false")
