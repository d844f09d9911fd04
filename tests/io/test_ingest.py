"""Ingest specs: MAVLink wire messages (packed and parsed back) -> SI samples, counted edge cases."""

from __future__ import annotations

import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.io.mavlink.decode import (
    COUNTER_NAMES,
    GNSS_SOURCE_TIMEOUT_US,
    Ingest,
    IngestConfig,
    orientation_names,
    sensor_rotation_matrix,
)
from mav_ahrs.io.samples import AirspeedSample, BaroSample, ImuSample, MagSample

G = 9.80665
HR_ALL_IMU = 0x3F | 0x1000  # accel, gyro, temperature
HR_MAG = 0x1C0
HR_PRESS = 0x200


class Autopilot:
    """Packs messages as a system would send them; ``wire`` parses them back as a receiver would."""

    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None)

    def wire(self, msg: Any) -> Any:
        parsed = self.rx.parse_buffer(msg.pack(self.mav))
        assert parsed is not None and len(parsed) == 1
        return parsed[0]

    def heartbeat(self, autopilot: int = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, type_: int = 2) -> Any:
        return self.wire(self.mav.heartbeat_encode(type_, autopilot, 0, 0, 3))

    def raw_imu(
        self,
        t_us: int,
        acc: tuple[int, int, int] = (0, 0, -1000),
        gyro: tuple[int, int, int] = (0, 0, 0),
        mag: tuple[int, int, int] = (200, 0, 450),
        id_: int = 0,
        temp_cdeg: int = 2512,
    ) -> Any:
        return self.wire(self.mav.raw_imu_encode(t_us, *acc, *gyro, *mag, id_, temp_cdeg))

    def scaled_imu(
        self,
        n: int,
        t_ms: int,
        acc: tuple[int, int, int] = (0, 0, -1000),
        gyro: tuple[int, int, int] = (0, 0, 0),
        mag: tuple[int, int, int] = (200, 0, 450),
        temp_cdeg: int = 0,
    ) -> Any:
        enc = {
            1: self.mav.scaled_imu_encode,
            2: self.mav.scaled_imu2_encode,
            3: self.mav.scaled_imu3_encode,
        }[n]
        return self.wire(enc(t_ms, *acc, *gyro, *mag, temp_cdeg))

    def highres(
        self,
        t_us: int,
        fields: int,
        acc: tuple[float, float, float] = (0.0, 0.0, -G),
        gyro: tuple[float, float, float] = (0.0, 0.0, 0.0),
        mag: tuple[float, float, float] = (0.2, 0.0, 0.45),
        press_hpa: float = 1013.25,
        temp_c: float = 21.5,
        id_: int = 0,
    ) -> Any:
        return self.wire(
            self.mav.highres_imu_encode(t_us, *acc, *gyro, *mag, press_hpa, 0.0, 0.0, temp_c, fields, id_)
        )

    def scaled_pressure(self, n: int, t_ms: int, press_hpa: float = 1000.0, temp_cdeg: int = 3150) -> Any:
        enc = {
            1: self.mav.scaled_pressure_encode,
            2: self.mav.scaled_pressure2_encode,
            3: self.mav.scaled_pressure3_encode,
        }[n]
        return self.wire(enc(t_ms, press_hpa, 0.0, temp_cdeg, 0))


def of_type(samples: list[Any], cls: type) -> list[Any]:
    return [s for s in samples if isinstance(s, cls)]


def close3(a: tuple[float, float, float], b: tuple[float, float, float], tol: float = 1e-9) -> bool:
    return all(math.isclose(x, y, rel_tol=tol, abs_tol=tol) for x, y in zip(a, b, strict=True))


# ---------------------------------------------------------------------------- units
def test_raw_imu_default_scales_are_ardupilot_mg_mrad_mgauss_and_time_is_from_the_message() -> None:
    # GIVEN the default config and an ArduPilot RAW_IMU
    ingest = Ingest(IngestConfig())
    ap = Autopilot()
    # WHEN it arrives
    out = ingest.feed(ap.raw_imu(2_345_678, acc=(100, -200, -1000), gyro=(10, -20, 30), mag=(210, -40, 430)))
    # THEN time is time_usec in s, accel mg -> m/s^2, gyro mrad/s -> rad/s, mag mgauss -> gauss, cdegC -> C
    (imu,) = of_type(out, ImuSample)
    (mag,) = of_type(out, MagSample)
    assert imu.t_s == pytest.approx(2.345678, abs=1e-12)
    assert close3(imu.accel_m_s2, (0.1 * G, -0.2 * G, -G))
    assert close3(imu.gyro_rad_s, (0.01, -0.02, 0.03))
    assert imu.temperature_c == pytest.approx(25.12)
    assert imu.source == "RAW_IMU[0]"
    assert mag.t_s == imu.t_s
    assert close3(mag.field_gauss, (0.21, -0.04, 0.43))
    assert ingest.counters["imu"] == 1 and ingest.counters["mag"] == 1


