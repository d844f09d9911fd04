"""The one MQTT broker URL parser, shared by the config check and the publisher.

Kept apart from ``io/mqtt.py`` so that validating a config does not import aiomqtt.
"""

from __future__ import annotations

import urllib.parse
from dataclasses import dataclass

DEFAULT_MQTT_PREFIX = "mav-ahrs"
"""Topic prefix of a URL without a path (``mqtt://host``): never publish at the broker's root."""

__all__ = ["DEFAULT_MQTT_PREFIX", "MqttUrl", "parse_mqtt_url"]


@dataclass(frozen=True, slots=True)
class MqttUrl:
    """A parsed ``mqtt://`` / ``mqtts://`` URL."""

    host: str
    port: int
    prefix: str  # without leading/trailing '/', never empty
    tls: bool
    username: str | None = None
    password: str | None = None


def parse_mqtt_url(url: str) -> MqttUrl:
    """``mqtt://[user[:pass]@]HOST[:PORT][/prefix]`` (port 1883) or ``mqtts://...`` (TLS, port 8883).

    No path, or just ``/``, gives the prefix ``mav-ahrs``. Credentials are percent-decoded.
    Raises ValueError naming the problem (bad scheme, no host, bad port, wildcard in the prefix).
    """
    text = url.strip()
    parts = urllib.parse.urlsplit(text)
    scheme = parts.scheme.lower()
    if scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"MQTT URL {url!r}: scheme must be mqtt:// or mqtts://, not {parts.scheme!r}://")
    if not parts.hostname:
        raise ValueError(f"MQTT URL {url!r}: no host")
    try:
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"MQTT URL {url!r}: bad port ({exc})") from None
    tls = scheme == "mqtts"
    if port is None:
        port = 8883 if tls else 1883
    if port == 0:
        raise ValueError(f"MQTT URL {url!r}: port 0")
    if "?" in text or "#" in text:
        raise ValueError(f"MQTT URL {url!r}: no '?' or '#' allowed (percent-encode them in credentials)")
    prefix = urllib.parse.unquote(parts.path).strip("/")
    if any(c in prefix for c in "+#\0") or "//" in prefix:
        raise ValueError(
            f"MQTT URL {url!r}: the topic prefix {prefix!r} must not contain '+', '#' or empty levels"
        )
    username = urllib.parse.unquote(parts.username) if parts.username is not None else None
    password = urllib.parse.unquote(parts.password) if parts.password is not None else None
    return MqttUrl(
        host=parts.hostname,
        port=port,
        prefix=prefix or DEFAULT_MQTT_PREFIX,
        tls=tls,
        username=username,
        password=password,
    )
