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

import difflib
import math
import re
import tomllib
import types
import typing
from collections.abc import Sequence
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, Literal
from urllib.parse import urlsplit

from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.io.ingest import IngestConfig

ConnectionKind = Literal["udpin", "udpout", "tcp", "serial"]
_NETWORK_KINDS: dict[str, ConnectionKind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
}
_WINDOWS_PORT = re.compile(r"COM\d+([,:]|$)", re.IGNORECASE)
DEFAULT_SERIAL_BAUD = 115200  # as pymavlink's mavutil
DEFAULT_MQTT_PREFIX = "mav-ahrs"


class ConfigError(ValueError):
    """A bad config file, key or value. ``key`` is the dotted key (None for file-level errors)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


# ---------------------------------------------------------------------------- connection strings
@dataclass(frozen=True)
class ConnectionSpec:
    """A parsed MAVProxy-style connection string."""

    kind: ConnectionKind
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        host = f"[{self.host}]" if self.host and ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


_CONNECTION_HELP = (
    "expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device "
    "such as /dev/ttyACM0,921600 or /dev/ttyAMA0:921600"
)


def parse_connection(s: str) -> ConnectionSpec:
    """Parse ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` (``udp:`` = ``udpin:``),
    or a serial device ``DEVICE[,BAUD]`` / ``DEVICE[:BAUD]`` (``/dev/...`` or ``COMn``).

    ``HOST`` may be a bracketed IPv6 address. Raises ValueError with a readable message.
    """
    text = s.strip()
    scheme, sep, rest = text.partition(":")
    scheme = scheme.lower()
    if sep and scheme in _NETWORK_KINDS:
        kind = _NETWORK_KINDS[scheme]
        host, port = _host_port(s, rest, allow_port_zero=kind == "udpin")
        return ConnectionSpec(kind, host=host, port=port)
    if text.startswith(("/", "./")) or _WINDOWS_PORT.match(text):
        device, baud = text, DEFAULT_SERIAL_BAUD
        for delim in (",", ":"):
            head, sep, tail = text.rpartition(delim)
            if sep and tail.isdigit() and head:
                device, baud = head, int(tail)
                break
            if sep and delim == "," and head:
                raise ValueError(f"{s!r}: baud {tail!r} is not a positive integer")
        if baud <= 0:
            raise ValueError(f"{s!r}: baud must be > 0")
        return ConnectionSpec("serial", device=device, baud=baud)
    raise ValueError(f"{s!r}: {_CONNECTION_HELP}")


def _host_port(original: str, rest: str, allow_port_zero: bool) -> tuple[str, int]:
    if rest.startswith("["):
        host, sep, tail = rest[1:].partition("]")
        if not sep or not tail.startswith(":"):
            raise ValueError(f"{original!r}: {_CONNECTION_HELP}")
        port_text = tail[1:]
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise ValueError(f"{original!r}: {_CONNECTION_HELP}")
    if not host or any(c.isspace() or c in "/[]" for c in host) or (":" in host and not rest.startswith("[")):
        raise ValueError(f"{original!r}: bad host {host!r}")
    if not port_text.isdigit():
        raise ValueError(f"{original!r}: port {port_text!r} is not a number")
    port = int(port_text)
    if not (0 if allow_port_zero else 1) <= port <= 65535:
        raise ValueError(f"{original!r}: port {port} is outside 1..65535")
    return host, port


# ---------------------------------------------------------------------------- MQTT URL
@dataclass(frozen=True)
class MqttEndpoint:
    tls: bool
    host: str
    port: int
    prefix: str  # topic prefix, no leading or trailing "/"


def parse_mqtt_url(url: str) -> MqttEndpoint:
    """``mqtt://HOST[:PORT][/PREFIX]`` (port 1883) or ``mqtts://...`` (TLS, port 8883)."""
    parts = urlsplit(url.strip())
    if parts.scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"{url!r}: expected mqtt://HOST[:PORT][/PREFIX] or mqtts://...")
    if parts.username is not None or parts.password is not None:
        raise ValueError(f"{url!r}: put credentials in mqtt.username / mqtt.password, not in the URL")
    if any(c in url for c in "?#+"):
        raise ValueError(f"{url!r}: '?', '#' and '+' are not allowed (MQTT wildcards, URL query)")
    try:
        port = parts.port
    except ValueError as e:
        raise ValueError(f"{url!r}: {e}") from None
    if not parts.hostname:
        raise ValueError(f"{url!r}: no host")
    tls = parts.scheme == "mqtts"
    prefix = parts.path.strip("/") or DEFAULT_MQTT_PREFIX
    if "//" in prefix:
        raise ValueError(f"{url!r}: topic prefix {prefix!r} has an empty level")
    return MqttEndpoint(tls, parts.hostname, port if port is not None else (8883 if tls else 1883), prefix)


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

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{f.name}: must be > 0 (got {v!r})")


@dataclass(frozen=True)
class MqttConfig:
    """MQTT publisher. ``url`` None: no MQTT."""

    url: str | None = None
    """mqtt://HOST[:PORT][/PREFIX] or mqtts://... (TLS); the prefix defaults to 'mav-ahrs'."""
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
        if self.queue_size < 1:
            raise ValueError(f"queue_size: must be >= 1 (got {self.queue_size})")
        if self.password is not None and self.username is None:
            raise ValueError("password: given without a username")

    @property
    def endpoint(self) -> MqttEndpoint | None:
        return parse_mqtt_url(self.url) if self.url is not None else None


@dataclass(frozen=True)
class FaultsConfig:
    """Built-in test fault log (SQLite, WAL). ``db`` None: no fault log (the checks still run)."""

    db: str | None = "mav-ahrs-faults.sqlite"
    """Path of the fault-log database (relative: to the working directory)."""
    max_rows: int = 100_000
    """Rotation: the oldest events beyond this many rows are deleted."""
    flush_hz: float = 5.0
    """Batched writes per second (at most 1 / flush_hz s of events is lost on kill -9)."""

    def __post_init__(self) -> None:
        if self.max_rows < 1:
            raise ValueError(f"max_rows: must be >= 1 (got {self.max_rows})")
        if not (math.isfinite(self.flush_hz) and self.flush_hz > 0):
            raise ValueError(f"flush_hz: must be > 0 (got {self.flush_hz!r})")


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
        for name in ("window_s", "imu_rate_hz", "mag_rate_hz", "baro_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be > 0 (got {v!r})")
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
    """Autopilot link: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0,921600."""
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
    """MAVLink 2 signing key for factory mode: 32 bytes as 64 hex digits (docs/params.md)."""
    params_file: str | None = "mav-ahrs-params.json"
    """Pending parameter set written in factory mode, applied at the next power-on (None: no file)."""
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
        if self.input_queue < 1:
            raise ValueError(f"input_queue: must be >= 1 (got {self.input_queue})")
        if self.factory_key_hex is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", self.factory_key_hex):
            raise ValueError("factory_key_hex: expected 64 hex digits (a 32-byte key)")
        if self.calibration_required and self.calibration_file is None:
            raise ValueError("calibration_required: true, but no calibration_file is configured")
        if not (math.isfinite(self.record_max_mb) and self.record_max_mb > 0):
            raise ValueError(f"record_max_mb: must be > 0 (got {self.record_max_mb!r})")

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


# ---------------------------------------------------------------------------- loading
def load_config(path: str | None = None, overrides: Sequence[str] = ()) -> ServiceConfig:
    """Defaults <- TOML file (if given) <- overrides (``section.key=value``), validated."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as e:
            raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: {e}") from None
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
    return _build(data)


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
            # Unset and unset by default: a comment keeps the key visible; otherwise say so.
            lines.append(f"# {f.name} = (unset)" if default is None else f'{f.name} = "none"')
        else:
            lines.append(f"{f.name} = {_toml_value(v)}")
    return lines


def config_to_toml(cfg: ServiceConfig) -> str:
    """The effective config as TOML; ``load_config`` of it gives ``cfg`` back."""
    lines = ["# mav-ahrs configuration", *_toml_lines(cfg, skip=tuple(SECTIONS))]
    for section in SECTIONS:
        lines += ["", f"[{section}]", *_toml_lines(getattr(cfg, section))]
    return "\n".join(lines) + "\n"


__all__ = [
    "ConfigError",
    "ConnectionSpec",
    "FaultsConfig",
    "MqttConfig",
    "MqttEndpoint",
    "RatesConfig",
    "SelftestConfig",
    "ServiceConfig",
    "config_to_toml",
    "load_config",
    "parse_connection",
    "parse_mqtt_url",
]
