"""MAVLink 2 signature checks, one verifier for every link, its replay state persisted across restarts.

Per the MAVLink signing spec (mavlink.io/en/guide/message_signing.html): the timestamp is 48 bits in
10 us units since 2015-01-01 00:00 UTC; a signature is the first 6 bytes of
SHA-256(key + header + payload + CRC + link id + timestamp); a stream's timestamps must increase; a new
stream may start at most one minute behind our own timestamp, which starts from the wall clock and
never goes back (so it is persisted). Differences from pymavlink's built-in check, on purpose:

* the state is checked only after the signature verifies (a forged frame cannot move a stream ahead);
* streams are keyed by (system, component), not by link id: a frame captured on one link is a replay
  on another;
* a zero timestamp and one more than :data:`FUTURE_TOLERANCE` ahead of the wall clock are refused (a
  far-future frame would otherwise lock the real sender out);
* the last accepted timestamp of each stream and our own timestamp are written atomically to a small
  state file, so a frame captured in an earlier session is refused after a restart.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import time
from pathlib import Path
from typing import Any

from mav_ahrs.io.atomic_file import atomic_write_bytes

log = logging.getLogger("mav_ahrs.signing")

EPOCH_2015_S = 1420070400  # 2015-01-01T00:00:00Z, the signing epoch
UNITS_PER_S = 100_000  # 10 us units
NEW_STREAM_WINDOW = 60 * UNITS_PER_S  # the spec's one minute
FUTURE_TOLERANCE = 60 * UNITS_PER_S  # a sender's clock may run this far ahead of ours
MAX_STREAMS = 256  # bounded state: the oldest stream is forgotten beyond
SCHEMA_VERSION = 1
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)

# Verdicts (also the counter names).
ACCEPTED = "signed_ok"
UNSIGNED = "unsigned"
VERDICTS = (
    ACCEPTED,
    UNSIGNED,
    "sig_bad",
    "sig_zero_timestamp",
    "sig_future",
    "sig_old_new_stream",
    "sig_replay",
)


def wall_timestamp(now_s: float | None = None) -> int:
    """Now as a signing timestamp (10 us units since 2015-01-01)."""
    t = time.time() if now_s is None else now_s
    return max(int((t - EPOCH_2015_S) * UNITS_PER_S), 0)


def is_signed_frame(buf: bytes | bytearray) -> bool:
    return len(buf) > 10 + SIGNATURE_LEN and buf[0] == 0xFD and bool(buf[2] & IFLAG_SIGNED)


def frame_timestamp(buf: bytes | bytearray) -> int:
    return int.from_bytes(bytes(buf[-12:-6]), "little")


class SigningState:
    """Verifies signed frames; ``verdict(buf, system, component)`` -> one of :data:`VERDICTS`."""

    def __init__(self, key: bytes, state_file: str | Path | None = None, clock: Any = time.time) -> None:
        self.key = key
        self.state_file = Path(state_file) if state_file is not None else None
        self.clock = clock
        self.streams: dict[str, int] = {}
        self.timestamp = wall_timestamp(clock())
        self.counters: dict[str, int] = dict.fromkeys((*VERDICTS, "state_errors", "state_writes"), 0)
        self._dirty = False
        self._load()

    # ---------------------------------------------------------------- state file
    def _load(self) -> None:
        p = self.state_file
        if p is None or not p.exists():
            return
        try:
            data = json.loads(p.read_bytes())
            if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
                raise ValueError("not a signing state file")
            streams = {str(k): int(v) for k, v in dict(data["streams"]).items()}
            stored = int(data["timestamp"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            # Unreadable state: start from the wall clock (old frames are still refused by the window).
            self.counters["state_errors"] += 1
            log.error("signing state %s refused (%s): starting from the wall clock", p, e)
            return
        self.streams = streams
        self.timestamp = max(self.timestamp, stored)

    def save(self) -> None:
        """Write the state now (atomic); errors are counted and logged, never raised."""
        p = self.state_file
        if p is None or not self._dirty:
            return
        body = {"schema_version": SCHEMA_VERSION, "timestamp": self.timestamp, "streams": self.streams}
        try:
            atomic_write_bytes(p, (json.dumps(body, sort_keys=True) + "\n").encode())
        except OSError as e:
            self.counters["state_errors"] += 1
            log.error("signing state %s not written: %s", p, e)
            return
        self.counters["state_writes"] += 1
        self._dirty = False

    # ---------------------------------------------------------------- checks
    def verdict(self, buf: bytes | bytearray, system: int, component: int) -> str:
        v = self._check(bytes(buf), system, component)
        self.counters[v] += 1
        return v

    def _check(self, buf: bytes, system: int, component: int) -> str:
        if not is_signed_frame(buf):
            return UNSIGNED
        digest = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, buf[-6:]):
            return "sig_bad"
        ts = frame_timestamp(buf)
        if ts == 0:
            return "sig_zero_timestamp"
        now = max(self.timestamp, wall_timestamp(self.clock()))
        if ts > wall_timestamp(self.clock()) + FUTURE_TOLERANCE:
            return "sig_future"
        stream = f"{system}/{component}"
        last = self.streams.get(stream)
        if last is None:
            if ts + NEW_STREAM_WINDOW < now:
                return "sig_old_new_stream"
        elif ts <= last:
            return "sig_replay"
        self.streams.pop(stream, None)  # re-insert: the dict's order is the forgetting order
        self.streams[stream] = ts
        if len(self.streams) > MAX_STREAMS:
            del self.streams[next(iter(self.streams))]
        self.timestamp = max(self.timestamp, ts)
        self._dirty = True
        return ACCEPTED


def state_file_for(params_file: str | Path | None) -> Path | None:
    """The signing state lives next to the params file (``<params>.signing.json``)."""
    if params_file is None:
        return None
    p = Path(params_file)
    return p.with_name(p.name + ".signing.json")
