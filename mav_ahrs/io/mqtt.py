"""MQTT edge: JSON attitude, altitude and health on ``<prefix>/<topic>``, with aiomqtt.

The estimator side only ever calls :meth:`MqttPublisher.publish_nowait`, which encodes the payload
and appends it to a bounded deque: it never awaits, never blocks and never raises. One background
task owns the broker connection: it connects (with exponential back-off between attempts),
publishes a retained ``<prefix>/status`` ``{"state": "online", ...}``, drains the deque, and on a
clean exit drains what is left (within a budget) and publishes a retained ``{"state": "offline"}``
before disconnecting. The broker publishes the same retained "offline" for us as the last will if
the connection dies without a DISCONNECT (crash, SIGKILL, network loss past the keepalive).

Topics and payload schemas are documented in ``docs/mqtt.md``. JSON never contains NaN or
Infinity: non-finite numbers become ``null`` (and ``allow_nan=False`` guards the encoder).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import os
import secrets
import ssl
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any

import aiomqtt

from mav_ahrs.core.health import HealthFlags, flag_names
from mav_ahrs.io.mqtt_url import MqttUrl, parse_mqtt_url

if TYPE_CHECKING:
    from mav_ahrs.core.estimator import EstimatorOutput

__all__ = [
    "MqttPublisher",
    "MqttUrl",
    "altitude_payload",
    "attitude_payload",
    "encode_json",
    "flag_names",
    "health_payload",
    "json_safe",
    "parse_mqtt_url",
]

log = logging.getLogger(__name__)

STATUS_TOPIC = "status"
"""Relative topic of the retained online/offline status (owned by the publisher)."""
OFFLINE_WILL: dict[str, Any] = {"state": "offline", "reason": "connection_lost"}
"""Last will: published (retained) by the broker when our connection dies without a DISCONNECT."""

_KEEPALIVE_S = 10
"""MQTT keepalive. The broker declares us gone (and sends the will) after 1.5 x this of silence."""
_OPERATION_TIMEOUT_S = 5.0
"""Upper bound on one publish / the CONNACK / the DISCONNECT before the session is given up."""
_DRAIN_BUDGET_S = 1.0
"""On a clean exit, time allowed to flush the queue before the offline status is published."""
_STATUS_TIMEOUT_S = 2.0
"""Time allowed for the broker to acknowledge (QoS 1) the final offline status."""
_SHUTDOWN_TIMEOUT_S = _DRAIN_BUDGET_S + _STATUS_TIMEOUT_S + _OPERATION_TIMEOUT_S
"""Connected at exit: __aexit__ cancels the background task if the goodbye has not finished by then."""
_CONNECTING_GRACE_S = 1.0
"""Not connected at exit: time left for a connection attempt in progress to finish (and say goodbye)
before the task is cancelled, so that an unreachable broker cannot hold up the service's shutdown."""
_STATUS_QOS = 1
_TELEMETRY_QOS = 0

_COUNTER_NAMES = (
    "published",  # telemetry messages handed to the broker connection (status messages not counted)
    "dropped_queue_full",  # oldest messages evicted because the queue was full
    "dropped_invalid",  # publish_nowait calls rejected: bad topic or payload not JSON-encodable
    "connect_attempts",
    "connects",  # CONNACK accepted
    "disconnects",  # established connections lost (the clean shutdown is not counted)
    "errors",  # failed attempts and failed sessions (refused, unreachable, timed out, lost)
)


# --------------------------------------------------------------------------------------------------
# JSON


def json_safe(value: Any) -> Any:
    """A copy of ``value`` made of JSON types only, with every non-finite float replaced by None.

    Mappings become dicts with ``str`` keys, tuples / lists / numpy arrays become lists, numpy
    scalars become Python numbers, IntFlag/enums keep their plain value. Anything else raises
    ``TypeError`` (the caller decides what to do with an unencodable payload).
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays
    if callable(tolist):
        return json_safe(tolist())
    raise TypeError(f"not JSON-encodable: {type(value).__name__}")


def encode_json(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON of ``payload`` with NaN/inf as null; raises TypeError/ValueError if unencodable."""
    return json.dumps(json_safe(payload), allow_nan=False, separators=(",", ":")).encode()


def _num(x: float, ndigits: int) -> float | None:
    """A finite float rounded for the wire, or None (null) for NaN/inf."""
    x = float(x)
    return round(x, ndigits) + 0.0 if math.isfinite(x) else None  # + 0.0: no "-0.0" on the wire


def _deg(x_rad: float, ndigits: int = 4) -> float | None:
    return _num(math.degrees(x_rad), ndigits) if math.isfinite(x_rad) else None


# --------------------------------------------------------------------------------------------------
# Payloads (pure functions of one EstimatorOutput; schema in docs/mqtt.md)


