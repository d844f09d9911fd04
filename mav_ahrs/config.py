"""Service configuration: one TOML file, every key overridable on the command line, validated into
frozen dataclasses. The core gets typed params, never dicts or paths.

TOML layout: the ServiceConfig scalars at the top level, then ``[rates]``, ``[mqtt]``, ``[faults]``,
``[selftest]``, ``[ingest]`` and ``[estimator]`` (every EstimatorParams field; tuples are arrays). An
optional key is unset by leaving it out or by the string ``"none"``. Overrides are
``section.key=value`` (``key=value`` at the top level); the value is read as a TOML value, and as a
bare string if it is not one, so ``rates.attitude_hz=25``, ``input=udpin:0.0.0.0:14551`` and
``outputs=["udpout:127.0.0.1:14550"]`` all work. Every error is a :class:`ConfigError` whose message
starts with the offending key.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Sequence
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, Literal

from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.io.connection import ConnectionSpec, parse_connection
from mav_ahrs.io.mavlink.decode import IngestConfig
from mav_ahrs.io.mqtt_url import MqttUrl, parse_mqtt_url
from mav_ahrs.io.startup import StartupError
from mav_ahrs.io.stream_requests import StreamsConfig


class ConfigError(ValueError):
    """A bad config file, key or value. ``key`` is the dotted key (None for file-level errors)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