def test_raw_imu_scales_are_configuration() -> None:
    # GIVEN RAW_IMU in true sensor units (e.g. 16 LSB/mg style scales)
    cfg = IngestConfig(
        raw_imu_accel_lsb_m_s2=0.01, raw_imu_gyro_lsb_rad_s=0.002, raw_imu_mag_lsb_gauss=0.0015
    )
    ingest = Ingest(cfg)
    out = ingest.feed(Autopilot().raw_imu(1000, acc=(10, 20, -981), gyro=(5, 0, -5), mag=(200, 100, 300)))
    imu, mag = of_type(out, ImuSample)[0], of_type(out, MagSample)[0]
    # THEN each axis is multiplied by its configured LSB
    assert close3(imu.accel_m_s2, (0.1, 0.2, -9.81))
    assert close3(imu.gyro_rad_s, (0.01, 0.0, -0.01))
    assert close3(mag.field_gauss, (0.3, 0.15, 0.45))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_scaled_imu_n_is_mg_mrad_mgauss_with_time_boot_ms(n: int) -> None:
    name = "SCALED_IMU" if n == 1 else f"SCALED_IMU{n}"
    ingest = Ingest(IngestConfig(imu_message=name))
    out = ingest.feed(
        Autopilot().scaled_imu(
            n, 7_250, acc=(-50, 0, -990), gyro=(1, 2, 3), mag=(-150, 50, 400), temp_cdeg=-512
        )
    )
    (imu,) = of_type(out, ImuSample)
    (mag,) = of_type(out, MagSample)
    assert imu.t_s == pytest.approx(7.25, abs=1e-12)
    assert close3(imu.accel_m_s2, (-0.05 * G, 0.0, -0.99 * G))
    assert close3(imu.gyro_rad_s, (0.001, 0.002, 0.003))
    assert close3(mag.field_gauss, (-0.15, 0.05, 0.4))
    assert imu.temperature_c == pytest.approx(-5.12)
    assert imu.source == name


def test_scaled_imu_temperature_zero_means_not_provided() -> None:
    ingest = Ingest(IngestConfig(imu_message="SCALED_IMU2"))
    (imu,) = of_type(ingest.feed(Autopilot().scaled_imu(2, 100, temp_cdeg=0)), ImuSample)
    assert imu.temperature_c is None


def test_highres_imu_is_si_with_gauss_hpa_and_degc_and_can_feed_all_three_streams() -> None:
    # GIVEN HIGHRES_IMU as IMU, mag and baro source, every field updated
    ingest = Ingest(IngestConfig(imu_message="HIGHRES_IMU", baro_message="HIGHRES_IMU"))
    msg = Autopilot().highres(
        3_000_500,
        HR_ALL_IMU | HR_MAG | HR_PRESS,
        acc=(0.5, -0.25, -9.7),
        gyro=(0.125, -0.0625, 0.5),
        mag=(0.25, -0.125, 0.375),
        press_hpa=955.5,
        temp_c=31.25,
    )
    # WHEN it arrives
    out = ingest.feed(msg)
    # THEN one message gives one sample of each, in SI (float32 on the wire)
    assert [type(s) for s in out] == [ImuSample, MagSample, BaroSample]
    imu, mag, baro = of_type(out, ImuSample)[0], of_type(out, MagSample)[0], of_type(out, BaroSample)[0]
    assert imu.t_s == pytest.approx(3.0005, abs=1e-12)
    assert close3(imu.accel_m_s2, (0.5, -0.25, -9.7), 1e-6)
    assert close3(imu.gyro_rad_s, (0.125, -0.0625, 0.5))
    assert imu.temperature_c == pytest.approx(31.25)
    assert close3(mag.field_gauss, (0.25, -0.125, 0.375))
    assert baro.pressure_pa == pytest.approx(95550.0, rel=1e-6)
    assert baro.temperature_c == pytest.approx(31.25)
    assert imu.source == "HIGHRES_IMU[0]"


