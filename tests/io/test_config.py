"""Config specs: defaults, TOML file + command-line overrides, round trip, errors that name their key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mav_ahrs import EstimatorParams
from mav_ahrs.config import (
    ConfigError,
    ConnectionSpec,
    MqttConfig,
    RatesConfig,
    ServiceConfig,
    config_to_toml,
    load_config,
    parse_connection,
    parse_mqtt_url,
)
from mav_ahrs.io.mavlink.decode import IngestConfig
from mav_ahrs.io.mqtt_url import MqttUrl


def write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "mav-ahrs.toml"
    p.write_text(text, encoding="utf-8")
    return str(p)


def test_defaults_without_file_or_overrides() -> None:
    cfg = load_config()
    assert cfg == ServiceConfig()
    assert cfg.input == "udpin:0.0.0.0:14551" and cfg.outputs == ("udpout:127.0.0.1:14550",)
    assert (cfg.rates.attitude_hz, cfg.rates.altitude_hz, cfg.rates.health_hz) == (50.0, 10.0, 1.0)
    assert cfg.system_id is None and cfg.component_id == 200 and cfg.input_queue == 4096
    assert cfg.mqtt.url is None and cfg.mqtt.endpoint is None and cfg.mqtt.queue_size == 1000
    assert cfg.ingest == IngestConfig() and cfg.estimator == EstimatorParams()
    assert cfg.input_spec == ConnectionSpec("udpin", host="0.0.0.0", port=14551)


def test_file_then_overrides_with_overrides_winning(tmp_path: Path) -> None:
    # GIVEN a file that sets keys in every section
    path = write(
        tmp_path,
        """
