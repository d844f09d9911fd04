"""``--tlog-out``: a new .tlog with the original stream plus our estimate, interleaved in time order.

For a .tlog input every original record is copied unchanged (its ground-station timestamp too) and
our ATTITUDE_QUATERNION (at the recording rate), ALTITUDE and ESTIMATOR_STATUS (5 Hz) are inserted
right after the IMU message they were computed from, stamped with that record's timestamp, from the
vehicle's system id and MAV_COMP_ID_IMU (200): existing tools (MAVExplorer, UAV Log Viewer,
mavlogdump) open it and can plot ours against the autopilot's. For .bin / .ulg inputs the file holds
our messages only, stamped with the log's GNSS time where known (else from the Unix epoch).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import IO, Any

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.io.mavlink.encode import NonFiniteOutput, OutputEncoder

_AUTOPILOT_INVALID, _GCS = 8, 6


class TlogWriter:
    """Hooks for :func:`mav_ahrs.replay.engine.replay_log`: ``on_message`` and ``on_output``."""

    def __init__(self, path: Path, unix_offset_s: float = 0.0) -> None:
        self.path = path
        self._fh: IO[bytes] = open(path, "wb")  # noqa: SIM115 (closed by close())
        self.enc = OutputEncoder(1)
        self.last_wall_us: int | None = None
        self.unix_offset_s = unix_offset_s
        self.copied = 0
        self.inserted = 0
        self._next_slow = 0.0

    def _write(self, wall_us: int, data: bytes) -> None:
        self._fh.write(struct.pack(">Q", max(wall_us, 0)) + data)

    def on_message(self, wall_us: int, msg: Any) -> None:
        if msg.get_type() == "HEARTBEAT" and msg.autopilot != _AUTOPILOT_INVALID and msg.type != _GCS:
            self.enc.system_id = msg.get_srcSystem()
        self._write(wall_us, bytes(msg.get_msgbuf()))
        self.last_wall_us = wall_us
        self.copied += 1

    def on_output(self, out: EstimatorOutput) -> None:
        t = out.time_s
        wall = self.last_wall_us if self.last_wall_us is not None else int((self.unix_offset_s + t) * 1e6)
        ms, us = int(t * 1000) & 0xFFFFFFFF, int(t * 1e6)
        try:
            msgs = [self.enc.attitude_quaternion(out, ms)]
            if t >= self._next_slow:
                self._next_slow = t + 0.2
                msgs += [self.enc.altitude(out, us), self.enc.estimator_status(out, us)]
        except NonFiniteOutput:
            return
        for m in msgs:
            self._write(wall, m)
        self.inserted += len(msgs)

    def close(self) -> None:
        self._fh.close()
