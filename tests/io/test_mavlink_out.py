"""Output encoder specs: pack, parse back with a plain receiver, compare; nothing non-finite on the wire."""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]
from still_vehicle import PARAMS, still_estimator

from mav_ahrs import Estimator, EstimatorOutput, HealthFlags
from mav_ahrs.io.mavlink.encode import (
    SYSTEM_STATUS_FOR,
    NonFiniteOutput,
    OutputEncoder,
    estimator_flags,
    health_bits,
)

AHRS = 0x200000
F = HealthFlags


def _run_estimator(seconds: float) -> EstimatorOutput:
    return still_estimator(seconds, output_every=4).output()


ALIGNED = _run_estimator(4.0)
SETTLED = _run_estimator(8.0)  # heading confirmed too (heading_valid_confirm_s)
ALIGNING = Estimator(PARAMS).output()


def parse(data: bytes) -> Any:
    msgs = mavlink2.MAVLink(None).parse_buffer(data)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


def f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


def test_fixture_output_is_aligned_and_valid() -> None:
    assert ALIGNED.attitude_valid and ALIGNED.altitude_valid
    assert ALIGNING.flags & F.ALIGNING


def test_attitude_quaternion_round_trips_from_our_system_and_component() -> None:
    # GIVEN an encoder for system 42 with the default IMU component
    enc = OutputEncoder(42)
    # WHEN the attitude quaternion is packed and parsed by a plain MAVLink 2 receiver
    data = enc.attitude_quaternion(ALIGNED, 123_456)
    msg = parse(data)
    # THEN it is MAVLink 2, from (42, 200), with w, x, y, z and the body rates in float32
    assert data[0] == 0xFD
    assert msg.get_type() == "ATTITUDE_QUATERNION"
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (42, 200)
    assert msg.time_boot_ms == 123_456
    assert [msg.q1, msg.q2, msg.q3, msg.q4] == [f32(v) for v in ALIGNED.quaternion_wxyz]
    assert [msg.rollspeed, msg.pitchspeed, msg.yawspeed] == [f32(v) for v in ALIGNED.angular_rate_rad_s]
    assert list(msg.repr_offset_q) == [0.0, 0.0, 0.0, 0.0]


def test_sequence_numbers_increment_per_encoder() -> None:
    enc = OutputEncoder(1)
    seqs = [parse(enc.attitude(ALIGNED, k)).get_seq() for k in range(300)]
    assert seqs == [k % 256 for k in range(300)]
    assert parse(OutputEncoder(1).heartbeat(4)).get_seq() == 0  # another encoder, its own count


def test_attitude_round_trips_euler_and_rates() -> None:
    msg = parse(OutputEncoder(1).attitude(ALIGNED, 99))
    assert [msg.roll, msg.pitch, msg.yaw] == [f32(v) for v in ALIGNED.euler_rad]
    assert [msg.rollspeed, msg.pitchspeed, msg.yawspeed] == [f32(v) for v in ALIGNED.angular_rate_rad_s]
    assert msg.time_boot_ms == 99


def test_time_boot_ms_wraps_like_a_uint32() -> None:
    assert parse(OutputEncoder(1).attitude(ALIGNED, 2**32 + 5)).time_boot_ms == 5


def test_altitude_uses_amsl_relative_and_the_specs_unknown_values_not_nan() -> None:
    # The GNSS-datumed MSL altitude and the baro-inertial pressure altitude (64 m apart on log171's day)
    out = dataclasses.replace(
        ALIGNED, altitude_amsl_m=612.25, pressure_altitude_m=548.5, altitude_relative_m=28.5
    )
    msg = parse(OutputEncoder(1).altitude(out, 5_000_000))
    assert msg.time_usec == 5_000_000
    assert msg.altitude_monotonic == 548.5 and msg.altitude_amsl == 612.25
    assert msg.altitude_local == 28.5 and msg.altitude_relative == 28.5
    # Spec: terrain below -1000 means unknown; negative bottom clearance means no measurement.
    assert msg.altitude_terrain < -1000.0 and msg.bottom_clearance < 0.0
    values = [getattr(msg, n) for n in msg.get_fieldnames() if n != "time_usec"]
    assert all(math.isfinite(v) for v in values)


