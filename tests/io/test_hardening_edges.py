"""Issue 9, the edges: wire encoders under extreme values (property test, decoded back with pymavlink),
config bounds, start-up errors as one line, the factory key from a file or the environment, and
replay of a file that is not a regular file.

The CLI cases run the real ``mav-ahrs`` console script in a subprocess and check its exit status and
that stderr is exactly one line with no traceback.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import HOST, MAV_AHRS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]
from still_vehicle import still_estimator

from mav_ahrs import HealthFlags
from mav_ahrs.config import FACTORY_KEY_ENV, ConfigError, config_to_toml, load_config
from mav_ahrs.io.mavlink.encode import NonFiniteOutput, OutputEncoder, wire_times

# ---------------------------------------------------------------------------------------- encoders
_FLT_MAX = 3.4028234663852886e38


def _aligned() -> Any:
    return still_estimator(4.0).output()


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
    alt=st.lists(floats, min_size=4, max_size=4),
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
        pressure_altitude_m=alt[3],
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
    if all(_finite32(v) for v in (*alt[:2], alt[3])):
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


def start_up_error(proc: subprocess.CompletedProcess[str], *words: str, status: int = 1) -> str:
    """A start-up failure: exit ``status``, the last stderr line is the one-line error, every other
    line is an ordinary log record (the service logs "link up" before a later endpoint fails)."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == status, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert lines and lines[-1].startswith("mav-ahrs: "), proc.stderr
    assert all(LOG_LINE.match(ln) for ln in lines[:-1]), proc.stderr
    for w in words:
        assert w in lines[-1], (w, lines[-1])
    return lines[-1]


LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ (INFO|WARNING) mav_ahrs\.")


# ------------------------------------------------------------------------- config errors: one line
@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--input", ""), ("input: must not be empty",)),
        (("--out", ""), ("outputs[0]: must not be empty",)),
        (("--set", "rates.heartbeat_hz=1e6"), ("rates.heartbeat_hz", "[0.1, 10] Hz")),
        (("--set", "estimator.gyro_range_rad_s=1e-9"), ("estimator.gyro_range_rad_s", "[0.5, 200]")),
        (("--set", "estimator.decimal_year=3000"), ("estimator.decimal_year", "[2025, 2030]")),
        (("--input", "udpin:127.0.0.1:70000"), ("input:", "1..65535")),
    ],
)
def test_config_errors_are_one_line_with_exit_status_2(args: tuple[str, ...], words: tuple[str, ...]) -> None:
    line = one_line_error(run_cli("run", *args, *QUIET), "mav-ahrs: config error: ", *words)
    assert "14551" not in line or "70000" in line  # '--input ""' is refused, not udpin:0.0.0.0:14551


def test_verbose_adds_the_traceback_to_a_config_error() -> None:
    proc = run_cli("run", "-v", "--set", "rates.heartbeat_hz=0", *QUIET)
    assert proc.returncode == 2 and "Traceback" in proc.stderr
    assert proc.stderr.rstrip().splitlines()[-1].startswith("mav-ahrs: config error: rates.heartbeat_hz")


# ------------------------------------------------------------------------- the seven start-up cases
@pytest.fixture()
def busy_udp_port() -> Any:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((HOST, 0))
    yield sock.getsockname()[1]
    sock.close()


def test_start_up_non_utf8_config_file(tmp_path: Path) -> None:
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes('sensor_id = "Gerät"\n'.encode("latin-1"))
    line = one_line_error(run_cli("run", "--config", str(cfg), *QUIET), str(cfg), "not UTF-8", "0xe4")
    print(line)


def test_start_up_unresolvable_input_host() -> None:
    proc = run_cli("run", "--input", "udpin:no-such-host.invalid:14551", *QUIET)
    print(start_up_error(proc, "udpin:no-such-host.invalid:14551", "cannot resolve"))


def test_start_up_unresolvable_output_host() -> None:
    args = ("--input", f"udpin:{HOST}:0", "--out", "udpout:no-such-host.invalid:14550")
    proc = run_cli("run", *args, *QUIET)
    print(start_up_error(proc, "udpout:no-such-host.invalid:14550", "cannot resolve"))


def test_start_up_input_port_in_use(busy_udp_port: int) -> None:
    args = ("--input", f"udpin:{HOST}:{busy_udp_port}")
    print(start_up_error(run_cli("run", *args, *QUIET), f"port {busy_udp_port} is already in use"))


def test_start_up_non_local_bind_address() -> None:
    line = start_up_error(run_cli("run", "--input", "udpin:192.0.2.1:14551", *QUIET), "192.0.2.1")
    assert "not an address of this machine" in line and "0.0.0.0" in line
    print(line)


def test_start_up_missing_mqtt_ca_file(tmp_path: Path) -> None:
    args = ("--mqtt", "mqtts://127.0.0.1:8883", "--set", f'mqtt.ca_file="{tmp_path / "absent.pem"}"')
    line = one_line_error(run_cli("run", *args, *QUIET), "mqtt.ca_file", "absent.pem", "No such file")
    print(line)