def attitude_payload(out: EstimatorOutput) -> dict[str, Any]:
    """``attitude``: quaternion body FRD -> NED (w, x, y, z), ZYX Euler in degrees, 1-sigma in degrees."""
    roll, pitch, yaw = out.euler_rad
    return {
        "t_s": _num(out.time_s, 6),
        "q": [_num(c, 8) for c in out.quaternion_wxyz],
        "roll_deg": _deg(roll),
        "pitch_deg": _deg(pitch),
        "yaw_deg": _deg(yaw),
        "sigma_deg": {
            "roll": _deg(out.sigma_roll_rad),
            "pitch": _deg(out.sigma_pitch_rad),
            "yaw": _deg(out.sigma_yaw_rad),
        },
        "valid": out.attitude_valid,
        "heading_valid": out.heading_valid,
    }


def altitude_payload(out: EstimatorOutput) -> dict[str, Any]:
    """``altitude``: AMSL (GNSS-datumed where ``amsl_from_gnss``), ISA pressure altitude and
    relative-to-power-on height (m), climb rate (m/s, positive up), 1-sigma (m)."""
    return {
        "t_s": _num(out.time_s, 6),
        "amsl_m": _num(out.altitude_amsl_m, 3),
        "amsl_from_gnss": bool(out.flags & HealthFlags.AMSL_FROM_GNSS),
        "pressure_altitude_m": _num(out.pressure_altitude_m, 3),
        "relative_m": _num(out.altitude_relative_m, 3),
        "climb_m_s": _num(out.climb_rate_m_s, 3),
        "sigma_m": _num(out.sigma_altitude_m, 3),
        "valid": out.altitude_valid,
    }


