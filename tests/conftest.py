"""Shared helpers for the end-to-end tests: free loopback ports, a pymavlink ground station, the service
and the SITL feeder as subprocesses, and a real mosquitto broker.

Everything binds 127.0.0.1 only, and every test takes its own free ports (a second listener on a UDP port
silently steals the datagrams).
"""

from __future__ import annotations

import ast
import asyncio
import contextlib
import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

HOST = "127.0.0.1"
BIN_DIR = os.path.dirname(sys.executable)
MAV_AHRS = os.path.join(BIN_DIR, "mav-ahrs")
MOSQUITTO = "/usr/sbin/mosquitto"


# --------------------------------------------------------------------------------------------------
# State: every test gets its own default state directory (fault log, params, signing state), inherited
# by the services it starts, so that no test sees another's files (the defaults used to be the cwd).


@pytest.fixture(autouse=True)
def _own_state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg-state"))
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)


# --------------------------------------------------------------------------------------------------
# Ports


def free_port() -> int:
    """A free TCP port on loopback (for brokers)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


# --------------------------------------------------------------------------------------------------
# A minimal ground station


class Gcs:
    """A bound UDP socket and pymavlink's MAVLink 2 codec; replies go to the last sender."""

    def __init__(self, port: int, src_system: int = 255, src_component: int = 190) -> None:
        self.port = port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, port))
        self.sock.settimeout(0.05)
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.sender = mavlink2.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.peer: tuple[str, int] | None = None
        self.received: list[Any] = []
        self.arrival: list[float] = []  # time.monotonic() of each received message

    def pump(self, seconds: float, until: Callable[[Any], bool] | None = None) -> bool:
        """Receive for up to ``seconds``; True as soon as ``until(msg)`` holds."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, self.peer = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            now = time.monotonic()
            for msg in self.mav.parse_buffer(data) or []:
                self.received.append(msg)
                self.arrival.append(now)
                if until is not None and until(msg):
                    return True
        return False

    def send(self, msg: Any, addr: tuple[str, int] | None = None) -> None:
        target = addr or self.peer
        assert target is not None, "nobody to reply to yet"
        self.sock.sendto(msg.pack(self.sender), target)

    def of(self, mtype: str, since: float = -1.0) -> list[Any]:
        pairs = zip(self.received, self.arrival, strict=True)
        return [m for m, t in pairs if m.get_type() == mtype and t >= since]

    def close(self) -> None:
        self.sock.close()


def command_long(gcs: Gcs, command: int, *params: float, target: tuple[int, int] = (1, 200)) -> Any:
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return gcs.sender.command_long_encode(target[0], target[1], command, 0, *p)


# --------------------------------------------------------------------------------------------------
# The service and the SITL feeder as subprocesses


def site_overrides(run: Any) -> list[str]:
    """--set options that tell the estimator the SITL run's site (so heading is true, not magnetic)."""
    s = run.site
    out = []
    for key, value in (
        ("estimator.latitude_deg", s.latitude_deg),
        ("estimator.longitude_deg", s.longitude_deg),
        ("estimator.altitude_m", s.altitude_m),
        ("estimator.decimal_year", 2026.5),
    ):
        out += ["--set", f"{key}={value}"]
    return out


_COUNTER_BLOCK = re.compile(r"(\w+)=(\{[^{}]*\})")