def test_start_up_mqtt_ca_file_that_is_not_a_certificate(tmp_path: Path) -> None:
    bad = tmp_path / "garbage.pem"
    bad.write_text("not a certificate\n")
    args = ("--input", f"udpin:{HOST}:0", "--mqtt", "mqtts://127.0.0.1:8883")
    args += ("--set", f'mqtt.ca_file="{bad}"')
    print(start_up_error(run_cli("run", *args, *QUIET), "mqtt.ca_file", "garbage.pem", "cannot load CA"))
    # and a directory given as the CA file is a config error naming it
    args = ("--mqtt", "mqtts://127.0.0.1:8883", "--set", f'mqtt.ca_file="{tmp_path}"')
    one_line_error(run_cli("run", *args, *QUIET), "mqtt.ca_file", str(tmp_path))


# ------------------------------------------------------------------------------ the factory key
KEY = "a1" * 32


def test_factory_key_from_a_0600_file_loads_silently(tmp_path: Path, caplog: Any) -> None:
    key_file = tmp_path / "key"
    key_file.write_text(KEY + "\n")
    key_file.chmod(0o600)
    cfg = load_config(None, [f'factory_key_file="{key_file}"'])
    assert cfg.factory_key_hex == KEY and not caplog.records
    # the TOML writer does not copy the key out of the file, and reads it back from the file
    text = config_to_toml(cfg)
    assert KEY not in text and "(from factory_key_file)" in text
    (tmp_path / "c.toml").write_text(text)
    assert load_config(str(tmp_path / "c.toml")) == cfg


def test_factory_key_file_readable_by_others_warns_once_in_one_line(tmp_path: Path, caplog: Any) -> None:
    key_file = tmp_path / "key"
    key_file.write_text(KEY)
    key_file.chmod(0o644)
    cfg = load_config(None, [f'factory_key_file="{key_file}"'])
    assert cfg.factory_key_hex == KEY
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "chmod 600" in warnings[0].getMessage()
    assert "\n" not in warnings[0].getMessage() and KEY not in warnings[0].getMessage()


@pytest.mark.parametrize(
    ("content", "message"),
    [("abc", "expected 64 hex digits"), (None, "cannot read")],
)
def test_bad_factory_key_file_is_a_config_error_without_the_key(
    tmp_path: Path, content: str | None, message: str
) -> None:
    key_file = tmp_path / "key"
    if content is not None:
        key_file.write_text(content)
    with pytest.raises(ConfigError, match=f"^factory_key_file: .*{message}"):
        load_config(None, [f'factory_key_file="{key_file}"'])


def test_factory_key_hex_and_file_together_is_an_error(tmp_path: Path) -> None:
    key_file = tmp_path / "key"
    key_file.write_text(KEY)
    key_file.chmod(0o600)
    with pytest.raises(ConfigError, match=r"^factory_key_file: give the key one way"):
        load_config(None, [f'factory_key_file="{key_file}"', f"factory_key_hex={KEY}"])


def test_factory_key_from_the_environment(monkeypatch: Any) -> None:
    monkeypatch.setenv(FACTORY_KEY_ENV, KEY)
    cfg = load_config()
    assert cfg.factory_key_hex == KEY
    assert KEY not in config_to_toml(cfg)
    assert load_config(None, ["factory_key_hex=" + "b2" * 32]).factory_key_hex == "b2" * 32  # config wins
    monkeypatch.setenv(FACTORY_KEY_ENV, "not-a-key")
    with pytest.raises(ConfigError, match=f"^{FACTORY_KEY_ENV}: expected 64 hex digits"):
        load_config()


def test_world_readable_toml_holding_the_key_warns(tmp_path: Path, caplog: Any) -> None:
    path = tmp_path / "c.toml"
    path.write_text(f'factory_key_hex = "{KEY}"\n')
    path.chmod(0o644)
    assert load_config(str(path)).factory_key_hex == KEY
    assert [r.getMessage() for r in caplog.records if "readable by group/others" in r.getMessage()]
    caplog.clear()
    path.chmod(0o600)
    load_config(str(path))
    assert not caplog.records


def test_cli_warns_that_a_key_given_with_set_shows_in_proc_cmdline(tmp_path: Path) -> None:
    env = {**os.environ, FACTORY_KEY_ENV: ""}
    proc = run_cli("run", "--set", f"factory_key_hex={KEY}", "--print-config", env=env)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "/proc/PID/cmdline" in lines[0] and KEY not in lines[0]
    # while a key from the environment is used, not printed, and not warned about
    env[FACTORY_KEY_ENV] = KEY
    proc = run_cli("run", "--print-config", env=env)
    assert proc.returncode == 0 and not proc.stderr and KEY not in proc.stdout
    assert f"(from {FACTORY_KEY_ENV})" in proc.stdout


# -------------------------------------------------------------------------- replay of a non-file
@pytest.mark.parametrize("kind", ["fifo", "directory", "char device"])
def test_replay_refuses_a_fifo_a_directory_or_a_device_without_blocking(tmp_path: Path, kind: str) -> None:
    if kind == "fifo":
        path = tmp_path / "pipe.tlog"
        os.mkfifo(path)
    elif kind == "directory":
        path = tmp_path / "dir.tlog"
        path.mkdir()
    else:
        path = Path("/dev/null")
    t0 = time.monotonic()
    proc = run_cli("replay", str(path), "--out", str(tmp_path / "out"), timeout=120.0)
    line = one_line_error(proc, "mav-ahrs replay: ", str(path), "not a log file")
    assert kind.split()[0] in line.lower()
    assert time.monotonic() - t0 < 120.0