def test_sys_status_reports_the_ahrs_bit_and_sensor_health_from_the_flags() -> None:
    enc = OutputEncoder(1)
    msg = parse(enc.sys_status(ALIGNED, 120, 5, 3))
    assert msg.onboard_control_sensors_present & AHRS and msg.onboard_control_sensors_enabled & AHRS
    assert msg.onboard_control_sensors_present == 0x20000F
    assert msg.onboard_control_sensors_health & 0x20000F == 0x20000F  # aligned, valid, all sensors fine
    # What we do not have has no error either ("0: error, 1: healthy"): no false fence breach.
    assert msg.onboard_control_sensors_health == 0xFFFFFFFF
    assert (msg.load, msg.drop_rate_comm, msg.errors_comm) == (120, 5, 3)
    assert (msg.voltage_battery, msg.current_battery, msg.battery_remaining) == (0xFFFF, -1, -1)
    # WHEN aligning or when the attitude is no longer valid: the AHRS is unhealthy
    assert not parse(enc.sys_status(ALIGNING, 0, 0, 0)).onboard_control_sensors_health & AHRS
    invalid = dataclasses.replace(ALIGNED, flags=ALIGNED.flags & ~F.ATTITUDE_VALID)
    assert not parse(enc.sys_status(invalid, 0, 0, 0)).onboard_control_sensors_health & AHRS
    # Load is clamped to the spec's 0..1000.
    assert parse(enc.sys_status(ALIGNED, 5000, 0, 0)).load == 1000


@pytest.mark.parametrize(
    ("flag", "unhealthy"),
    [
        (F.MAG_DISTURBED, 0x04),
        (F.NO_MAG, 0x04),
        (F.NO_BARO, 0x08),
        (F.IMU_CLIPPING, 0x03),
        (F.ALIGNING, AHRS),
    ],
)
def test_health_bits_clear_exactly_the_affected_sensor(flag: HealthFlags, unhealthy: int) -> None:
    present, enabled, health = health_bits(F.ATTITUDE_VALID | flag)
    assert present == enabled == 0x20000F
    assert health == 0xFFFFFFFF & ~unhealthy


def test_system_status_boot_active_critical() -> None:
    assert SYSTEM_STATUS_FOR(F.ALIGNING | F.NO_MAG) == mavlink2.MAV_STATE_BOOT
    assert SYSTEM_STATUS_FOR(F.ATTITUDE_VALID | F.MAG_DISTURBED) == mavlink2.MAV_STATE_ACTIVE
    assert SYSTEM_STATUS_FOR(F.HEADING_VALID) == mavlink2.MAV_STATE_CRITICAL


def test_heartbeat_is_an_onboard_controller_not_an_autopilot() -> None:
    msg = parse(OutputEncoder(7, 201).heartbeat(SYSTEM_STATUS_FOR(ALIGNED.flags)))
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (7, 201)
    assert msg.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
    assert msg.system_status == mavlink2.MAV_STATE_ACTIVE
    assert msg.mavlink_version == 3 and msg.base_mode == 0 and msg.custom_mode == 0


def test_estimator_status_flags_and_accuracy_for_a_valid_solution() -> None:
    msg = parse(OutputEncoder(1).estimator_status(SETTLED, 7_000_000))
    expected = (
        mavlink2.ESTIMATOR_ATTITUDE
        | mavlink2.ESTIMATOR_VELOCITY_VERT
        | mavlink2.ESTIMATOR_POS_VERT_ABS
        | mavlink2.ESTIMATOR_CONST_POS_MODE
    )
    assert msg.flags == expected
    assert msg.pos_vert_accuracy == f32(SETTLED.sigma_altitude_m) and msg.pos_vert_accuracy > 0.0
    assert msg.pos_horiz_accuracy == 0.0 and msg.hagl_ratio == 0.0 and msg.tas_ratio == 0.0


def test_estimator_status_accel_error_while_gravity_is_rejected() -> None:
    out = dataclasses.replace(ALIGNED, flags=ALIGNED.flags | F.ACCEL_DYNAMIC)
    msg = parse(OutputEncoder(1).estimator_status(out, 1))
    assert msg.flags & mavlink2.ESTIMATOR_ACCEL_ERROR
    assert not estimator_flags(ALIGNED.flags) & mavlink2.ESTIMATOR_ACCEL_ERROR


