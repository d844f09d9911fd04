"""The config as frozen, validated dataclasses: the sections and :class:`ServiceConfig`, and where
the service keeps its state by default."""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field

from mav_ahrs.config.bounds import check_bounds
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.io.connection import ConnectionSpec, parse_connection
from mav_ahrs.io.mavlink.decode import IngestConfig
from mav_ahrs.io.mqtt_url import MqttUrl, parse_mqtt_url
from mav_ahrs.io.stream_requests import StreamsConfig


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
    """Power-on self-test (mav_ahrs/health/selftest.py): inputs present at their rates, values in range,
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


EVENT_LOOPS = ("auto", "uvloop", "asyncio")
"""``event_loop``'s choices (mav_ahrs/service/event_loop.py)."""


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
    """Bounded input queue of a stream link (TCP, serial: chunks); the oldest is shed when the estimator
    falls behind. UDP datagrams are handled as they are read (the socket's buffer is the queue)."""
    event_loop: str = "auto"
    """The asyncio event loop: "auto" (uvloop if installed, from the ``live`` extra), "uvloop" (refuse
    to start without it) or "asyncio" (the standard loop)."""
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
        if self.event_loop not in EVENT_LOOPS:
            choices = ", ".join(map(repr, EVENT_LOOPS))
            raise ValueError(f"event_loop: {self.event_loop!r} is not one of {choices}")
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


__all__ = [
    "SECTIONS",
    "FaultsConfig",
    "MqttConfig",
    "RatesConfig",
    "SelftestConfig",
    "ServiceConfig",
    "default_faults_db",
    "default_params_file",
    "state_dir",
]