# ---------------------------------------------------------------------------- bounds
# Sane ranges of the numeric knobs (issue 9: 1e6 Hz heartbeats, a 1e-9 rad/s gyro range, year 3000
# were accepted). (low, high, low_open, what): low_open excludes the low end. A tuple value is
# checked element by element. Keys not listed are checked by their dataclass only (> 0, finite, ...).
_G = 9.80665
_WMM_FROM, _WMM_UNTIL = 2025.0, 2030.0  # WMM2025 validity (mav_ahrs/core/wmm.py)
BOUNDS: dict[str, tuple[float, float, bool, str]] = {
    "rates.attitude_hz": (0.0, 1000.0, True, "Hz"),
    "rates.altitude_hz": (0.0, 1000.0, True, "Hz"),
    "rates.health_hz": (0.0, 100.0, True, "Hz"),
    "rates.ahrs2_hz": (0.0, 1000.0, False, "Hz (0: not sent)"),
    "rates.heartbeat_hz": (0.1, 10.0, False, "Hz (MAVLink: 1 Hz; a GCS drops a link after ~5 s)"),
    "faults.flush_hz": (0.0, 100.0, True, "Hz"),
    "faults.max_rows": (1, 100_000_000, False, "rows"),
    "selftest.window_s": (0.0, 600.0, True, "s"),
    "selftest.imu_rate_hz": (0.0, 10_000.0, True, "Hz"),
    "selftest.mag_rate_hz": (0.0, 10_000.0, True, "Hz"),
    "selftest.baro_rate_hz": (0.0, 10_000.0, True, "Hz"),
    "streams.imu_hz": (0.0, 1000.0, True, "Hz (ArduPilot and PX4 send IMU messages at up to ~400 Hz)"),
    "streams.baro_hz": (0.0, 200.0, True, "Hz"),
    "streams.gps_hz": (0.0, 50.0, False, "Hz (0: not asked for)"),
    "streams.attitude_hz": (0.0, 400.0, False, "Hz (0: not asked for)"),
    "streams.check_after_s": (0.0, 600.0, True, "s"),
    "streams.ack_timeout_s": (0.0, 30.0, True, "s"),
    "input_queue": (1, 1_000_000, False, "messages"),
    "record_max_mb": (0.0, 1_000_000.0, True, "MB"),
    "mqtt.queue_size": (1, 1_000_000, False, "messages"),
    "estimator.decimal_year": (_WMM_FROM, _WMM_UNTIL, False, "(the WMM2025 model's validity window)"),
    "estimator.altitude_m": (-1000.0, 30_000.0, False, "m AMSL"),
    "estimator.declination_deg": (-180.0, 180.0, False, "deg"),
    "estimator.mag_field_gauss": (0.05, 2.0, False, "gauss (the Earth's field: 0.22..0.67)"),
    "estimator.gyro_range_rad_s": (0.5, 200.0, False, "rad/s (a MEMS gyro: 125..4000 deg/s = 2.2..70)"),
    "estimator.accel_range_m_s2": (2.0 * _G - 0.5, 400.0 * _G, False, "m/s^2 (2 g..400 g)"),
    "estimator.filter_rate_hz": (0.0, 1000.0, True, "Hz"),
    "estimator.imu_max_dt_s": (0.0, 10.0, True, "s"),
    "estimator.alignment_duration_s": (0.0, 600.0, True, "s"),
    "estimator.alignment_timeout_s": (0.0, 3600.0, True, "s"),
    "estimator.baro_timeout_s": (0.0, 600.0, True, "s"),
    "estimator.gravity_gate_sigma": (0.0, 100.0, True, "sigma"),
    "estimator.mag_gate_sigma": (0.0, 100.0, True, "sigma"),
    "estimator.baro_gate_sigma": (0.0, 100.0, True, "sigma"),
    "estimator.mag_norm_tolerance": (0.0, 10.0, True, "(fraction)"),
    "estimator.mag_inclination_tolerance_deg": (0.0, 90.0, True, "deg"),
    "estimator.attitude_valid_sigma_rad": (0.0, math.pi, True, "rad"),
    "estimator.heading_valid_sigma_rad": (0.0, math.pi, True, "rad"),
    "estimator.horizontal_constraint_rate_hz": (0.0, 1000.0, True, "Hz"),
    "estimator.gravity_error_correlation_s": (0.0, 3600.0, False, "s"),
    "estimator.mag_error_correlation_s": (0.0, 3600.0, False, "s"),
    "estimator.gyro_bias_tau_s": (0.0, 1.0e7, True, "s"),
    "estimator.accel_bias_tau_s": (0.0, 1.0e7, True, "s"),
    "ingest.time_jump_s": (0.0, 60.0, True, "s"),
    "ingest.reboot_threshold_s": (0.0, 3600.0, True, "s"),
    "ingest.source_silent_s": (0.0, 3600.0, True, "s"),
    "ingest.mag_expected_gauss": (0.05, 2.0, False, "gauss"),
    "ingest.raw_imu_accel_lsb_m_s2": (0.0, 1.0, True, "m/s^2 per LSB"),
    "ingest.raw_imu_gyro_lsb_rad_s": (0.0, 1.0, True, "rad/s per LSB"),
    "ingest.raw_imu_mag_lsb_gauss": (0.0, 1.0, True, "gauss per LSB"),
}
_EMPTY_OK = {"mqtt.password"}  # an empty MQTT password is legal


def _num(x: float) -> str:
    return f"{x:g}" if abs(x) < 1e6 else f"{x:.0f}"


def _range_text(lo: float, hi: float, lo_open: bool) -> str:
    return f"{'(' if lo_open else '['}{_num(lo)}, {_num(hi)}]"


def check_bounds(prefix: str, obj: object) -> None:
    """Raise ValueError ``"name: value is outside [lo, hi] unit"`` for a knob of ``obj`` out of range.

    ``prefix``: the section ("rates") or "" for the top level; the message starts with the bare
    field name, as the dataclasses' own messages do.
    """
    for f in fields(obj):  # type: ignore[arg-type]
        bound = BOUNDS.get(f"{prefix}.{f.name}" if prefix else f.name)
        value = getattr(obj, f.name)
        if bound is None or value is None:
            continue
        lo, hi, lo_open, what = bound
        for v in value if isinstance(value, tuple) else (value,):
            above_lo = lo < v if lo_open else lo <= v
            if not (isinstance(v, int | float) and math.isfinite(v) and above_lo and v <= hi):
                raise ValueError(f"{f.name}: {v!r} is outside {_range_text(lo, hi, lo_open)} {what}")