@pytest.mark.parametrize("n", [1, 2, 3])
def test_scaled_pressure_n_is_hpa_and_cdegc(n: int) -> None:
    name = "SCALED_PRESSURE" if n == 1 else f"SCALED_PRESSURE{n}"
    ingest = Ingest(IngestConfig(baro_message=name))
    (baro,) = ingest.feed(Autopilot().scaled_pressure(n, 12_345, press_hpa=1001.5, temp_cdeg=-1234))
    assert isinstance(baro, BaroSample)
    assert baro.t_s == pytest.approx(12.345, abs=1e-12)
    assert baro.pressure_pa == pytest.approx(100150.0)
    assert baro.temperature_c == pytest.approx(-12.34)
    assert baro.source == name
    assert ingest.counters["baro"] == 1


# ---------------------------------------------------------------------------- stale repeats
def test_arducopter_stream_repeats_are_not_fused_half_the_mags_and_baros_are_emitted() -> None:
    # GIVEN 20 Hz RAW_IMU whose mag changes at 10 Hz, and 20 Hz SCALED_PRESSURE whose value changes at 10 Hz
    ingest = Ingest(IngestConfig())
    ap = Autopilot()
    out: list[Any] = []
    for k in range(40):
        fresh = k // 2  # a new compass and baro reading every other message
        out += ingest.feed(ap.raw_imu(k * 50_000, mag=(200 + fresh, -30, 450 - fresh)))
        out += ingest.feed(ap.scaled_pressure(1, k * 50 + 3, press_hpa=1000.0 + 0.01 * fresh, temp_cdeg=2500))
    # THEN every IMU sample is emitted but only the 20 fresh mags and baros, each at its first message
    mags, baros = of_type(out, MagSample), of_type(out, BaroSample)
    assert len(of_type(out, ImuSample)) == 40
    assert len(mags) == 20 and len(baros) == 20
    assert [m.t_s for m in mags] == pytest.approx([k * 0.1 for k in range(20)])
    assert ingest.counters["mag_stale"] == 20
    assert ingest.counters["baro_stale"] == 20


def test_baro_with_same_pressure_but_new_temperature_is_fresh() -> None:
    ingest = Ingest(IngestConfig())
    ap = Autopilot()
    assert ingest.feed(ap.scaled_pressure(1, 100, 1000.0, 2500))
    assert ingest.feed(ap.scaled_pressure(1, 200, 1000.0, 2501))
    assert not ingest.feed(ap.scaled_pressure(1, 300, 1000.0, 2501))
    assert ingest.counters["baro_stale"] == 1


def test_highres_imu_freshness_comes_from_fields_updated_not_from_values() -> None:
    # GIVEN HIGHRES_IMU feeding all streams
    ingest = Ingest(IngestConfig(imu_message="HIGHRES_IMU", baro_message="HIGHRES_IMU"))
    ap = Autopilot()
    # WHEN the mag and pressure bits are clear, the values are NaN placeholders
    out = ingest.feed(ap.highres(1000, HR_ALL_IMU, mag=(math.nan,) * 3, press_hpa=math.nan))
    # THEN only the IMU is emitted and the others count as stale (not as garbage)
    assert [type(s) for s in out] == [ImuSample]
    assert ingest.counters["mag_stale"] == 1 and ingest.counters["baro_stale"] == 1
    assert ingest.counters["mag_nonfinite"] == 0
    # WHEN only some of the mag bits are set: not a complete new vector
    out = ingest.feed(ap.highres(2000, HR_ALL_IMU | 0x40 | 0x80))
    assert not of_type(out, MagSample)
    assert ingest.counters["mag_stale"] == 2
    # WHEN identical values arrive with the bits set: fresh by definition
    a = ingest.feed(ap.highres(3000, HR_ALL_IMU | HR_MAG | HR_PRESS))
    b = ingest.feed(ap.highres(4000, HR_ALL_IMU | HR_MAG | HR_PRESS))
    assert len(of_type(a + b, MagSample)) == 2 and len(of_type(a + b, BaroSample)) == 2
    # WHEN gyro bits are missing: no IMU sample; without the temperature bit: temperature None
    assert not ingest.feed(ap.highres(5000, 0x07 | 0x1000))
    assert ingest.counters["imu_not_updated"] == 1
    (imu,) = ingest.feed(ap.highres(6000, 0x3F))
    assert isinstance(imu, ImuSample) and imu.temperature_c is None


# ---------------------------------------------------------------------------- unit sanity
def test_highres_mag_1000x_too_large_is_flagged_not_emitted() -> None:
    # GIVEN an autopilot that sends HIGHRES_IMU mag in milligauss, and the spec unit configured
    # (the default detects the unit: tests/replay/test_ardupilot_logs.py)
    ingest = Ingest(IngestConfig(imu_message="HIGHRES_IMU", highres_mag_unit_gauss=1.0))
    out = ingest.feed(Autopilot().highres(1000, HR_ALL_IMU | HR_MAG, mag=(200.0, 0.0, 450.0)))
    # THEN the IMU sample still goes through, the mag is counted as a unit error
    assert [type(s) for s in out] == [ImuSample]
    assert ingest.counters["mag_unit_suspect"] == 1
    assert ingest.counters["mag"] == 0


