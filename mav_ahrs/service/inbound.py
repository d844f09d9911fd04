"""The input path: bytes from a link -> frames (one parser per link) -> the signature verdict ->
ingest (wire units -> SI, once) -> the sample pipeline; commands and parameter messages to their
parts; the sensor source's heartbeat to the modes; its sequence gaps counted.

One deterministic sequence per received chunk, and nothing raises on bad bytes: a message that makes
a handler fail is counted and logged (events.unexpected), and the next one is handled.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.io.mavlink import signing
from mav_ahrs.io.mavlink.decode import Ingest, site_sample
from mav_ahrs.io.mavlink.framing import LinkParsers
from mav_ahrs.io.stream_requests import StreamRequester, reboot_count
from mav_ahrs.io.transports import Link
from mav_ahrs.pipeline import SamplePipeline
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.params import PARAM_MESSAGES
from mav_ahrs.service.stats import ServiceStats
from mav_ahrs.service.tx import Transmitter

SITE_MESSAGES = frozenset(("GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYSTEM_TIME"))
Handler = Callable[[Any], None]


@dataclass(frozen=True)
class Handlers:
    """Where the messages that are not samples go."""

    command: Handler
    param: Handler
    source_heartbeat: Callable[[Any, bool], None]
    frame: Callable[[bytes], None] | None = None  # every received input frame (the recording)


def msg_time_s(msg: Any) -> float:
    """A message's own time stamp in seconds (for the record only; NaN if it has none)."""
    boot_ms = getattr(msg, "time_boot_ms", None)
    if boot_ms is not None:
        return float(boot_ms) * 1e-3
    usec = getattr(msg, "time_usec", None)
    return float(usec) * 1e-6 if usec is not None else math.nan


class Inbound:
    def __init__(
        self,
        *,
        ingest: Ingest,
        pipeline: SamplePipeline,
        streams: StreamRequester,
        tx: Transmitter,
        signing_state: signing.SigningState | None,
        follow_source: bool,
        handlers: Handlers,
        events: FaultEvents,
        stats: ServiceStats,
    ) -> None:
        self.ingest = ingest
        self.pipeline = pipeline
        self.streams = streams
        self.tx = tx
        self.signing = signing_state
        self.follow = follow_source  # no configured system id: we join the source's system
        self.handlers = handlers
        self._events = events
        self.stats = stats
        self._parsers = LinkParsers()
        self._last_seq: dict[tuple[int, int], int] = {}

    async def receive(self, link: Link) -> None:
        if link.datagrams:  # each datagram handled in the read callback: no task wake-up per packet

            def sink(chunk: bytes) -> None:
                try:
                    self.feed_bytes(chunk, link)
                except Exception as e:  # noqa: BLE001 - as the task supervisor would: counted, logged
                    self._events.unexpected(f"receive {link.name}", e)

            link.sink = sink
        async for chunk in link:
            self.feed_bytes(chunk, link)

    def feed_bytes(self, chunk: bytes, link: Link | None = None) -> None:
        """Parse one received chunk and run everything it makes due. Never raises on bad bytes."""
        try:
            messages = self._parsers.parse(link, chunk, whole_frames=link is not None and link.datagrams)
        except Exception:  # noqa: BLE001 - pymavlink raises on some corrupt frames even when robust
            self.stats.counters["rx_bad_data"] += 1
            return
        frame = self.handlers.frame
        for msg in messages:
            if frame is not None and (link is None or link in self.tx.inputs):
                if msg.get_type() != "BAD_DATA":
                    frame(bytes(msg.get_msgbuf()))
            try:
                self.on_message(msg)
            except Exception as e:  # noqa: BLE001 - the supervisor counts and logs it
                # One bad message must never take the service down: count it, log it, carry on.
                self._events.unexpected(f"handling {msg.get_type()}", e)

    def _verdict(self, msg: Any) -> str:
        c = self.stats.counters
        c["rx_messages"] += 1
        mtype = msg.get_type()
        self.stats.rx_by_type[mtype] = self.stats.rx_by_type.get(mtype, 0) + 1
        if msg.get_msgbuf()[:1] == b"\xfe":
            c["rx_mavlink1"] += 1
        verdict = signing.UNSIGNED
        if self.signing is not None:
            verdict = self.signing.verdict(msg.get_msgbuf(), msg.get_srcSystem(), msg.get_srcComponent())
            c[verdict] += 1
        msg._ahrs_verdict = verdict  # read by the write and command checks
        return verdict

    def on_message(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.stats.counters["rx_bad_data"] += 1
            return
        signed = self._verdict(msg) == signing.ACCEPTED
        now = time.monotonic()
        if mtype == "HEARTBEAT":
            self.ingest.feed(msg, now, signed)
            self._follow_source()
            if msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and self.ingest.is_source(msg):
                self._count_source_seq(msg)
                self.streams.observe(msg, now)
                self.handlers.source_heartbeat(msg, signed)
            return
        if self.ingest.is_source(msg):
            self._count_source_seq(msg)
            self.streams.observe(msg, now)
        if mtype == "COMMAND_LONG":
            self.handlers.command(msg)
            return
        if mtype in PARAM_MESSAGES:
            self.handlers.param(msg)
            return
        for sample in self.ingest.feed(msg, now, signed):
            self.pipeline.push(sample)
        # The site: only our own system's GPS.
        if mtype in SITE_MESSAGES and msg.get_srcSystem() == self.tx.system_id:
            site = site_sample(msg, msg_time_s(msg))
            if site is not None:
                self.pipeline.push(site)
        self._follow_source()

    def _count_source_seq(self, msg: Any) -> None:
        """Sequence gaps of the sensor source only count messages lost upstream (radio, kernel buffer,
        our shedding): another sender's interleaved numbers cannot drive drop_rate_comm."""
        c = self.stats.counters
        c["src_messages"] += 1
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(key)
        if last is not None:
            gap = (seq - last - 1) % 256
            if gap < 128:  # a larger "gap" is a duplicate or reordering, not loss
                c["rx_seq_lost"] += gap
        self._last_seq[key] = seq

    def _follow_source(self) -> None:
        """Without a configured system id we are a component of the source's system."""
        if not self.follow:
            return
        sysid = self.ingest.locked_system
        if sysid is not None and self.tx.adopt_system(sysid):
            self._last_seq.clear()

    async def stream_requests_task(self) -> None:
        """Ask the autopilot for our input streams, over the input links (mav_ahrs/io/stream_requests.py)."""
        while True:
            await asyncio.sleep(0.1)
            enc = self.tx.encoder
            if enc is not None:
                self.streams.own = (enc.system_id, enc.component_id)
            for msg in self.streams.poll(time.monotonic(), reboot_count(self.ingest.counters)):
                if enc is None:
                    continue
                self.tx.send_to_inputs(enc.pack(msg))
                self.stats.counters["stream_requests"] += 1