def test_estimator_status_ratios_are_the_square_root_of_our_squared_test_ratio() -> None:
    # GIVEN our ratios innov^2 / (gate^2 S) of 0.25, 4.0 and 0.01
    status = dict(ALIGNED.aid_status)
    status["mag_heading"] = dataclasses.replace(status["mag_heading"], test_ratio=0.25)
    status["baro_height"] = dataclasses.replace(status["baro_height"], test_ratio=4.0)
    status["horizontal_constraint"] = dataclasses.replace(status["horizontal_constraint"], test_ratio=0.01)
    out = dataclasses.replace(ALIGNED, aid_status=status)
    msg = parse(OutputEncoder(1).estimator_status(out, 1))
    # THEN the wire carries |innov| / (gate sqrt(S)) as the spec defines it
    assert msg.mag_ratio == pytest.approx(0.5)
    assert msg.pos_vert_ratio == pytest.approx(2.0)
    assert msg.vel_ratio == pytest.approx(0.1) and msg.pos_horiz_ratio == pytest.approx(0.1)


def test_estimator_status_says_when_gnss_aids_velocity_and_position_and_when_its_gate_rejects() -> None:
    # GIVEN a solution with GNSS in use, its gate ratio 0.09, and the airspeed aid at 0.16
    status = dict(ALIGNED.aid_status)
    status["gnss"] = dataclasses.replace(status["gnss"], test_ratio=0.09, active=True, fused=True)
    status["horizontal_constraint"] = dataclasses.replace(status["horizontal_constraint"], test_ratio=0.64)
    status["airspeed"] = dataclasses.replace(status["airspeed"], test_ratio=0.16, active=True)
    out = dataclasses.replace(ALIGNED, flags=ALIGNED.flags | F.GNSS_AIDING, aid_status=status)
    msg = parse(OutputEncoder(1).estimator_status(out, 1))
    # THEN horizontal velocity and position are flagged as aided, not constant-position mode
    aided = mavlink2.ESTIMATOR_VELOCITY_HORIZ | mavlink2.ESTIMATOR_POS_HORIZ_REL
    aided |= mavlink2.ESTIMATOR_POS_HORIZ_ABS
    assert msg.flags & aided == aided and not msg.flags & mavlink2.ESTIMATOR_CONST_POS_MODE
    assert not msg.flags & mavlink2.ESTIMATOR_GPS_GLITCH
    # AND the ratios are the GNSS aid's, not the pseudo-measurement's; tas_ratio the airspeed aid's
    assert msg.vel_ratio == pytest.approx(0.3) and msg.pos_horiz_ratio == pytest.approx(0.3)
    assert msg.tas_ratio == pytest.approx(0.4)
    # WHEN the gate rejects fixes: THEN GPS_GLITCH
    status["gnss"] = dataclasses.replace(status["gnss"], rejected=True, reject_reason="innovation gate")
    glitch = parse(OutputEncoder(1).estimator_status(dataclasses.replace(out, aid_status=status), 2))
    assert glitch.flags & mavlink2.ESTIMATOR_GPS_GLITCH
    # AND without GNSS: constant-position mode, the pseudo-measurement's ratio, no stale tas_ratio
    status["airspeed"] = dataclasses.replace(status["airspeed"], active=False)
    plain = parse(OutputEncoder(1).estimator_status(dataclasses.replace(ALIGNED, aid_status=status), 3))
    assert plain.flags & mavlink2.ESTIMATOR_CONST_POS_MODE and not plain.flags & aided
    assert not plain.flags & mavlink2.ESTIMATOR_GPS_GLITCH
    assert plain.vel_ratio == pytest.approx(0.8) and plain.tas_ratio == 0.0


def test_estimator_status_while_aligning_sends_nothing_valid_and_no_infinity() -> None:
    assert math.isinf(ALIGNING.sigma_altitude_m)
    msg = parse(OutputEncoder(1).estimator_status(ALIGNING, 1))
    assert msg.flags == 0 and msg.pos_vert_accuracy == 0.0