def test_mag_norm_window_is_expected_over_4_to_expected_times_4() -> None:
    ingest = Ingest(IngestConfig(mag_expected_gauss=0.5))
    ap = Autopilot()
    assert of_type(ingest.feed(ap.raw_imu(1000, mag=(126, 0, 0))), MagSample)  # 0.126 G > 0.125
    assert not of_type(ingest.feed(ap.raw_imu(2000, mag=(124, 0, 0))), MagSample)
    assert of_type(ingest.feed(ap.raw_imu(3000, mag=(1999, 0, 0))), MagSample)
    assert not of_type(ingest.feed(ap.raw_imu(4000, mag=(2001, 0, 0))), MagSample)
    # No compass: RAW_IMU carries zeros, never emitted.
    assert not of_type(ingest.feed(ap.raw_imu(5000, mag=(0, 0, 0))), MagSample)
    assert ingest.counters["mag_unit_suspect"] == 3


# ---------------------------------------------------------------------------- time
def test_duplicates_reordering_and_reboot_are_handled_per_stream_and_counted() -> None:
    ingest = Ingest(IngestConfig())
    ap = Autopilot()
    times: list[float] = []

    def feed_imu(t_us: int, mag: int) -> None:
        times.extend(s.t_s for s in of_type(ingest.feed(ap.raw_imu(t_us, mag=(mag, 0, 450))), ImuSample))

    feed_imu(10_000_000, 200)
    feed_imu(10_010_000, 201)
    # GIVEN the same datagram twice: duplicate on both streams of that message
    feed_imu(10_010_000, 201)
    assert ingest.counters["imu_duplicates"] == 1 and ingest.counters["mag_duplicates"] == 1
    # GIVEN a late packet (5 ms back): reordered, dropped
    feed_imu(10_005_000, 202)
    assert ingest.counters["imu_reordered"] == 1 and ingest.counters["mag_reordered"] == 1
    feed_imu(10_020_000, 203)
    # GIVEN time going back by 9 s: a reboot, passed on
    feed_imu(1_000_000, 204)
    assert ingest.counters["imu_reboots"] == 1 and ingest.counters["mag_reboots"] == 1
    feed_imu(1_010_000, 205)
    assert times == pytest.approx([10.0, 10.01, 10.02, 1.0, 1.01])
    assert ingest.counters["imu"] == 5 and ingest.counters["mag"] == 5


def test_reboot_threshold_is_configurable() -> None:
    ingest = Ingest(IngestConfig(reboot_threshold_s=0.5))
    ap = Autopilot()
    ingest.feed(ap.scaled_pressure(1, 5000, 1000.0))
    assert not ingest.feed(ap.scaled_pressure(1, 4600, 1000.1))  # 0.4 s back: reordered
    assert ingest.feed(ap.scaled_pressure(1, 4400, 1000.2))  # 0.6 s back: reboot
    assert ingest.counters["baro_reordered"] == 1 and ingest.counters["baro_reboots"] == 1


def test_streams_keep_their_own_clocks() -> None:
    # GIVEN mag from SCALED_IMU2 while the IMU is RAW_IMU: their time bases are checked separately
    ingest = Ingest(IngestConfig(mag_message="SCALED_IMU2"))
    ap = Autopilot()
    out = ingest.feed(ap.raw_imu(2_000_000, mag=(999, 999, 999)))
    assert [type(s) for s in out] == [ImuSample]  # RAW_IMU's mag is not the configured compass
    out = ingest.feed(ap.scaled_imu(2, 1_990, mag=(210, 0, 440)))
    assert [type(s) for s in out] == [MagSample]
    assert out[0].t_s == pytest.approx(1.99) and out[0].source == "SCALED_IMU2"
    assert ingest.counters["mag_reordered"] == 0