input = "/dev/ttyACM0,921600"
outputs = ["udpout:127.0.0.1:14550", "udpout:10.0.0.2:14550"]
system_id = 1
[rates]
attitude_hz = 20
[mqtt]
url = "mqtts://broker.local/uav7"
username = "uav"
password = "secret"
[ingest]
imu_message = "HIGHRES_IMU"
sensor_rotation = "ROLL_180"
[estimator]
latitude_deg = 47.4
gyro_bias_tau_s = [100, 150.5, 200]
enable_mag_aid = false
""",
    )
    # WHEN it is loaded with overrides
    cfg = load_config(
        path,
        [
            "rates.attitude_hz=25",
            "estimator.latitude_deg=-35.36",
            "estimator.longitude_deg=149.17",
            "outputs=udpout:127.0.0.1:14570",
            "ingest.sensor_rotation_rpy_deg=[0, 0, 45]",
            "ingest.sensor_rotation=CUSTOM",
            "mqtt.password=1234",
        ],
    )
    # THEN file values hold where not overridden, overrides win, and types are the declared ones
    assert cfg.input_spec == ConnectionSpec("serial", device="/dev/ttyACM0", baud=921600)
    assert cfg.outputs == ("udpout:127.0.0.1:14570",)
    assert cfg.system_id == 1
    assert cfg.rates.attitude_hz == 25.0 and isinstance(cfg.rates.attitude_hz, float)
    assert cfg.mqtt.endpoint == MqttUrl(host="broker.local", port=8883, prefix="uav7", tls=True)
    assert cfg.mqtt.password == "1234"  # a string key takes the text even when it looks like a number
    assert cfg.ingest.imu_message == "HIGHRES_IMU"
    assert cfg.ingest.sensor_rotation == "CUSTOM" and cfg.ingest.sensor_rotation_rpy_deg == (0.0, 0.0, 45.0)
    assert cfg.estimator.latitude_deg == -35.36 and cfg.estimator.longitude_deg == 149.17
    assert cfg.estimator.gyro_bias_tau_s == (100.0, 150.5, 200.0)
    assert cfg.estimator.enable_mag_aid is False


def test_optional_keys_are_unset_with_none(tmp_path: Path) -> None:
    path = write(tmp_path, '[estimator]\nlatitude_deg = 10.0\n[mqtt]\nurl = "mqtt://h"\n')
    cfg = load_config(path, ["estimator.latitude_deg=none", "mqtt.url=None", "ingest.mag_message=null"])
    assert cfg.estimator.latitude_deg is None and cfg.mqtt.url is None and cfg.ingest.mag_message is None


def test_value_with_equals_sign_and_bare_strings() -> None:
    cfg = load_config(None, ["mqtt.username=u", "mqtt.password=a=b c", "input=udpout:192.168.1.5:14550"])
    assert cfg.mqtt.password == "a=b c"
    assert cfg.input_spec == ConnectionSpec("udpout", host="192.168.1.5", port=14550)


def _custom() -> ServiceConfig:
    return ServiceConfig(
        input="tcp:[::1]:5760",
        outputs=("udpout:127.0.0.1:14550", "udpin:0.0.0.0:14600", "/dev/ttyUSB0:57600"),
        output_to_input=True,
        system_id=3,
        component_id=191,
        input_queue=100,
        rates=RatesConfig(attitude_hz=33.3, altitude_hz=0.5, health_hz=2.0, heartbeat_hz=1.0),
        mqtt=MqttConfig(
            url="mqtts://localhost:1884/a/b",
            username='o"brien\\',
            password="pässwörd\t",
            insecure=True,
            queue_size=5,
            client_id="id-1",
        ),
        ingest=IngestConfig(
            imu_message="SCALED_IMU2",
            mag_message="RAW_IMU",
            mag_instance=1,
            sensor_rotation="CUSTOM",
            sensor_rotation_rpy_deg=(1.5, -2.25, 300.0),
            source_system=1,
            raw_imu_accel_lsb_m_s2=1.0 / 3.0,
        ),
        estimator=EstimatorParams(
            latitude_deg=-35.36,
            longitude_deg=149.17,
            altitude_m=584.0,
            mag_unit="milligauss",
            gyro_bias_tau_s=(1e-3, 2e5, 300.0),
            enable_baro_aid=False,
        ),
    )


@pytest.mark.parametrize("cfg", [ServiceConfig(), _custom()], ids=["defaults", "custom"])
def test_config_to_toml_round_trips_through_load_config(tmp_path: Path, cfg: ServiceConfig) -> None:
    text = config_to_toml(cfg)
    assert load_config(write(tmp_path, text)) == cfg


@settings(max_examples=60, deadline=None)
# "none" / "null" (any case, any surrounding space) are the documented "unset" words of an optional key
# (an empty or blank string is refused: "none" or leaving the key out unsets it)
@given(
    st.text(max_size=30).filter(lambda s: s.strip() and s.strip().lower() not in ("none", "null")),
    st.floats(1e-3, 1000.0),
)
def test_round_trip_of_any_string_and_rate(
    tmp_path_factory: pytest.TempPathFactory, s: str, hz: float
) -> None:
    cfg = dataclasses.replace(
        ServiceConfig(), mqtt=MqttConfig(client_id=s), rates=RatesConfig(attitude_hz=hz)
    )
    path = tmp_path_factory.mktemp("rt") / "c.toml"
    path.write_text(config_to_toml(cfg), encoding="utf-8")
    assert load_config(str(path)) == cfg


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["rates.attitud_hz=25"], r"unknown key 'rates\.attitud_hz' \(did you mean 'rates\.attitude_hz'\?\)"),
        (["outptus=[]"], r"unknown key 'outptus'"),
        (["logging.level=debug"], r"unknown key 'logging\.level'"),
        (["estimator.filter_rate_hz=0"], r"^estimator\.filter_rate_hz: .*must be > 0"),
        (["estimator.latitude_deg=91"], r"^estimator\.latitude_deg: "),
        (["estimator.mag_unit=furlong"], r"^estimator\.mag_unit: "),
        (["estimator.gyro_bias_tau_s=[1, 2]"], r"^estimator\.gyro_bias_tau_s: expected 3 values"),
        (["estimator.enable_mag_aid=yes"], r"^estimator\.enable_mag_aid: expected true or false"),
        (["rates.attitude_hz=fast"], r"^rates\.attitude_hz: expected a number"),
        (["rates.health_hz=-1"], r"^rates\.health_hz: -1\.0 is outside \(0, 100\] Hz$"),
        (["rates.heartbeat_hz=inf"], r"^rates\.heartbeat_hz: inf is outside \[0\.1, 10\] Hz"),
        (["rates.heartbeat_hz=1e6"], r"^rates\.heartbeat_hz: 1000000\.0 is outside \[0\.1, 10\] Hz"),
        (["rates.attitude_hz=1001"], r"^rates\.attitude_hz: .* is outside \(0, 1000\] Hz$"),
        (["estimator.gyro_range_rad_s=1e-9"], r"^estimator\.gyro_range_rad_s: 1e-09 is outside \[0\.5, "),
        (["estimator.accel_range_m_s2=1"], r"^estimator\.accel_range_m_s2: 1\.0 is outside \[19\.1"),
        (["estimator.decimal_year=3000"], r"^estimator\.decimal_year: 3000\.0 is outside \[2025, 2030\] "),
        (["estimator.decimal_year=2024.9"], r"^estimator\.decimal_year: "),
        (["estimator.gyro_bias_tau_s=[1, 2, 1e9]"], r"^estimator\.gyro_bias_tau_s: 1000000000\.0 is outside"),
        (["ingest.time_jump_s=1e9"], r"^ingest\.time_jump_s: .* is outside \(0, 60\] s$"),
        (["faults.flush_hz=1e6"], r"^faults\.flush_hz: .* is outside \(0, 100\] Hz$"),
        (["selftest.window_s=1e6"], r"^selftest\.window_s: .* is outside \(0, 600\] s$"),
        (["input_queue=100000000"], r"^input_queue: .* is outside \[1, 1000000\] messages$"),
        (['input=""'], r"^input: must not be empty$"),
        (['input="  "'], r"^input: must not be empty$"),
        (['outputs=["udpout:127.0.0.1:14550", ""]'], r"^outputs\[1\]: must not be empty$"),
        (['faults.db=""'], r"^faults\.db: must not be empty \(to unset it"),
        (['mqtt.url=""'], r"^mqtt\.url: must not be empty"),
        (['calibration_file=""'], r"^calibration_file: must not be empty"),
        (["system_id=0"], r"^system_id: "),
        (["component_id=300"], r"^component_id: "),
        (["system_id=1.5"], r"^system_id: expected an integer"),
        (["input_queue=0"], r"^input_queue: "),
        (["input=udpin:0.0.0.0"], r"^input: "),
        (["input=serial0"], r"^input: "),
        (['outputs=["udpout:127.0.0.1:14550", "udpout:h:99999"]'], r"^outputs\[1\]: "),
        (["outputs=[1]"], r"^outputs\[0\]: expected a string"),
        (["mqtt.url=http://broker"], r"^mqtt\.url: "),
        (["mqtt.password=pw"], r"^mqtt\.password: given without a username"),
        (["mqtt.queue_size=0"], r"^mqtt\.queue_size: "),
        (["ingest.imu_message=RAW_IMU9"], r"^ingest\.imu_message: "),
        (["ingest.sensor_rotation=YAW_10"], r"^ingest\.sensor_rotation: "),
        (["ingest.source_system=256"], r"^ingest\.source_system: "),
        (["rates=25"], r"^rates: "),
        (["rates.attitude_hz"], r"expected key=value"),
    ],
)
def test_each_error_names_its_key(overrides: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(None, overrides)


def test_error_key_attribute_is_the_dotted_key() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, ["estimator.filter_rate_hz=0"])
    assert info.value.key == "estimator.filter_rate_hz"
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[rates]\nattitude_hz = 0\n", r"^rates\.attitude_hz: "),
        ("[ratez]\nattitude_hz = 5\n", r"unknown key 'ratez'"),
        ("[rates]\nattitude = 5\n", r"unknown key 'rates\.attitude'"),
        ("rates = 5\n", r"^rates: expected a table"),
        ("[estimator.extra]\nx = 1\n", r"unknown key 'estimator\.extra\.x'"),
        ("[rates\n", r"mav-ahrs\.toml: "),
    ],
)
def test_file_errors_name_the_key_or_the_file(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(write(tmp_path, text))


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(str(tmp_path / "absent.toml"))


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("udpin:0.0.0.0:14551", ConnectionSpec("udpin", host="0.0.0.0", port=14551)),
        ("udp:127.0.0.1:14550", ConnectionSpec("udpin", host="127.0.0.1", port=14550)),
        ("udpin:127.0.0.1:0", ConnectionSpec("udpin", host="127.0.0.1", port=0)),
        ("udpout:gcs.local:14550", ConnectionSpec("udpout", host="gcs.local", port=14550)),
        ("tcp:127.0.0.1:5760", ConnectionSpec("tcp", host="127.0.0.1", port=5760)),
        ("tcp:[::1]:5760", ConnectionSpec("tcp", host="::1", port=5760)),
        ("/dev/ttyACM0,921600", ConnectionSpec("serial", device="/dev/ttyACM0", baud=921600)),
        ("/dev/ttyAMA0:921600", ConnectionSpec("serial", device="/dev/ttyAMA0", baud=921600)),
        ("/dev/ttyUSB0", ConnectionSpec("serial", device="/dev/ttyUSB0", baud=115200)),
        ("COM3,57600", ConnectionSpec("serial", device="COM3", baud=57600)),
        (
            "/dev/serial/by-path/platform-usb-0:1.3:1.0-port0",
            ConnectionSpec("serial", device="/dev/serial/by-path/platform-usb-0:1.3:1.0-port0", baud=115200),
        ),
    ],
)
def test_parse_connection_accepts_mavproxy_style_strings(text: str, spec: ConnectionSpec) -> None:
    assert parse_connection(text) == spec
    assert parse_connection(str(spec)) == spec  # the canonical form parses back


@pytest.mark.parametrize(
    "text",
    [
        "udpin:14551",
        "udpout:127.0.0.1:0",
        "udpout:127.0.0.1:65536",
        "tcp::5760",
        "tcp:127.0.0.1:port",
        "udpout:a b:1",
        "udpin:::1:14550",
        "/dev/ttyACM0,fast",
        "/dev/ttyACM0,0",
        "mqtt://x",
        "",
    ],
)
def test_parse_connection_rejects_malformed_strings(text: str) -> None:
    with pytest.raises(ValueError):
        parse_connection(text)


def test_mqtt_url_defaults() -> None:
    assert parse_mqtt_url("mqtt://broker") == MqttUrl("broker", 1883, "mav-ahrs", tls=False)
    assert parse_mqtt_url("mqtt://broker/") == MqttUrl("broker", 1883, "mav-ahrs", tls=False)
    assert parse_mqtt_url("mqtts://broker:9999/a/b/") == MqttUrl("broker", 9999, "a/b", tls=True)
    # credentials in the URL, as docs/mqtt.md documents them, are accepted by the config check too
    cfg = load_config(None, ["mqtt.url=mqtt://pilot:s%40cret@broker/x"])
    assert cfg.mqtt.endpoint == MqttUrl("broker", 1883, "x", tls=False, username="pilot", password="s@cret")
    assert load_config(None, ["mqtt.url=mqtt://pilot@broker/x", "mqtt.password=pw"]).mqtt.password == "pw"
    for bad in ("mqtt://", "mqtt://h/a/#", "mqtt://h:notaport", "ws://h"):
        with pytest.raises(ValueError):
            parse_mqtt_url(bad)


def test_dataclasses_are_frozen() -> None:
    cfg = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.input = "x"  # type: ignore[misc]