class ServiceProcess:
    """``mav-ahrs run ...`` with its log in a file; SIGINT stops it and the final counters are parsed."""

    def __init__(self, log_path: Path, args: list[str]) -> None:
        self.log_path = log_path
        with open(log_path, "wb") as log:
            self.proc = subprocess.Popen([MAV_AHRS, "run", *args], stdout=log, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return int(self.proc.returncode)

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_up(self, timeout_s: float = 60.0) -> None:
        """Until the service logs 'service up' (its links are bound): a loaded machine may take seconds."""
        deadline = time.monotonic() + timeout_s
        while "service up:" not in self.log_text() and self.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "service up:" in self.log_text(), self.log_text()[-3000:]

    def final_counters(self) -> dict[str, dict[str, int]]:
        """The ``service down: counters={...} estimator={...} ...`` line logged at shutdown, as dicts."""
        lines = [line for line in self.log_text().splitlines() if "service down:" in line]
        assert lines, f"no final counters in the service log:\n{self.log_text()[-3000:]}"
        line = lines[-1].split("service down:", 1)[1]
        return {name: ast.literal_eval(body) for name, body in _COUNTER_BLOCK.findall(line)}

    def rss_kb(self) -> int:
        with open(f"/proc/{self.pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        raise AssertionError("no VmRSS")


@pytest.fixture
def start_service(tmp_path: Path) -> Iterator[Callable[..., ServiceProcess]]:
    """Factory: ``start_service(*args)`` runs ``mav-ahrs run *args``; every one is stopped at the end."""
    started: list[ServiceProcess] = []

    def start(*args: str) -> ServiceProcess:
        svc = ServiceProcess(tmp_path / f"service{len(started)}.log", list(args))
        started.append(svc)
        return svc

    yield start
    for svc in started:
        svc.stop()


def start_feeder(
    port: int, *, duration_s: float, speed: float, seed: int = 3, extra: tuple[str, ...] = ()
) -> Any:
    """The SITL feeder (``python -m sitl``) sending the autopilot's MAVLink stream to 127.0.0.1:port."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl",
            "--scenario",
            "maneuver",
            "--seed",
            str(seed),
            "--duration",
            str(duration_s),
            "--udp",
            f"{HOST}:{port}",
            "--speed",
            str(speed),
            "--quiet",
            *extra,
        ],
    )


def stop_process(proc: Any, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# --------------------------------------------------------------------------------------------------
# mosquitto


class Broker:
    """One mosquitto process on a fixed loopback port; can be killed, stopped and restarted."""

    def __init__(self, workdir: Path, port: int, extra_conf: str = "allow_anonymous true\n") -> None:
        self.workdir = workdir
        self.port = port
        self.conf = workdir / "mosquitto.conf"
        # As root, mosquitto drops to user "mosquitto", which could not read files under tmp_path.
        stay = "user root\n" if os.geteuid() == 0 else ""
        self.conf.write_text(f"listener {port} {HOST}\n{extra_conf}persistence false\n{stay}")
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 5.0) -> None:
        log = open(self.workdir / "mosquitto.log", "ab")  # noqa: SIM115 - handed to the child
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=log, stderr=subprocess.STDOUT)
        log.close()
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited ({self.proc.returncode}): {self.log_text()}")
            try:
                socket.create_connection((HOST, self.port), timeout=0.2).close()
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"mosquitto not accepting on {self.port}: {self.log_text()}") from None
                time.sleep(0.01)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()  # SIGKILL: no goodbye to anyone
            self.proc.wait()

    def signal(self, sig: signal.Signals) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def log_text(self) -> str:
        path = self.workdir / "mosquitto.log"
        return path.read_text(errors="replace")[-2000:] if path.exists() else ""

    def url(self, prefix: str, scheme: str = "mqtt") -> str:
        return f"{scheme}://{HOST}:{self.port}/{prefix}"


@pytest.fixture
def make_broker(tmp_path: Path) -> Iterator[Callable[..., Broker]]:
    """Factory: ``make_broker(extra_conf=...)`` starts a broker on a free port; all are killed at the end."""
    if not os.access(MOSQUITTO, os.X_OK):
        pytest.skip(f"mosquitto broker not installed at {MOSQUITTO} (Debian package 'mosquitto')")
    brokers: list[Broker] = []

    def make(extra_conf: str = "allow_anonymous true\n") -> Broker:
        workdir = tmp_path / f"broker{len(brokers)}"
        workdir.mkdir()
        broker = Broker(workdir, free_port(), extra_conf)
        brokers.append(broker)
        broker.start()
        return broker

    yield make
    for broker in brokers:
        with contextlib.suppress(ProcessLookupError):
            broker.signal(signal.SIGCONT)
        broker.kill()


@pytest.fixture
def broker(make_broker: Callable[..., Broker]) -> Broker:
    return make_broker()


class CaptureLink:
    """A stand-in output link for an in-process Service: parses what the service sends to it."""

    name = "capture"

    def __init__(self) -> None:
        self.counters = {"rx_dropped": 0}
        self.parser = mavlink2.MAVLink(None)
        self.messages: list[Any] = []

    def send(self, data: bytes) -> None:
        self.messages.extend(self.parser.parse_buffer(data) or [])

    def of_type(self, mtype: str) -> list[Any]:
        return [m for m in self.messages if m.get_type() == mtype]


class MqttCollector(threading.Thread):
    """Subscribes to ``prefix/#`` in its own event loop; keeps every JSON payload by topic."""

    def __init__(self, port: int, prefix: str) -> None:
        super().__init__(daemon=True)
        self.port, self.prefix = port, prefix
        self.messages: list[tuple[str, Any]] = []
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.error: Exception | None = None

    def run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        import aiomqtt

        try:
            async with aiomqtt.Client(HOST, self.port) as client:
                await client.subscribe(f"{self.prefix}/#")
                self.ready.set()
                it = client.messages.__aiter__()
                while not self.stop.is_set():
                    try:
                        msg = await asyncio.wait_for(it.__anext__(), 0.2)
                    except TimeoutError:
                        continue
                    self.messages.append((str(msg.topic), json.loads(bytes(msg.payload))))  # type: ignore[arg-type, unused-ignore]
        except aiomqtt.MqttError as exc:  # the broker went away (a test stopped it): keep what came
            self.error = exc

    def health(self) -> list[dict[str, Any]]:
        return [p for t, p in self.messages if t == f"{self.prefix}/health"]


def strict_json(payload: bytes | bytearray) -> Any:
    """json.loads that refuses NaN / Infinity / -Infinity (which the stdlib accepts by default)."""

    def reject(token: str) -> Any:
        raise AssertionError(f"non-standard JSON constant {token} in {payload!r}")

    return json.loads(payload, parse_constant=reject)


@dataclasses.dataclass
class Received:
    topic: str
    body: Any
    retain: bool
    t_mono: float


class MqttSubscriber:
    """An aiomqtt subscriber on ``topic`` that collects decoded messages and reconnects (quickly) if
    the broker dies."""

    def __init__(self, port: int, topic: str, **client_kwargs: Any) -> None:
        self.port = port
        self.topic = topic
        self.client_kwargs = client_kwargs
        self.messages: list[Received] = []
        self.subscribed = asyncio.Event()
        self.errors: list[BaseException] = []
        self.connections = 0

    async def run(self) -> None:
        import aiomqtt

        while True:
            try:
                async with aiomqtt.Client(HOST, self.port, timeout=3, **self.client_kwargs) as client:
                    await client.subscribe(self.topic, qos=1)
                    self.connections += 1
                    self.subscribed.set()
                    async for m in client.messages:
                        assert isinstance(m.payload, bytes | bytearray)
                        body = strict_json(m.payload)
                        self.messages.append(Received(str(m.topic), body, bool(m.retain), time.monotonic()))
            except aiomqtt.MqttError as exc:
                self.subscribed.clear()
                self.errors.append(exc)
                await asyncio.sleep(0.02)

    def on(self, relative: str, since: float = -1.0) -> list[Received]:
        return [m for m in self.messages if m.topic.endswith("/" + relative) and m.t_mono >= since]

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                topics = sorted({m.topic for m in self.messages})
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; got {topics}")
            await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def subscribed(port: int, topic: str, **client_kwargs: Any) -> AsyncIterator[MqttSubscriber]:
    sub = MqttSubscriber(port, topic, **client_kwargs)
    task = asyncio.create_task(sub.run())
    try:
        async with asyncio.timeout(5):
            await sub.subscribed.wait()
        yield sub
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