# ---------------------------------------------------------------------------- rotation
def ardupilot_style(name: str, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """Independent reference: the mounting as axis swaps, v_body from v_sensor (ArduPilot's convention)."""
    x, y, z = v
    h = math.sqrt(0.5)
    return {
        "NONE": (x, y, z),
        "YAW_90": (-y, x, z),
        "YAW_180": (-x, -y, z),
        "YAW_270": (y, -x, z),
        "YAW_45": (h * (x - y), h * (x + y), z),
        "ROLL_180": (x, -y, -z),
        "ROLL_180_YAW_90": (y, x, -z),
        "PITCH_180": (-x, y, -z),
        "PITCH_180_YAW_90": (-y, -x, -z),
        "ROLL_90": (x, -z, y),
        "ROLL_270": (x, z, -y),
        "PITCH_90": (z, y, -x),
        "PITCH_270": (-z, y, x),
        "ROLL_90_PITCH_90": (y, -z, -x),
    }[name]


@pytest.mark.parametrize(
    "name",
    [
        "NONE",
        "YAW_90",
        "YAW_180",
        "YAW_270",
        "YAW_45",
        "ROLL_180",
        "ROLL_180_YAW_90",
        "PITCH_180",
        "PITCH_180_YAW_90",
        "ROLL_90",
        "ROLL_270",
        "PITCH_90",
        "PITCH_270",
        "ROLL_90_PITCH_90",
    ],
)
def test_sensor_rotation_matches_an_independent_axis_map_on_gyro_accel_and_mag(name: str) -> None:
    # GIVEN a mounting and a RAW_IMU with distinct values on every axis
    ingest = Ingest(IngestConfig(sensor_rotation=name))
    out = ingest.feed(
        Autopilot().raw_imu(1000, acc=(100, 200, -900), gyro=(10, 20, 30), mag=(150, -250, 350))
    )
    imu, mag = of_type(out, ImuSample)[0], of_type(out, MagSample)[0]
    # THEN every vector is rotated into the body frame exactly as the reference says
    assert close3(imu.accel_m_s2, ardupilot_style(name, (0.1 * G, 0.2 * G, -0.9 * G)), 1e-12)
    assert close3(imu.gyro_rad_s, ardupilot_style(name, (0.01, 0.02, 0.03)), 1e-12)
    assert close3(mag.field_gauss, ardupilot_style(name, (0.15, -0.25, 0.35)), 1e-12)


def test_every_named_orientation_is_a_proper_rotation_and_orthogonal_ones_are_exact() -> None:
    names = orientation_names()
    assert len(names) == 40 and "ROLL_90_PITCH_68_YAW_293" not in names and "CUSTOM" not in names
    for name in names:
        m = sensor_rotation_matrix(name)
        for i in range(3):
            for j in range(3):
                dot = sum(m[i][k] * m[j][k] for k in range(3))
                assert dot == pytest.approx(1.0 if i == j else 0.0, abs=1e-12), name
        det = (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )
        assert det == pytest.approx(1.0, abs=1e-12), name
        if "45" not in name and "135" not in name and "225" not in name and "315" not in name:
            assert all(v in (-1.0, 0.0, 1.0) for row in m for v in row), name


def test_custom_rotation_uses_zyx_roll_pitch_yaw_degrees() -> None:
    assert sensor_rotation_matrix("CUSTOM", (180.0, 0.0, 90.0)) == sensor_rotation_matrix("ROLL_180_YAW_90")
    m = sensor_rotation_matrix("CUSTOM", (0.0, 0.0, 30.0))
    assert close3(m[0], (math.cos(math.radians(30)), -0.5, 0.0))


def test_unknown_or_non_45_degree_rotation_is_rejected_naming_the_key() -> None:
    for bad in ("YAW_60", "ROLL_90_PITCH_68_YAW_293", "UPSIDE_DOWN"):
        with pytest.raises(ValueError, match="sensor_rotation"):
            IngestConfig(sensor_rotation=bad)
    assert IngestConfig(sensor_rotation="roll_180").sensor_rotation == "roll_180"  # case-insensitive


# ---------------------------------------------------------------------------- source and type
def test_locks_to_the_autopilot_heartbeat_and_ignores_other_systems() -> None:
    # GIVEN a GCS heartbeat (ignored for locking), then an autopilot heartbeat from system 7
    ingest = Ingest(IngestConfig())
    gcs, ap7, other = Autopilot(255, 190), Autopilot(7), Autopilot(9)
    ingest.feed(gcs.heartbeat(mavlink2.MAV_AUTOPILOT_INVALID, mavlink2.MAV_TYPE_GCS))
    assert ingest.locked_system is None
    ingest.feed(ap7.heartbeat())
    assert ingest.locked_system == 7
    # WHEN another system sends sensor data and heartbeats
    ingest.feed(other.heartbeat())
    assert not ingest.feed(other.raw_imu(1000))
    # THEN it is ignored and counted; system 7's data is used
    assert ingest.counters["wrong_source"] == 1
    assert ingest.feed(ap7.raw_imu(1000))
    assert ingest.locked_system == 7


def test_provisional_lock_from_sensor_data_yields_to_an_autopilot_heartbeat() -> None:
    ingest = Ingest(IngestConfig())
    early, ap = Autopilot(3), Autopilot(1)
    # GIVEN sensor data before any heartbeat: provisional lock on its sender
    assert ingest.feed(early.raw_imu(50_000_000))
    assert ingest.locked_system == 3
    # WHEN the real autopilot's heartbeat arrives from another system
    ingest.feed(ap.heartbeat())
    # THEN the lock moves (its clock starts fresh) and the first system is now the stranger
    assert ingest.locked_system == 1 and ingest.counters["source_changes"] == 1
    assert ingest.feed(ap.raw_imu(1_000_000))
    assert not ingest.feed(early.raw_imu(50_010_000))
    assert ingest.counters["imu_reboots"] == 0 and ingest.counters["wrong_source"] == 1


def test_configured_source_system_is_fixed() -> None:
    ingest = Ingest(IngestConfig(source_system=2))
    ingest.feed(Autopilot(1).heartbeat())
    assert ingest.locked_system == 2
    assert not ingest.feed(Autopilot(1).raw_imu(1000))
    assert ingest.feed(Autopilot(2).raw_imu(1000))


def test_other_instances_and_unused_types_are_counted_not_decoded() -> None:
    ingest = Ingest(IngestConfig(imu_instance=1))
    ap = Autopilot()
    assert not ingest.feed(ap.raw_imu(1000, id_=0))
    assert ingest.counters["other_instance"] == 1
    (imu, _) = ingest.feed(ap.raw_imu(1000, id_=1))
    assert imu.source == "RAW_IMU[1]"
    assert not ingest.feed(ap.scaled_imu(1, 5))
    assert not ingest.feed(ap.wire(ap.mav.attitude_encode(1, 0, 0, 0, 0, 0, 0)))
    assert ingest.counters["ignored_type"] == 2


def test_mag_instance_can_differ_from_the_imu_instance() -> None:
    ingest = Ingest(IngestConfig(imu_instance=0, mag_instance=1))
    ap = Autopilot()
    assert [type(s) for s in ingest.feed(ap.raw_imu(1000, id_=0))] == [ImuSample]
    assert [type(s) for s in ingest.feed(ap.raw_imu(1000, id_=1, mag=(300, 0, 400)))] == [MagSample]


# ---------------------------------------------------------------------------- garbage
def test_non_finite_values_are_dropped_and_counted() -> None:
    ingest = Ingest(IngestConfig(imu_message="HIGHRES_IMU", baro_message="HIGHRES_IMU"))
    ap = Autopilot()
    out = ingest.feed(ap.highres(1000, HR_ALL_IMU | HR_MAG | HR_PRESS, acc=(math.inf, 0.0, -G)))
    assert [type(s) for s in out] == [MagSample, BaroSample]
    out = ingest.feed(ap.highres(2000, HR_ALL_IMU | HR_MAG | HR_PRESS, mag=(0.2, math.nan, 0.4)))
    assert [type(s) for s in out] == [ImuSample, BaroSample]
    out = ingest.feed(ap.highres(3000, HR_ALL_IMU | HR_PRESS, press_hpa=math.nan))
    assert [type(s) for s in out] == [ImuSample]
    plain = Ingest(IngestConfig())
    assert not plain.feed(ap.scaled_pressure(1, 10, press_hpa=math.nan))
    assert (ingest.counters["imu_nonfinite"], ingest.counters["mag_nonfinite"]) == (1, 1)
    assert ingest.counters["baro_nonfinite"] == 1 and plain.counters["baro_nonfinite"] == 1


def test_counters_are_all_present_from_the_start() -> None:
    assert set(Ingest(IngestConfig()).counters) == set(COUNTER_NAMES)
    assert all(v == 0 for v in Ingest(IngestConfig()).counters.values())


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"imu_message": "RAW_IMU2"}, "imu_message"),
        ({"mag_message": "SCALED_PRESSURE"}, "mag_message"),
        ({"baro_message": "RAW_IMU"}, "baro_message"),
        ({"imu_instance": 256}, "imu_instance"),
        ({"source_system": 0}, "source_system"),
        ({"raw_imu_accel_lsb_m_s2": 0.0}, "raw_imu_accel_lsb_m_s2"),
        ({"mag_expected_gauss": math.nan}, "mag_expected_gauss"),
        ({"reboot_threshold_s": -1.0}, "reboot_threshold_s"),
        ({"sensor_rotation": "CUSTOM", "sensor_rotation_rpy_deg": (0.0, math.inf, 0.0)}, "rpy"),
    ],
)
def test_bad_ingest_config_names_its_field(kwargs: dict[str, Any], key: str) -> None:
    with pytest.raises(ValueError, match=key):
        IngestConfig(**kwargs)


