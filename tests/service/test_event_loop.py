"""The service's event loop (uvloop where installed, the standard loop on request) and the UDP links'
direct datagram path, on real loopback sockets."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import MAV_AHRS, Gcs, ServiceProcess, free_udp_port

from mav_ahrs.config import ConfigError, StartupError, load_config
from mav_ahrs.io.transports import open_link
from mav_ahrs.service import event_loop

LOOPS = ["asyncio", pytest.param("uvloop", marks=pytest.mark.skipif(
    not event_loop.uvloop_installed(), reason="uvloop not installed"))]  # fmt: skip


@pytest.mark.parametrize("loop", LOOPS)
def test_a_udp_sink_gets_every_datagram_in_order_and_outlives_a_raising_sink(loop: str) -> None:
    port = free_udp_port()
    got: list[int] = []

    def sink(data: bytes) -> None:
        n = int.from_bytes(data, "little")
        got.append(n)
        if n == 50:
            raise RuntimeError("a sink that breaks its promise")

    async def main() -> dict[str, int]:
        link = open_link(f"udpin:127.0.0.1:{port}")
        async with link:
            link.sink = sink
            assert event_loop.running_loop_name() == loop
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                for i in range(200):
                    tx.sendto(i.to_bytes(4, "little"), ("127.0.0.1", port))
                    if i % 20 == 0:
                        await asyncio.sleep(0.01)  # let the loop read while we send
                deadline = time.monotonic() + 5.0
                while len(got) < 200 and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
        return link.counters

    counters = event_loop.run(main(), loop)
    assert got == list(range(200))
    assert counters["rx_chunks"] == 200 and counters["rx_sink_errors"] == 1
    assert counters["rx_dropped"] == 0


def test_the_event_loop_choice_is_checked() -> None:
    with pytest.raises(ConfigError, match="event_loop"):
        load_config(None, ["event_loop='fastest'"])
    assert load_config(None, ["event_loop='asyncio'"]).event_loop == "asyncio"
    assert event_loop.resolve("asyncio") == "asyncio"
    assert event_loop.resolve("auto") == ("uvloop" if event_loop.uvloop_installed() else "asyncio")


def test_asking_for_uvloop_without_it_is_a_start_up_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(event_loop, "uvloop_installed", lambda: False)
    assert event_loop.resolve("auto") == "asyncio"

    async def never() -> None:
        raise AssertionError("must not run")

    with pytest.raises(StartupError, match=r"mav-ahrs\[live\]"):
        event_loop.run(never(), "uvloop")


@pytest.mark.parametrize("loop", LOOPS)
def test_the_service_runs_on_the_chosen_loop(
    loop: str, start_service: Callable[..., ServiceProcess], tmp_path: Path
) -> None:
    assert Path(MAV_AHRS).exists()
    gcs = Gcs(free_udp_port())
    try:
        svc = start_service(
            "--input", f"udpin:127.0.0.1:{free_udp_port()}", "--out", f"udpout:127.0.0.1:{gcs.port}",
            "--set", f"event_loop='{loop}'", "--set", "system_id=1",
        )  # fmt: skip
        svc.wait_up()
        assert f"loop={loop}" in svc.log_text()
        gcs.pump(10.0, until=lambda m: m.get_type() == "HEARTBEAT")
        assert gcs.of("HEARTBEAT"), svc.log_text()[-2000:]
    finally:
        gcs.close()