@pytest.mark.parametrize(
    ("change", "call", "field"),
    [
        ({"quaternion_wxyz": (math.nan, 0.0, 0.0, 0.0)}, "attitude_quaternion", "q1"),
        ({"angular_rate_rad_s": (0.0, math.inf, 0.0)}, "attitude_quaternion", "pitchspeed"),
        ({"euler_rad": (0.0, 0.0, -math.inf)}, "attitude", "yaw"),
        ({"altitude_amsl_m": math.nan}, "altitude", "altitude_amsl"),
        ({"pressure_altitude_m": math.inf}, "altitude", "altitude_monotonic"),
        ({"altitude_relative_m": 1e39}, "altitude", "altitude_relative"),  # inf in float32
        ({"sigma_altitude_m": math.nan}, "estimator_status", "pos_vert_accuracy"),
    ],
)
def test_non_finite_values_raise_naming_the_field(change: dict[str, Any], call: str, field: str) -> None:
    out = dataclasses.replace(ALIGNED, **change)
    with pytest.raises(NonFiniteOutput, match=field) as info:
        getattr(OutputEncoder(1), call)(out, 1)
    assert info.value.field == field
    assert isinstance(info.value, ValueError)


def test_non_finite_test_ratio_raises() -> None:
    status = dict(ALIGNED.aid_status)
    status["mag_heading"] = dataclasses.replace(status["mag_heading"], test_ratio=math.nan)
    with pytest.raises(NonFiniteOutput, match="mag_ratio"):
        OutputEncoder(1).estimator_status(dataclasses.replace(ALIGNED, aid_status=status), 1)


def test_statustext_is_truncated_to_50_bytes_without_splitting_a_character() -> None:
    enc = OutputEncoder(1)
    msg = parse(enc.statustext(mavlink2.MAV_SEVERITY_WARNING, "x" * 60))
    assert msg.severity == mavlink2.MAV_SEVERITY_WARNING
    assert msg.text == "x" * 50
    data = enc.statustext(6, "a" + "°" * 30)  # 1 + 2*30 bytes
    assert parse(data).severity == 6
    # pymavlink decodes .text as ASCII: read the UTF-8 text from the frame's payload (after the
    # 10-byte header and the severity byte; MAVLink 2 strips trailing zeros, data[1] is its length).
    payload = data[10 : 10 + data[1]]
    assert payload[1:51].rstrip(b"\0").decode("utf-8") == "a" + "°" * 24
    # A severity outside MAV_SEVERITY is clamped, never raised (a task must not end on it)
    assert parse(enc.statustext(8, "x")).severity == 7
    assert parse(enc.statustext(-3, "x")).severity == 0


def test_command_ack_round_trips() -> None:
    msg = parse(OutputEncoder(3).command_ack(511, mavlink2.MAV_RESULT_UNSUPPORTED, 255, 190))
    assert (msg.command, msg.result, msg.target_system, msg.target_component) == (511, 3, 255, 190)
    assert msg.get_srcSystem() == 3


def test_ids_are_validated_and_the_system_id_can_be_set_later() -> None:
    with pytest.raises(ValueError, match="system_id"):
        OutputEncoder(0)
    with pytest.raises(ValueError, match="component_id"):
        OutputEncoder(1, 256)
    enc = OutputEncoder(1)
    enc.system_id = 9
    assert parse(enc.heartbeat(4)).get_srcSystem() == 9 and enc.component_id == 200
    # A heartbeat from system 0 later (a replayed log) keeps the id and is counted, not raised
    enc.system_id = 0
    assert parse(enc.heartbeat(4)).get_srcSystem() == 9 and enc.refused["system_id"] == 1


def test_estimator_status_attitude_bit_needs_the_heading_too() -> None:
    # The quaternion on the wire carries a yaw: a valid tilt with an unconfirmed heading is no good attitude.
    assert SETTLED.flags & F.ATTITUDE_VALID and SETTLED.flags & F.HEADING_VALID
    assert estimator_flags(SETTLED.flags) & mavlink2.ESTIMATOR_ATTITUDE
    no_heading = SETTLED.flags & ~F.HEADING_VALID
    assert not estimator_flags(F(no_heading)) & mavlink2.ESTIMATOR_ATTITUDE
    assert estimator_flags(F(no_heading)) & mavlink2.ESTIMATOR_VELOCITY_VERT  # the rest stands