# ---------------------------------------------------------------------------- airspeed
def test_vfr_hud_airspeed_is_an_airspeed_sample_at_the_newest_imu_time() -> None:
    # GIVEN an autopilot's VFR_HUD before and after its first RAW_IMU
    ingest = Ingest(IngestConfig())
    ap = Autopilot()
    hud = ap.wire(ap.mav.vfr_hud_encode(21.5, 23.0, 90, 60, 100.0, 1.5))
    # WHEN it arrives before any IMU time THEN it is counted, not stamped with a guess
    assert ingest.feed(hud) == [] and ingest.counters["airspeed_unstamped"] == 1
    ingest.feed(ap.raw_imu(2_500_000))
    (sample,) = ingest.feed(ap.wire(ap.mav.vfr_hud_encode(21.5, 23.0, 90, 60, 100.0, 1.5)))
    # THEN the airspeed (not the ground speed) at the IMU's 2.5 s, from VFR_HUD
    assert isinstance(sample, AirspeedSample)
    assert (sample.t_s, sample.eas_m_s, sample.source) == (pytest.approx(2.5), pytest.approx(21.5), "VFR_HUD")
    assert ingest.counters["airspeed"] == 1


def test_a_nan_vfr_hud_airspeed_is_no_airspeed_not_a_sample() -> None:
    # GIVEN a PX4-style VFR_HUD whose airspeed is NaN (no airspeed sensor is its source)
    ingest = Ingest(IngestConfig())
    ap = Autopilot()
    ingest.feed(ap.raw_imu(1_000_000))
    # WHEN it arrives THEN no sample, and it is counted as unavailable (not as a fault)
    assert ingest.feed(ap.wire(ap.mav.vfr_hud_encode(math.nan, 3.0, 90, 40, 10.0, 0.0))) == []
    assert ingest.counters["airspeed_unavailable"] == 1 and ingest.counters["airspeed"] == 0


