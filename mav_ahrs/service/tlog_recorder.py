"""Factory recording: every frame received on the input link, as a .tlog.

Format as MAVProxy writes it: per record an 8-byte big-endian timestamp (microseconds since the Unix
epoch, our wall clock at receipt) and the raw MAVLink frame, signature included. Readable with
pymavlink's ``mavutil.mavlink_connection(path)`` and with ``mav_ahrs.replay``.

A factory function only (docs/calibration.md): the mode is decided at the end of power-on, so frames
received during power-on are held (bounded, ``PREBUFFER_BYTES``) and written first if factory mode is
entered, dropped if it is not. Writes are buffered and flushed every ``FLUSH_INTERVAL_S`` or
``FLUSH_BYTES``; the file is capped at ``max_bytes``. An I/O error (or the cap) stops the recording
for good with a reason; it never raises into the service.
"""

from __future__ import annotations

import collections
import logging
import struct
import time
from collections.abc import Callable
from typing import BinaryIO

log = logging.getLogger("mav_ahrs.recorder")

PREBUFFER_BYTES = 8 << 20  # power-on lasts seconds: about 40 s of a 200 Hz RAW_IMU stream
FLUSH_INTERVAL_S = 0.5
FLUSH_BYTES = 64 << 10
_STAMP = struct.Struct(">Q")


class TlogRecorder:
    """``state``: pending (power-on) -> recording -> stopped | refused | failed."""

    def __init__(self, path: str, max_bytes: int, clock: Callable[[], float] = time.time) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self.clock = clock
        self.state = "pending"
        self.reason = ""
        self.records = 0
        self.bytes_written = 0
        self._pre: collections.deque[bytes] = collections.deque()
        self._pre_bytes = 0
        self._pre_dropped = 0
        self._buf = bytearray()
        self._fh: BinaryIO | None = None
        self._last_flush = 0.0

    @property
    def active(self) -> bool:
        return self.state in ("pending", "recording")

    def frame(self, frame: bytes) -> None:
        """One received frame (only call while ``active``)."""
        record = _STAMP.pack(int(self.clock() * 1e6)) + frame
        if self.state == "pending":
            self._pre.append(record)
            self._pre_bytes += len(record)
            while self._pre_bytes > PREBUFFER_BYTES:  # the oldest go: the bound is the memory
                self._pre_bytes -= len(self._pre.popleft())
                self._pre_dropped += 1
            return
        self._buf += record
        self.records += 1
        if len(self._buf) >= FLUSH_BYTES:
            self.flush()

    def start(self) -> bool:
        """Factory mode entered: open the file and write what power-on held. False if that failed."""
        if self.state != "pending":
            return False
        try:
            self._fh = open(self.path, "wb")  # noqa: SIM115 - kept open while recording
        except OSError as e:
            self._fail(f"cannot open: {e.strerror or e}")
            return False
        self.state = "recording"
        self._last_flush = self.clock()
        if self._pre_dropped:
            log.warning(
                "recording %s: %d power-on frames did not fit the buffer", self.path, self._pre_dropped
            )
        for record in self._pre:
            self._buf += record
        self.records += len(self._pre)
        self._pre.clear()
        self._pre_bytes = 0
        self.flush()
        return self.state == "recording"

    def refuse(self, reason: str) -> None:
        """Not factory mode: nothing is written."""
        self._pre.clear()
        self._pre_bytes = 0
        if self.state == "pending":
            self.state, self.reason = "refused", reason

    def tick(self) -> None:
        """Flush if the interval has passed (the service calls this a few times a second)."""
        if self.state == "recording" and self._buf and self.clock() - self._last_flush >= FLUSH_INTERVAL_S:
            self.flush()

    def flush(self) -> None:
        if self._fh is None or self.state != "recording":
            return
        self._last_flush = self.clock()
        if self.bytes_written + len(self._buf) > self.max_bytes:
            self._buf.clear()
            self._fail(f"size limit {self.max_bytes} bytes reached")
            return
        try:
            self._fh.write(self._buf)
            self._fh.flush()  # to the OS: a crash of ours loses nothing already flushed
        except (OSError, ValueError) as e:  # ValueError: the file was closed under us
            self._buf.clear()
            self._fail(f"write failed: {getattr(e, 'strerror', None) or e}")
            return
        self.bytes_written += len(self._buf)
        self._buf.clear()

    def stop(self, reason: str) -> None:
        """End the recording (factory mode left, shutdown): flush and close."""
        if self.state == "recording":
            self.flush()
        if self.state == "recording":
            self.state, self.reason = "stopped", reason
        elif self.state == "pending":
            self.refuse(reason)
        self._close()

    def _fail(self, reason: str) -> None:
        self.state, self.reason = "failed", reason
        log.error("recording %s stopped: %s", self.path, reason)
        self._close()

    def _close(self) -> None:
        fh, self._fh = self._fh, None
        if fh is not None:
            try:
                fh.close()
            except OSError as e:  # the close flushes too (e.g. a full disk)
                if self.state != "failed":
                    self.state, self.reason = "failed", f"close failed: {e.strerror or e}"
