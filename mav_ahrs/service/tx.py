"""The send port: our MAVLink identity (the encoder) and every message we send, counted.

Outputs go to the configured output links (and to the input links with ``output_to_input``).
Replies to requests go the same way, never back to the sender's address (no reflection), and within
a token budget (no amplification). The system id is the configured one, else the sensor source's.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from mav_ahrs.io.mavlink.encode import OutputEncoder
from mav_ahrs.io.transports import Link
from mav_ahrs.service.stats import ServiceStats

Send = Callable[[bytes, str], None]
"""Send one encoded message to every output, counted under its name."""
Reply = Callable[..., bool]
"""``reply(data, name, cost=1)``: a reply within the rate budget; False if it was shed."""
EncoderRef = Callable[[], OutputEncoder | None]
"""Our encoder, or None while our system id is unknown (nothing can be addressed yet)."""

REPLY_BUCKET = 120.0  # reply messages (PARAM_VALUE, COMMAND_ACK) in a burst...
REPLY_RATE_HZ = 60.0  # ...and per second after: requests cannot be amplified without bound


class Transmitter:
    def __init__(self, system_id: int | None, component_id: int, output_to_input: bool, stats: ServiceStats):
        self.system_id = system_id
        self.component_id = component_id
        self.output_to_input = output_to_input
        self.stats = stats
        self.inputs: list[Link] = []
        self.outputs: list[Link] = []
        self._encoder: OutputEncoder | None = None
        self._reply_tokens = REPLY_BUCKET
        self._reply_wall = time.monotonic()

    @property
    def encoder(self) -> OutputEncoder | None:
        if self._encoder is None and self.system_id is not None:
            self._encoder = OutputEncoder(self.system_id, self.component_id)
        return self._encoder

    def get_encoder(self) -> OutputEncoder | None:
        return self.encoder

    def get_system_id(self) -> int | None:
        return self.system_id

    def adopt_system(self, sysid: int) -> bool:
        """We become a component of this system (a new encoder). True if it changed."""
        if sysid == self.system_id:
            return False
        self.system_id = sysid
        self._encoder = None
        return True

    def send(self, data: bytes, name: str) -> None:
        for link in self.outputs:
            link.send(data)
        if self.output_to_input:
            for link in self.inputs:
                link.send(data)
        self.stats.counters["tx_messages"] += 1
        self.stats.tx_by_type[name] = self.stats.tx_by_type.get(name, 0) + 1

    def send_to_inputs(self, data: bytes) -> None:
        """To the autopilot only (stream requests): not counted as an output."""
        for link in self.inputs:
            link.send(data)

    def reply(self, data: bytes, name: str, cost: int = 1) -> bool:
        now = time.monotonic()
        self._reply_tokens = min(REPLY_BUCKET, self._reply_tokens + (now - self._reply_wall) * REPLY_RATE_HZ)
        self._reply_wall = now
        if self._reply_tokens < cost:
            self.stats.counters["reply_rate_limited"] += 1
            return False
        self._reply_tokens -= cost
        self.send(data, name)
        return True

    def input_dropped(self) -> int:
        """Chunks the input links shed (the loop fell behind)."""
        return sum(link.counters["rx_dropped"] for link in self.inputs)