# ---------------------------------------------------------------------------- state paths
def state_dir() -> str:
    """Where the service keeps its state (fault log, pending params, signing state) by default, never
    the working directory: ``$STATE_DIRECTORY`` (systemd's ``StateDirectory=``), else
    ``$XDG_STATE_HOME/mav-ahrs``, else ``/var/lib/mav-ahrs`` for root (a system service, a container),
    else ``~/.local/state/mav-ahrs``. Created when the first file is written."""
    env = os.environ
    systemd = env.get("STATE_DIRECTORY", "").split(":")[0]
    if systemd:
        return systemd
    xdg = env.get("XDG_STATE_HOME", "")
    if xdg:
        return os.path.join(xdg, "mav-ahrs")
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        return "/var/lib/mav-ahrs"
    return os.path.join(os.path.expanduser("~"), ".local", "state", "mav-ahrs")


def default_faults_db() -> str:
    return os.path.join(state_dir(), "faults.sqlite")


def default_params_file() -> str:
    return os.path.join(state_dir(), "params.json")


def _readable_file(name: str, path: str, what: str) -> None:
    """ValueError ``"name: path: <why>; expected <what>"`` unless ``path`` is a readable regular file."""
    try:
        with open(path, "rb"):
            pass
    except OSError as e:
        raise ValueError(f"{name}: {path}: {e.strerror or e}; expected {what}") from None
    if not os.path.isfile(path):
        raise ValueError(f"{name}: {path}: not a regular file; expected {what}")


# ---------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class RatesConfig:
    """Default output rates, Hz (MAV_CMD_SET_MESSAGE_INTERVAL may change them at run time)."""

    attitude_hz: float = 50.0
    """ATTITUDE_QUATERNION and ATTITUDE."""
    altitude_hz: float = 10.0
    """ALTITUDE."""
    health_hz: float = 1.0
    """SYS_STATUS and ESTIMATOR_STATUS (and the MQTT health topic)."""
    heartbeat_hz: float = 1.0
    """HEARTBEAT."""
    ahrs2_hz: float = 0.0
    """AHRS2, ArduPilot's message for a second estimator, which MAVProxy (``graph AHRS2.roll``) and
    Mission Planner show beside the autopilot's ATTITUDE with no set-up; 0: not sent. Off by default:
    an ArduPilot autopilot sends its own AHRS2 on the same system, and a ground station that does not
    tell the components apart would mix the two."""

    def __post_init__(self) -> None:
        check_bounds("rates", self)


@dataclass(frozen=True)
class MqttConfig:
    """MQTT publisher. ``url`` None: no MQTT."""

    url: str | None = None
    """mqtt://[USER[:PASS]@]HOST[:PORT][/PREFIX] or mqtts://... (TLS); the prefix defaults to 'mav-ahrs'."""
    username: str | None = None
    password: str | None = None
    ca_file: str | None = None
    """CA certificate bundle for mqtts (None: the system's)."""
    insecure: bool = False
    """mqtts without certificate or host-name verification (testing only)."""
    queue_size: int = 1000
    """Bounded publish queue; the oldest message is dropped (and counted) when full."""
    client_id: str | None = None
    """None: the client library picks one."""

    def __post_init__(self) -> None:
        if self.url is not None:
            try:
                parse_mqtt_url(self.url)
            except ValueError as e:
                raise ValueError(f"url: {e}") from None
        check_bounds("mqtt", self)
        tls = self.url is not None and parse_mqtt_url(self.url).tls
        for name in ("ca_file", "insecure"):
            if getattr(self, name) and self.url is not None and not tls:
                raise ValueError(f"{name}: needs an mqtts:// url (mqtt.url is plain {self.url!r})")
        if self.ca_file is not None and self.url is not None:
            _readable_file("ca_file", self.ca_file, "a PEM CA bundle; leave the key out for the system's CAs")
        url_user = parse_mqtt_url(self.url).username if self.url is not None else None
        if self.password is not None and self.username is None and url_user is None:
            raise ValueError("password: given without a username (mqtt.username or user@ in the URL)")

    @property
    def endpoint(self) -> MqttUrl | None:
        return parse_mqtt_url(self.url) if self.url is not None else None