def health_payload(
    out: EstimatorOutput,
    counters: Mapping[str, int],
    mode: str,
    faults: Sequence[Mapping[str, Any]] = (),
    *,
    calibration: Mapping[str, Any] | None = None,
    selftest: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``health``: service mode, flag names, counters as given, each aid source's gate result, the
    built-in test's active faults (``mav_ahrs.health.bit.BitMonitor.active_summary``), and when given the
    calibration in use (``ok``, ``reason``, ...) and the power-on self-test's result."""
    aid: dict[str, Any] = {}
    for name, status in out.aid_status.items():
        aid[str(name)] = {
            "test_ratio": _num(status.test_ratio, 4),
            "fused": bool(status.fused),
            "rejected": bool(status.rejected),
            "reason": status.reject_reason or None,
        }
    return {
        "t_s": _num(out.time_s, 6),
        "mode": str(mode),
        "flags": flag_names(out.flags),
        "counters": {str(k): int(v) for k, v in counters.items()},
        "aid": aid,
        "faults": [json_safe(dict(f)) for f in faults],
        **({} if calibration is None else {"calibration": json_safe(dict(calibration))}),
        **({} if selftest is None else {"selftest": json_safe(dict(selftest))}),
    }


# --------------------------------------------------------------------------------------------------
# Publisher


@dataclass(frozen=True, slots=True)
class _Message:
    topic: str  # absolute
    payload: bytes
    retain: bool


class MqttPublisher:
    """Publishes JSON to an MQTT broker without ever stalling the caller.

    Use as an async context manager (enter it inside the service's TaskGroup)::

        async with MqttPublisher("mqtt://127.0.0.1:1883/uav1/ahrs") as mqtt:
            mqtt.publish_nowait("attitude", attitude_payload(out))

    ``__aenter__`` returns at once: it does not wait for the broker. Messages published before the
    first connection, or while the broker is away, wait in the queue (the newest ``queue_size``).

    Args:
        url: ``mqtt://HOST[:PORT]/prefix`` or ``mqtts://HOST[:PORT]/prefix``; user:pass@ accepted.
        username, password: credentials (override those in the URL).
        ca_file: PEM CA bundle to verify the broker's certificate (mqtts; default: system CAs).
        insecure: mqtts only: do not check that the certificate names the host (the chain is still
            verified, as mosquitto_pub --insecure).
        client_id: MQTT client id (default ``mav-ahrs-<pid>-<random>``, fixed across reconnects).
        queue_size: messages kept while the broker is slow or away; when full the oldest is dropped.
        reconnect_min_s, reconnect_max_s: back-off between connection attempts, doubling from min to
            max after each failure, back to min after a successful connection.
        keepalive_s: MQTT keepalive; the broker sends our will after 1.5 x keepalive of silence.
    """

    def __init__(
        self,
        url: str,
        *,
        username: str | None = None,
        password: str | None = None,
        ca_file: str | None = None,
        insecure: bool = False,
        client_id: str | None = None,
        queue_size: int = 1000,
        reconnect_min_s: float = 0.5,
        reconnect_max_s: float = 10.0,
        keepalive_s: int = _KEEPALIVE_S,
    ) -> None:
        parsed = parse_mqtt_url(url)
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if not (math.isfinite(reconnect_min_s) and reconnect_min_s > 0.0):
            raise ValueError(f"reconnect_min_s must be > 0, got {reconnect_min_s}")
        if not (math.isfinite(reconnect_max_s) and reconnect_max_s >= reconnect_min_s):
            raise ValueError(f"reconnect_max_s must be >= reconnect_min_s, got {reconnect_max_s}")
        if keepalive_s < 1:
            raise ValueError(f"keepalive_s must be >= 1, got {keepalive_s}")
        if (ca_file is not None or insecure) and not parsed.tls:
            raise ValueError("ca_file / insecure need an mqtts:// URL")
        self.host = parsed.host
        self.port = parsed.port
        self.prefix = parsed.prefix
        self.tls = parsed.tls
        self._username = username if username is not None else parsed.username
        self._password = password if password is not None else parsed.password
        self.client_id = client_id or f"mav-ahrs-{os.getpid()}-{secrets.token_hex(3)}"
        self.queue_size = queue_size
        self.reconnect_min_s = float(reconnect_min_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.keepalive_s = int(keepalive_s)
        self._tls_context: ssl.SSLContext | None = None
        if parsed.tls:
            # Built here (it reads ca_file from disk), so a bad file is a start-up error now: one line.
            try:
                self._tls_context = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=ca_file)
            except (OSError, ssl.SSLError) as exc:
                from mav_ahrs.io.startup import StartupError

                why = getattr(exc, "strerror", None) or getattr(exc, "reason", None) or exc
                raise StartupError(
                    f"mqtt.ca_file {ca_file}: cannot load CA certificates ({why}); "
                    "give a readable PEM CA bundle, or leave mqtt.ca_file out for the system's CAs"
                ) from exc
            self._tls_context.check_hostname = not insecure

        self.counters: dict[str, int] = dict.fromkeys(_COUNTER_NAMES, 0)
        self._queue: collections.deque[_Message] = collections.deque(maxlen=queue_size)
        self._wakeup = asyncio.Event()
        self._stopping = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._connected = False
        self._warn_next_failure = True  # the first failure after a success (or at start) is a warning

    # ---- caller side --------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """True while a broker connection is up and the online status has been published."""
        return self._connected

    @property
    def queued(self) -> int:
        """Messages waiting to be sent."""
        return len(self._queue)

    def topic(self, relative: str) -> str:
        """The absolute topic for ``relative`` (``prefix/relative``)."""
        return f"{self.prefix}/{relative}" if self.prefix else relative

    def publish_nowait(self, topic: str, payload: Mapping[str, Any], retain: bool = False) -> None:
        """Queue ``payload`` (JSON-encoded now) for ``prefix/topic``. Never blocks, never raises.

        When the queue is full the oldest message is dropped (``counters["dropped_queue_full"]``).
        A bad topic (empty, wildcard, leading '/') or an unencodable payload is dropped and counted
        in ``counters["dropped_invalid"]``. Call from the event loop's thread.
        """
        try:
            if not topic or topic.startswith("/") or any(c in topic for c in "+#\0"):
                raise ValueError(f"invalid relative topic {topic!r}")
            message = _Message(self.topic(topic), encode_json(payload), bool(retain))
        except Exception:  # the contract is "never raises"; the drop is counted
            self.counters["dropped_invalid"] += 1
            log.debug("mqtt: dropped an invalid message for topic %r", topic, exc_info=True)
            return
        if len(self._queue) == self.queue_size:
            self.counters["dropped_queue_full"] += 1  # deque(maxlen) evicts the oldest on append
        self._queue.append(message)
        self._wakeup.set()

    # ---- lifecycle ----------------------------------------------------------------------------

    async def __aenter__(self) -> MqttPublisher:
        if self._task is not None:
            raise RuntimeError("MqttPublisher is not reentrant")
        self._stopping.clear()
        self._task = asyncio.create_task(self._run(), name=f"mqtt-publisher {self.host}:{self.port}")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        task, self._task = self._task, None
        if task is None:
            return
        self._stopping.set()
        self._wakeup.set()
        budget_s = _SHUTDOWN_TIMEOUT_S if self._connected else _CONNECTING_GRACE_S
        try:
            await asyncio.wait({task}, timeout=budget_s)
        finally:
            if not task.done():
                log.warning("mqtt: shutdown took longer than %.1f s; cancelling", budget_s)
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        if not task.cancelled() and task.exception() is not None:
            log.error("mqtt: publisher task failed", exc_info=task.exception())
        log.info("mqtt: stopped; counters %s, %d message(s) left unsent", self.counters, len(self._queue))

    # ---- background task ----------------------------------------------------------------------

    def _make_client(self) -> aiomqtt.Client:
        return aiomqtt.Client(
            self.host,
            self.port,
            username=self._username,
            password=self._password,
            identifier=self.client_id,
            protocol=aiomqtt.ProtocolVersion.V311,
            clean_session=True,
            keepalive=self.keepalive_s,
            timeout=_OPERATION_TIMEOUT_S,
            will=aiomqtt.Will(
                self.topic(STATUS_TOPIC), encode_json(OFFLINE_WILL), qos=_STATUS_QOS, retain=True
            ),
            tls_context=self._tls_context,
            max_queued_outgoing_messages=self.queue_size,
        )

    def _online_status(self) -> dict[str, Any]:
        return {
            "state": "online",
            "client_id": self.client_id,
            "t_unix_s": round(time.time(), 3),
            "connects": self.counters["connects"],
        }

    async def _run(self) -> None:
        """Connect, publish, reconnect with back-off, until ``_stopping``. Never raises."""
        delay = self.reconnect_min_s
        while not self._stopping.is_set():
            self.counters["connect_attempts"] += 1
            established = False
            try:
                async with self._make_client() as client:
                    established = True
                    self.counters["connects"] += 1
                    delay = self.reconnect_min_s
                    await client.publish(
                        self.topic(STATUS_TOPIC),
                        encode_json(self._online_status()),
                        qos=_STATUS_QOS,
                        retain=True,
                    )
                    self._connected = True
                    log.info("mqtt: connected to %s:%d as %s", self.host, self.port, self.client_id)
                    self._warn_next_failure = True
                    await self._session(client)
                    await self._goodbye(client)
                return
            except Exception as exc:  # noqa: BLE001 - a broker problem must never end the service
                self.counters["errors"] += 1
                if established:
                    self.counters["disconnects"] += 1
                level = logging.WARNING if self._warn_next_failure else logging.DEBUG
                self._warn_next_failure = False
                what = "connection lost" if established else "connection failed"
                log.log(level, "mqtt: %s (%s: %s); retrying in %.2f s", what, type(exc).__name__, exc, delay)
            finally:
                self._connected = False
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stopping.wait(), timeout=delay)
            delay = min(2.0 * delay, self.reconnect_max_s)

    async def _session(self, client: aiomqtt.Client) -> None:
        """Send queued messages until stopping (return) or until the link fails (raise MqttError).

        A watcher task ends (raising MqttError) the moment aiomqtt sees the disconnection, even
        while the queue is empty, so a reconnection never waits for the next message.
        """
        try:
            async with asyncio.TaskGroup() as tg:
                watcher = tg.create_task(self._watch_link(client), name="mqtt-link-watch")
                await self._pump(client, until_stopping=True)
                watcher.cancel()
        except* aiomqtt.MqttError as group:
            raise group.exceptions[0] from None

    @staticmethod
    async def _watch_link(client: aiomqtt.Client) -> None:
        # We subscribe to nothing: the iterator only ever ends by raising MqttError on disconnection.
        async for _ in client.messages:
            pass
        raise aiomqtt.MqttError("message iterator ended")

    async def _pump(self, client: aiomqtt.Client, *, until_stopping: bool) -> None:
        """Publish queued messages oldest first.

        until_stopping: run until ``_stopping`` is set, waiting for new messages; otherwise return
        as soon as the queue is empty.
        """
        while True:
            while self._queue and not (until_stopping and self._stopping.is_set()):
                message = self._queue.popleft()
                try:
                    await client.publish(
                        message.topic,
                        message.payload,
                        qos=_TELEMETRY_QOS,
                        retain=message.retain,
                    )
                except BaseException:
                    # Not sent: put it back as the oldest, unless newer messages have filled the queue.
                    if len(self._queue) < self.queue_size:
                        self._queue.appendleft(message)
                    else:
                        self.counters["dropped_queue_full"] += 1
                    raise
                self.counters["published"] += 1
            if not until_stopping or self._stopping.is_set():
                return
            self._wakeup.clear()
            await self._wakeup.wait()

    async def _goodbye(self, client: aiomqtt.Client) -> None:
        """Clean exit: flush within a budget, then the retained offline status (QoS 1, acknowledged)."""
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(_DRAIN_BUDGET_S):
                await self._pump(client, until_stopping=False)
        await client.publish(
            self.topic(STATUS_TOPIC),
            encode_json({"state": "offline", "reason": "shutdown", "t_unix_s": round(time.time(), 3)}),
            qos=_STATUS_QOS,
            retain=True,
            timeout=_STATUS_TIMEOUT_S,
        )
        self._connected = False
