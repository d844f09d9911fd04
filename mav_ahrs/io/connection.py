"""MAVProxy-style connection strings (``udpin:HOST:PORT``, ``tcp:...``, a serial device), parsed
once into a :class:`ConnectionSpec` that the transports open."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

ConnectionKind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]
_NETWORK_KINDS: dict[str, ConnectionKind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
    "tcpin": "tcpin",
}
_WINDOWS_PORT = re.compile(r"COM\d+([,:]|$)", re.IGNORECASE)
DEFAULT_SERIAL_BAUD = 115200  # as pymavlink's mavutil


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
    "expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial device "
    "such as /dev/ttyACM0,921600 or /dev/ttyAMA0:921600"
)


def parse_connection(s: str) -> ConnectionSpec:
    """Parse ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` (a client), ``tcpin:HOST:PORT``
    (a server: the autopilot or a router connects to us) (``udp:`` = ``udpin:``),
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