@dataclass(frozen=True)
class FaultsConfig:
    """Built-in test fault log (SQLite, WAL). ``db`` None: no fault log (the checks still run)."""

    db: str | None = field(default_factory=default_faults_db)
    """Path of the fault-log database (default: faults.sqlite in :func:`state_dir`; relative: to the
    working directory; "none": no fault log)."""
    max_rows: int = 100_000
    """Rotation: the oldest events beyond this many rows are deleted."""
    flush_hz: float = 5.0
    """Batched writes per second (at most 1 / flush_hz s of events is lost on kill -9)."""

    def __post_init__(self) -> None:
        check_bounds("faults", self)


@dataclass(frozen=True)
class SelftestConfig:
    """Power-on self-test (mav_ahrs/selftest.py): inputs present at their rates, values in range,
    calibration file valid, fault log writable. Rates are distinct samples per second of sample time."""

    enabled: bool = True
    window_s: float = 5.0
    """Wall-clock seconds of input judged, from the first sample (waited for at most this long too)."""
    imu_rate_hz: float = 50.0
    """Lowest expected IMU rate (a ground station's 1-10 Hz stream is far below: it fails)."""
    mag_rate_hz: float = 10.0
    """Lowest expected rate of new magnetometer values (ArduPilot's compass: 10 Hz and up)."""
    baro_rate_hz: float = 10.0
    """Lowest expected rate of new barometer values."""
    rate_tolerance: float = 0.2
    """A stream passes at >= (1 - rate_tolerance) x its expected rate (timing jitter, a lost packet)."""
    max_out_of_range: float = 0.01
    """Fraction of a stream's samples allowed outside the built-in test's limits (docs/bit.md)."""

    def __post_init__(self) -> None:
        check_bounds("selftest", self)
        for name in ("rate_tolerance", "max_out_of_range"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"{name}: must be in [0, 1) (got {v!r})")


def _id_ok(v: int | None, lo: int = 1) -> bool:
    return v is None or lo <= v <= 255


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``mav-ahrs run`` needs."""

    input: str = "udpin:0.0.0.0:14551"
    """Autopilot link (``mav-ahrs run --input``, alias ``--master``): udpin:HOST:PORT, udpout:HOST:PORT,
    tcp:HOST:PORT (client), tcpin:HOST:PORT (server), /dev/ttyACM0,921600."""
    outputs: tuple[str, ...] = ("udpout:127.0.0.1:14550",)
    """Ground-station endpoints for our messages."""
    output_to_input: bool = False
    """Also send our messages back over the autopilot link."""
    system_id: int | None = None
    """Our MAVLink system id; None: the autopilot's."""
    component_id: int = 200
    """Our MAVLink component id (MAV_COMP_ID_IMU)."""
    input_queue: int = 4096
    """Bounded input queue (messages); the oldest is shed when the estimator falls behind."""
    factory: bool = False
    """Ask for factory mode at power-on (``mav-ahrs run --factory``); needs factory_key_hex too."""
    factory_key_hex: str | None = None
    """MAVLink 2 signing key for factory mode: 32 bytes as 64 hex digits (docs/params.md). Prefer
    factory_key_file or the MAV_AHRS_FACTORY_KEY environment variable: ``--set`` shows in ps."""
    factory_key_file: str | None = None
    """File holding the factory signing key (64 hex digits; surrounding whitespace ignored). It should
    be mode 0600: a group- or world-readable file loads with a warning."""
    params_file: str | None = field(default_factory=default_params_file)
    """Pending parameter set written in factory mode, applied at the next power-on (default: params.json
    in :func:`state_dir`, with the signing state beside it; None: no file)."""
    calibration_file: str | None = None
    """Calibration store (docs/calibration.md), loaded and checked at power-on (None: run uncalibrated)."""
    calibration_required: bool = False
    """Refuse to start when the calibration file is missing or refused (default: run flagged uncalibrated)."""
    sensor_id: str | None = None
    """The IMU's identity; a calibration file made for another sensor is refused (None: not checked)."""
    record_tlog: str | None = None
    """Factory mode only (``--record FILE``): write every received frame to this .tlog."""
    record_max_mb: float = 2048.0
    """Recording stops (with a fault event) when the .tlog reaches this size."""
    rates: RatesConfig = field(default_factory=RatesConfig)
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    selftest: SelftestConfig = field(default_factory=SelftestConfig)
    streams: StreamsConfig = field(default_factory=StreamsConfig)
    ingest: IngestConfig = field(default_factory=IngestConfig)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)

    def __post_init__(self) -> None:
        try:
            parse_connection(self.input)
        except ValueError as e:
            raise ValueError(f"input: {e}") from None
        for i, out in enumerate(self.outputs):
            try:
                parse_connection(out)
            except ValueError as e:
                raise ValueError(f"outputs[{i}]: {e}") from None
        if not _id_ok(self.system_id):
            raise ValueError(f"system_id: {self.system_id} is outside 1..255")
        if not _id_ok(self.component_id):
            raise ValueError(f"component_id: {self.component_id} is outside 1..255")
        if self.factory_key_hex is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", self.factory_key_hex):
            raise ValueError("factory_key_hex: expected 64 hex digits (a 32-byte key)")
        if self.calibration_required and self.calibration_file is None:
            raise ValueError("calibration_required: true, but no calibration_file is configured")
        check_bounds("", self)

    @property
    def input_spec(self) -> ConnectionSpec:
        return parse_connection(self.input)

    @property
    def output_specs(self) -> tuple[ConnectionSpec, ...]:
        return tuple(parse_connection(s) for s in self.outputs)