# ---------------------------------------------------------------------------- GNSS
def _gps_input(ap: Autopilot, t_us: int = 123, ignore: int = 0, fix: int = 3, sats: int = 12) -> Any:
    return ap.wire(
        ap.mav.gps_input_encode(
            t_us, 0, ignore, 0, 0, fix, int(-35.3632 * 1e7), int(149.1652 * 1e7), 590.25, 0.8, 1.1,
            3.0, -4.0, 0.5, 0.2, 0.9, 1.4, sats,
        )
    )  # fmt: skip


def test_a_companions_gps_input_is_a_gnss_fix_in_si_at_the_newest_imu_time() -> None:
    # GIVEN an autopilot (1, 1) and a companion computer (1, 191) feeding it a receiver's GPS_INPUT
    ingest = Ingest(IngestConfig())
    ap, companion = Autopilot(), Autopilot(compid=191)
    ingest.feed(ap.heartbeat())
    # WHEN it comes before any IMU time THEN it is counted, not stamped
    assert ingest.feed(_gps_input(companion)) == [] and ingest.counters["gnss_unstamped"] == 1
    ingest.feed(ap.raw_imu(4_000_000))
    (sample,) = ingest.feed(_gps_input(companion, t_us=987_654_321))  # the companion's own clock
    # THEN a fix from another component of the autopilot's system, stamped at the IMU's 4.0 s
    assert sample.source == "GPS_INPUT" and sample.t_s == pytest.approx(4.0)
    f = sample.fix
    assert (f.fix_type, f.satellites) == (3, 12)
    assert (f.latitude_deg, f.longitude_deg, f.altitude_m) == pytest.approx((-35.3632, 149.1652, 590.25))
    assert f.velocity_ned_m_s == pytest.approx((3.0, -4.0, 0.5))  # NED, vertical included
    accuracies = (f.speed_accuracy_m_s, f.horizontal_accuracy_m, f.vertical_accuracy_m)
    assert accuracies == pytest.approx((0.2, 0.9, 1.4))
    assert ingest.counters["gnss"] == 1 and ingest.counters["wrong_component"] == 0
    # AND another system's GPS_INPUT is not ours
    assert ingest.feed(_gps_input(Autopilot(sysid=7, compid=191))) == []
    assert ingest.counters["wrong_source"] == 1


