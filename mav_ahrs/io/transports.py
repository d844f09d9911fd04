"""MAVLink byte transports: UDP in/out, TCP client and server, serial. Async context managers, async
iterators.

Every link keeps a *bounded* receive buffer: when the consumer falls behind, the oldest chunk is
shed and counted (``counters["rx_dropped"]``), so memory never grows. A datagram link given a
``sink`` hands each datagram to it as it is read instead: no queue, no task wake-up per datagram (at a
1 kHz IMU that wake-up cost a bare receiver 3-5 % of a core), and the socket's kernel buffer is the
queue. ``send`` never blocks: a full socket buffer or a missing peer is counted, not raised.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import errno
import logging
import socket
from collections.abc import AsyncIterator, Callable
from typing import Any

from mav_ahrs.io.connection import ConnectionSpec, parse_connection
from mav_ahrs.io.startup import StartupError

log = logging.getLogger("mav_ahrs.link")

UDP_RCVBUF_BYTES = 4 << 20
"""Kernel receive buffer asked for on UDP sockets. The default (~208 KiB) holds only ~250 datagrams
(each costs ~800 bytes of kernel memory): 0.25 s of a 1 kHz autopilot stream, so a short stall of a
loaded machine lost samples (IMU time jumps). Linux caps it at net.core.rmem_max."""


class _Inbox:
    """Bounded FIFO of received chunks with an awaitable 'not empty'."""

    def __init__(self, maxlen: int, counters: dict[str, int]) -> None:
        self._q: collections.deque[bytes] = collections.deque(maxlen=maxlen)
        self._ready = asyncio.Event()
        self._closed = False
        self._counters = counters

    def put(self, data: bytes) -> None:
        if len(self._q) == self._q.maxlen:
            self._counters["rx_dropped"] += 1
        self._q.append(data)
        self._counters["rx_chunks"] += 1
        self._counters["rx_bytes"] += len(data)
        self._ready.set()

    def close(self) -> None:
        self._closed = True
        self._ready.set()

    async def get(self) -> bytes | None:
        while not self._q:
            if self._closed:
                return None
            self._ready.clear()
            await self._ready.wait()
        return self._q.popleft()


def _new_counters() -> dict[str, int]:
    names = ("rx_chunks", "rx_bytes", "rx_dropped", "rx_sink_errors", "tx_chunks", "tx_bytes", "tx_errors")
    return dict.fromkeys(names, 0)


class Link:
    """Base: ``async with open_link(spec) as link: async for chunk in link: ...; link.send(data)``."""

    datagrams = False  # True: every chunk holds whole MAVLink frames (UDP)

    def __init__(self, spec: ConnectionSpec, max_pending: int) -> None:
        self.spec = spec
        self.counters = _new_counters()
        self._inbox = _Inbox(max_pending, self.counters)
        self.sink: Callable[[bytes], None] | None = None
        """Datagram links: called with each datagram as it is read, instead of queueing it. Iterating
        the link then just waits for it to close."""

    @property
    def name(self) -> str:
        return str(self.spec)

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    async def __aenter__(self) -> Link:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._inbox.close()

    def __aiter__(self) -> AsyncIterator[bytes]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[bytes]:
        while True:
            chunk = await self._inbox.get()
            if chunk is None:
                return
            yield chunk


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when nobody listens on udpout: normal, counted.
        self.link.counters["tx_errors"] += 1


class UdpLink(Link):
    """``udpin:HOST:PORT`` listens and replies to the last sender; ``udpout:HOST:PORT`` sends there."""

    datagrams = True

    def __init__(self, spec: ConnectionSpec, max_pending: int) -> None:
        super().__init__(spec, max_pending)
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: Any = None

    async def __aenter__(self) -> UdpLink:
        loop = asyncio.get_running_loop()
        assert self.spec.host is not None and self.spec.port is not None
        try:
            if self.spec.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpProtocol(self), local_addr=(self.spec.host, self.spec.port)
                )
            else:
                self._peer = (self.spec.host, self.spec.port)
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpProtocol(self), remote_addr=self._peer, family=socket.AF_INET
                )
        except OSError as exc:
            raise StartupError(_endpoint_error(self.spec, exc)) from exc
        self._transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
        log.info("link up %s", self.name)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await super().__aexit__(*exc)
        if self._transport is not None:
            self._transport.close()

    @property
    def local_port(self) -> int:
        assert self._transport is not None
        return int(self._transport.get_extra_info("sockname")[1])

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        if self.spec.kind == "udpin":
            self._peer = addr
        sink = self.sink
        if sink is None:
            self._inbox.put(data)
            return
        c = self.counters
        c["rx_chunks"] += 1
        c["rx_bytes"] += len(data)
        try:
            sink(data)
        except Exception:  # the sink promises not to raise; if it does, the link must live on
            c["rx_sink_errors"] += 1
            log.exception("%s: handling a datagram failed", self.name)

    def send(self, data: bytes) -> None:
        if self._transport is None or self._peer is None:
            self.counters["tx_errors"] += 1
            return
        try:
            if self.spec.kind == "udpin":
                self._transport.sendto(data, self._peer)
            else:
                self._transport.sendto(data)
        except OSError:
            self.counters["tx_errors"] += 1
            return
        self.counters["tx_chunks"] += 1
        self.counters["tx_bytes"] += len(data)


def _endpoint_error(spec: ConnectionSpec, exc: OSError) -> str:
    """One line naming the endpoint, what went wrong and the fix."""
    where = f"{spec.kind}:{spec.host}:{spec.port}"
    if exc.errno is None and isinstance(exc.__cause__, OSError):
        exc = exc.__cause__  # uvloop: "could not bind to local_addr" from the bind's own error
    if isinstance(exc, socket.gaierror):
        return (
            f"{where}: cannot resolve host {spec.host!r} ({exc.strerror}); "
            "use an IP address or a name this machine can resolve"
        )
    if exc.errno == errno.EADDRINUSE:
        return (
            f"{where}: port {spec.port} is already in use on {spec.host}; "
            "stop the other program (another mav-ahrs, a GCS) or pick another port"
        )
    if exc.errno == errno.EADDRNOTAVAIL:
        return (
            f"{where}: {spec.host} is not an address of this machine; "
            "bind to 0.0.0.0 (all interfaces), 127.0.0.1 or one of this host's addresses"
        )
    if exc.errno == errno.EACCES:
        return f"{where}: permission denied ({exc.strerror}); use a port >= 1024 or run with the right rights"
    return f"{where}: cannot open ({exc.strerror or exc}); check the host and port"


class StreamLink(Link):
    """TCP client (``tcp:HOST:PORT``) or serial (``/dev/ttyACM0,921600``), reconnecting with back-off."""

    def __init__(self, spec: ConnectionSpec, max_pending: int, reconnect_max_s: float = 5.0) -> None:
        super().__init__(spec, max_pending)
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None
        self._reconnect_max_s = reconnect_max_s
        self.counters["connects"] = 0
        self._connected = asyncio.Event()

    async def _open(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self.spec.kind == "tcp":
            assert self.spec.host is not None and self.spec.port is not None
            return await asyncio.open_connection(self.spec.host, self.spec.port)
        import serial_asyncio_fast  # optional extra: pip install mav-ahrs[serial]

        reader, writer = await serial_asyncio_fast.open_serial_connection(
            url=self.spec.device, baudrate=self.spec.baud or 115200
        )
        return reader, writer

    async def _pump(self) -> None:
        delay = 0.2
        while True:
            try:
                reader, writer = await self._open()
            except (OSError, ValueError) as exc:
                log.warning("link %s: connect failed (%s); retry in %.1f s", self.name, exc, delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, self._reconnect_max_s)
                continue
            delay = 0.2
            self._writer = writer
            self.counters["connects"] += 1
            self._connected.set()
            log.info("link up %s", self.name)
            try:
                while data := await reader.read(65536):
                    self._inbox.put(data)
            except OSError as exc:
                log.warning("link %s: read failed (%s)", self.name, exc)
            finally:
                self._writer = None
                self._connected.clear()
                with contextlib.suppress(Exception):
                    writer.close()
            log.warning("link %s: closed; reconnecting", self.name)

    async def __aenter__(self) -> StreamLink:
        if self.spec.kind == "serial":  # a missing extra is one start-up line, not a dead input
            from mav_ahrs.io.startup import require

            require("serial_asyncio_fast", "serial", f"serial input {self.spec}")
        self._task = asyncio.create_task(self._pump(), name=f"link {self.name}")
        # Wait briefly for the first connection so early sends are not lost; carry on regardless.
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._connected.wait(), 2.0)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await super().__aexit__(*exc)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._writer is not None:
            self._writer.close()

    def send(self, data: bytes) -> None:
        w = self._writer
        if w is None or w.is_closing():
            self.counters["tx_errors"] += 1
            return
        transport = w.transport
        if transport.get_write_buffer_size() > 1 << 20:
            # A stalled peer must not grow our memory: shed instead.
            self.counters["tx_errors"] += 1
            return
        w.write(data)
        self.counters["tx_chunks"] += 1
        self.counters["tx_bytes"] += len(data)


class TcpServerLink(Link):
    """``tcpin:HOST:PORT``: listens; the autopilot (or a router, a SITL) connects to us. One peer at a
    time, as on a serial cable: a new connection replaces the old one (whose half-received frame must not
    be spliced into the new byte stream, so it is closed). Sends go to the connected peer."""

    def __init__(self, spec: ConnectionSpec, max_pending: int) -> None:
        super().__init__(spec, max_pending)
        self._server: asyncio.base_events.Server | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._reader_task: asyncio.Task[None] | None = None
        self.counters["connects"] = 0

    async def __aenter__(self) -> TcpServerLink:
        assert self.spec.host is not None and self.spec.port is not None
        try:
            self._server = await asyncio.start_server(self._accept, self.spec.host, self.spec.port)
        except OSError as exc:
            raise StartupError(_endpoint_error(self.spec, exc)) from exc
        log.info("link up %s (waiting for a connection)", self.name)
        return self

    @property
    def local_port(self) -> int:
        assert self._server is not None
        return int(self._server.sockets[0].getsockname()[1])

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        old = self._writer
        if old is not None:
            log.warning("link %s: %s connected, replacing the previous peer", self.name, peer)
            old.close()
        else:
            log.info("link %s: %s connected", self.name, peer)
        self._writer = writer
        self.counters["connects"] += 1
        try:
            while data := await reader.read(65536):
                if self._writer is not writer:
                    break  # replaced meanwhile
                self._inbox.put(data)
        except OSError as exc:
            log.warning("link %s: read from %s failed (%s)", self.name, peer, exc)
        finally:
            if self._writer is writer:
                self._writer = None
                log.warning("link %s: %s disconnected; waiting for a connection", self.name, peer)
            with contextlib.suppress(Exception):
                writer.close()

    async def __aexit__(self, *exc: object) -> None:
        await super().__aexit__(*exc)
        if self._writer is not None:
            self._writer.close()
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)

    def send(self, data: bytes) -> None:
        w = self._writer
        if w is None or w.is_closing() or w.transport.get_write_buffer_size() > 1 << 20:
            self.counters["tx_errors"] += 1  # nobody connected, or a stalled peer: shed, never grow
            return
        w.write(data)
        self.counters["tx_chunks"] += 1
        self.counters["tx_bytes"] += len(data)


def open_link(text_or_spec: str | ConnectionSpec, max_pending: int = 4096) -> Link:
    spec = parse_connection(text_or_spec) if isinstance(text_or_spec, str) else text_or_spec
    if spec.kind in ("udpin", "udpout"):
        return UdpLink(spec, max_pending)
    if spec.kind == "tcpin":
        return TcpServerLink(spec, max_pending)
    return StreamLink(spec, max_pending)