SECTIONS: dict[str, type] = {
    "rates": RatesConfig,
    "mqtt": MqttConfig,
    "faults": FaultsConfig,
    "selftest": SelftestConfig,
    "streams": StreamsConfig,
    "ingest": IngestConfig,
    "estimator": EstimatorParams,
}


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


_TOP_HINTS = {k: v for k, v in _hints(ServiceConfig).items() if k not in SECTIONS}
_SECTION_HINTS = {name: _hints(cls) for name, cls in SECTIONS.items()}


def _all_keys() -> list[str]:
    keys = list(_TOP_HINTS)
    for name, hints in _SECTION_HINTS.items():
        keys += [f"{name}.{k}" for k in hints]
    return keys


def _unknown(key: str) -> ConfigError:
    close = difflib.get_close_matches(key, _all_keys(), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return ConfigError(f"unknown key '{key}'{hint}", key)


# ---------------------------------------------------------------------------- value coercion
def _is_none_word(v: object) -> bool:
    return isinstance(v, str) and v.strip().lower() in ("none", "null")


def _optional_inner(tp: Any) -> tuple[Any, bool]:
    """(type without None, whether None is allowed)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], len(args) != len(typing.get_args(tp))
    return tp, False


def _coerce(key: str, value: Any, tp: Any) -> Any:
    inner, nullable = _optional_inner(tp)
    if nullable and _is_none_word(value):
        return None
    origin = typing.get_origin(inner)
    if origin is Literal:
        choices = typing.get_args(inner)
        if value not in choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(str, choices))}", key)
        return value
    if origin is tuple:
        args = typing.get_args(inner)
        if isinstance(value, str) and len(args) == 2 and args[1] is Ellipsis:
            value = [value]  # one endpoint given as a bare string
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected an array, got {value!r}", key)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}", key)
        return tuple(_coerce(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if inner is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}", key)
        return value
    if inner is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}", key)
        return value
    if inner is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}", key)
        return float(value)
    if inner is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}", key)
        if not value.strip() and key not in _EMPTY_OK:
            unset = ' (to unset it, leave it out or write "none")' if nullable else ""
            raise ConfigError(f"{key}: must not be empty{unset}", key)
        return value
    raise ConfigError(f"{key}: unsupported type {inner!r}", key)  # pragma: no cover


def _parse_override_value(text: str, tp: Any) -> Any:
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()
    inner, _ = _optional_inner(tp)
    if inner is str and not isinstance(value, str):
        return text.strip()  # e.g. mqtt.password=1234: a string field takes the text as written
    return value


# ---------------------------------------------------------------------------- the factory key
FACTORY_KEY_ENV = "MAV_AHRS_FACTORY_KEY"
_KEY_RE = re.compile(r"[0-9a-fA-F]{64}")
log = logging.getLogger("mav_ahrs.config")


def _readable_by_others(path: str) -> int:
    """The group/world permission bits of ``path`` (0 if they cannot be read)."""
    try:
        return os.stat(path).st_mode & 0o077
    except OSError:
        return 0


def _resolve_factory_key(cfg: ServiceConfig, toml_path: str | None, toml_has_key: bool) -> ServiceConfig:
    """factory_key_hex from factory_key_file or the environment; one warning line per exposed key.

    Order: factory_key_hex (TOML or --set), else factory_key_file, else $MAV_AHRS_FACTORY_KEY.
    Messages never echo the key.
    """
    if toml_has_key and toml_path is not None and _readable_by_others(toml_path) & 0o044:
        log.warning(
            "config %s holds factory_key_hex and is readable by group/others (mode %03o): "
            "chmod 600 it, or move the key to factory_key_file (0600) or $%s",
            toml_path, os.stat(toml_path).st_mode & 0o777, FACTORY_KEY_ENV,
        )  # fmt: skip
    if cfg.factory_key_file is not None:
        if cfg.factory_key_hex is not None:
            raise ConfigError(
                "factory_key_file: give the key one way, factory_key_hex or factory_key_file, not both",
                "factory_key_file",
            )
        path = cfg.factory_key_file
        try:
            with open(path, encoding="ascii", errors="replace") as fh:
                text = fh.read(4096).strip()
        except OSError as e:
            why = e.strerror or e
            raise ConfigError(f"factory_key_file: {path}: cannot read ({why})", "factory_key_file") from None
        if not _KEY_RE.fullmatch(text):
            raise ConfigError(
                f"factory_key_file: {path}: expected 64 hex digits (a 32-byte key)", "factory_key_file"
            )
        others = _readable_by_others(path)
        if others:
            log.warning(
                "factory_key_file %s is accessible by group/others (mode %03o): chmod 600 %s",
                path, os.stat(path).st_mode & 0o777, path,
            )  # fmt: skip
        return dataclasses.replace(cfg, factory_key_hex=text)
    env = os.environ.get(FACTORY_KEY_ENV)
    if cfg.factory_key_hex is None and env is not None and env.strip():
        if not _KEY_RE.fullmatch(env.strip()):
            raise ConfigError(f"{FACTORY_KEY_ENV}: expected 64 hex digits (a 32-byte key)", FACTORY_KEY_ENV)
        return dataclasses.replace(cfg, factory_key_hex=env.strip())
    return cfg


def _key_from_elsewhere(cfg: ServiceConfig) -> str | None:
    """Where a resolved key came from, if not from factory_key_hex itself (the TOML writer omits it)."""
    if cfg.factory_key_hex is None:
        return None
    if cfg.factory_key_file is not None:
        return "factory_key_file"
    env = os.environ.get(FACTORY_KEY_ENV, "").strip()
    if env and env.lower() == cfg.factory_key_hex.lower():
        return FACTORY_KEY_ENV
    return None


# ---------------------------------------------------------------------------- loading
def load_config(path: str | None = None, overrides: Sequence[str] = ()) -> ServiceConfig:
    """Defaults <- TOML file (if given) <- overrides (``section.key=value``), validated; then the
    factory key from factory_key_file or $MAV_AHRS_FACTORY_KEY if factory_key_hex is not given."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as e:
            raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
        except UnicodeDecodeError as e:
            raise ConfigError(
                f"{path}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start}); "
                "save the TOML file as UTF-8"
            ) from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: {e}") from None
    file_keys = set(data)
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {item!r}: expected key=value, e.g. rates.attitude_hz=25")
        section, dot, name = key.partition(".")
        if not dot:
            if key in SECTIONS:
                raise ConfigError(f"{key}: set its keys one by one, e.g. {key}.KEY=VALUE", key)
            if key not in _TOP_HINTS:
                raise _unknown(key)
            data[key] = _parse_override_value(text, _TOP_HINTS[key])
            continue
        hints = _SECTION_HINTS.get(section)
        if hints is None or name not in hints:
            raise _unknown(key)
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{section}: expected a table", section)
        table[name] = _parse_override_value(text, hints[name])
    toml_has_key = path is not None and "factory_key_hex" in file_keys
    return _resolve_factory_key(_build(data), path, toml_has_key)


def _build(data: dict[str, Any]) -> ServiceConfig:
    top: dict[str, Any] = {}
    for key, value in data.items():
        if key in SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a table [{key}]", key)
            continue
        if key not in _TOP_HINTS:
            raise _unknown(key)
        top[key] = _coerce(key, value, _TOP_HINTS[key])
    for section, cls in SECTIONS.items():
        table = data.get(section, {})
        hints = _SECTION_HINTS[section]
        kwargs: dict[str, Any] = {}
        for name, value in table.items():
            key = f"{section}.{name}"
            if isinstance(value, dict):
                raise _unknown(f"{key}.{next(iter(value), '')}".rstrip("."))
            if name not in hints:
                raise _unknown(key)
            kwargs[name] = _coerce(key, value, hints[name])
        try:
            top[section] = cls(**kwargs)
            if section in ("estimator", "ingest", "streams"):  # not ours: their bounds are checked here
                check_bounds(section, top[section])
        except ValueError as e:
            # The dataclasses' own messages start with the field name.
            raise ConfigError(f"{section}.{e}", f"{section}.{str(e).partition(':')[0]}") from None
    try:
        return ServiceConfig(**top)
    except ValueError as e:
        raise ConfigError(str(e), str(e).partition(":")[0]) from None


# ---------------------------------------------------------------------------- writing
def _toml_string(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr round-trips exactly
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")  # pragma: no cover


def _toml_lines(obj: Any, skip: tuple[str, ...] = ()) -> list[str]:
    lines = []
    for f in fields(obj):
        if f.name in skip:
            continue
        v = getattr(obj, f.name)
        if v is None:
            default = f.default if f.default is not MISSING else None
            if f.default_factory is not MISSING:
                default = f.default_factory()
            # Unset and unset by default: a comment keeps the key visible; otherwise say so.
            lines.append(f"# {f.name} = (unset)" if default is None else f'{f.name} = "none"')
        else:
            lines.append(f"{f.name} = {_toml_value(v)}")
    return lines


def config_to_toml(cfg: ServiceConfig) -> str:
    """The effective config as TOML; ``load_config`` of it gives ``cfg`` back (a key read from
    factory_key_file or the environment is not written: it is read from there again)."""
    source = _key_from_elsewhere(cfg)
    skip = (*SECTIONS, "factory_key_hex") if source else tuple(SECTIONS)
    lines = ["# mav-ahrs configuration", *_toml_lines(cfg, skip=skip)]
    if source:
        lines.append(f"# factory_key_hex = (from {source})")
    for section in SECTIONS:
        lines += ["", f"[{section}]", *_toml_lines(getattr(cfg, section))]
    return "\n".join(lines) + "\n"


__all__ = [
    "FACTORY_KEY_ENV",
    "ConfigError",
    "ConnectionSpec",
    "FaultsConfig",
    "MqttConfig",
    "RatesConfig",
    "SelftestConfig",
    "ServiceConfig",
    "StartupError",
    "StreamsConfig",
    "config_to_toml",
    "load_config",
    "parse_connection",
    "parse_mqtt_url",
]