def test_gps_input_ignore_flags_leave_those_fields_unmeasured() -> None:
    ingest = Ingest(IngestConfig())
    ap = Autopilot()
    ingest.feed(ap.raw_imu(1_000_000))
    # GIVEN a fix that says: ignore altitude, vertical velocity, all accuracies; satellites unknown
    ignore = 1 | 16 | 32 | 64 | 128
    (sample,) = ingest.feed(_gps_input(ap, ignore=ignore, sats=255))
    f = sample.fix
    assert math.isnan(f.altitude_m) and f.velocity_ned_m_s[2] is None and f.satellites is None
    assert f.speed_accuracy_m_s is None and f.horizontal_accuracy_m is None and f.vertical_accuracy_m is None
    assert f.velocity_ned_m_s[:2] == pytest.approx((3.0, -4.0))
    # AND without horizontal velocity the fix carries NaN, which the GNSS aid refuses
    (no_vel,) = ingest.feed(_gps_input(ap, t_us=2, ignore=8))
    assert all(math.isnan(v) for v in no_vel.fix.velocity_ned_m_s[:2])


def test_the_first_gnss_message_with_a_fix_is_the_source_and_the_other_is_counted() -> None:
    # GIVEN a companion's GPS_INPUT, and the autopilot's GPS_RAW_INT of the same receiver
    ingest = Ingest(IngestConfig())
    ap, companion = Autopilot(), Autopilot(compid=191)
    ingest.feed(ap.heartbeat())
    ingest.feed(ap.raw_imu(1_000_000))
    raw = ap.wire(
        ap.mav.gps_raw_int_encode(1_000_000, 3, int(-35.3632e7), int(149.1652e7), 590000, 80, 110, 500, 0, 12)
    )
    (first,) = ingest.feed(_gps_input(companion))
    # WHEN GPS_RAW_INT comes as well THEN it is not a second fix of the same position
    assert ingest.feed(raw) == [] and ingest.counters["gnss_other_source"] == 1
    assert first.source == "GPS_INPUT" and ingest.gnss_source == "GPS_INPUT"
    # AND the other way round on a fresh ingest
    other = Ingest(IngestConfig())
    other.feed(ap.heartbeat())
    other.feed(ap.raw_imu(1_000_000))
    assert [s.source for s in other.feed(raw)] == ["GPS_RAW_INT"]
    assert other.feed(_gps_input(companion)) == [] and other.gnss_source == "GPS_RAW_INT"


def test_the_other_gnss_message_takes_over_when_the_one_in_use_loses_its_fix() -> None:
    # GIVEN a companion's GPS_INPUT in use, beside the autopilot's GPS_RAW_INT
    ingest = Ingest(IngestConfig())
    ap, companion = Autopilot(), Autopilot(compid=191)
    ingest.feed(ap.heartbeat())

    def raw(fix: int) -> Any:
        lat, lon = int(-35.3632e7), int(149.1652e7)
        return ap.wire(ap.mav.gps_raw_int_encode(1_000_000, fix, lat, lon, 590000, 80, 110, 500, 0, 12))

    ingest.feed(ap.raw_imu(1_000_000))
    assert [s.source for s in ingest.feed(_gps_input(companion))] == ["GPS_INPUT"]
    # WHEN GPS_INPUT stops: within the timeout GPS_RAW_INT is still the same fix again, not used
    ingest.feed(ap.raw_imu(1_000_000 + GNSS_SOURCE_TIMEOUT_US))
    assert ingest.feed(raw(3)) == [] and ingest.gnss_source == "GPS_INPUT"
    # AND past it, GPS_RAW_INT without a 3-D fix does not take over
    ingest.feed(ap.raw_imu(1_000_000 + GNSS_SOURCE_TIMEOUT_US + 5_000))
    assert ingest.feed(raw(2)) == [] and ingest.counters["gnss_source_switches"] == 0
    # THEN its next 3-D fix does, and the switch is counted
    assert [s.source for s in ingest.feed(raw(3))] == ["GPS_RAW_INT"]
    assert ingest.gnss_source == "GPS_RAW_INT" and ingest.counters["gnss_source_switches"] == 1
    # AND GPS_INPUT coming back does not take it back while GPS_RAW_INT keeps its fix
    ingest.feed(ap.raw_imu(1_000_000 + GNSS_SOURCE_TIMEOUT_US + 10_000))
    assert ingest.feed(_gps_input(companion)) == [] and ingest.gnss_source == "GPS_RAW_INT"
    assert ingest.counters["gnss_other_source"] == 3
    # AND a source whose messages keep coming without a fix loses it the same way
    ingest.feed(ap.raw_imu(1_000_000 + 2 * GNSS_SOURCE_TIMEOUT_US + 20_000))
    assert ingest.feed(raw(1))[0].fix.fix_type == 1  # still emitted: the GNSS aid refuses it itself
    assert [s.source for s in ingest.feed(_gps_input(companion))] == ["GPS_INPUT"]
    assert ingest.counters["gnss_source_switches"] == 2
