"""A ground station on a bench link with only the service on it (issue #12): no false alarms.

MAVProxy's fence module reads SYS_STATUS's GEOFENCE health bit on its own; a 0 there ("error") for a
fence we do not have made it say "fence breach" as soon as our first SYS_STATUS arrived.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import HOST, ServiceProcess, free_udp_port, stop_process

MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")


@pytest.mark.skipif(not os.access(MAVPROXY, os.X_OK), reason="MAVProxy not installed (scripts/setup)")
def test_mavproxy_alone_with_the_service_sees_it_and_no_fence_breach(
    start_service: Callable[..., ServiceProcess], tmp_path: Path
) -> None:
    p_in, p_gcs = free_udp_port(), free_udp_port()
    svc = start_service(
        "--input", f"udpin:{HOST}:{p_in}", "--out", f"udpout:{HOST}:{p_gcs}",
        "--set", "system_id=1", "--set", "faults.db=none", "--set", "params_file=none",
    )  # fmt: skip
    svc.wait_up()
    log = tmp_path / "mavproxy.log"
    with open(log, "wb") as out:
        mavproxy = subprocess.Popen(
            [
                MAVPROXY, f"--master=udpin:{HOST}:{p_gcs}", "--non-interactive", "--no-state",
                "--default-modules=link,fence", "--target-system=1", "--target-component=200",
            ],
            stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 30.0
        while "Detected vehicle 1:200" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert "Detected vehicle 1:200" in log.read_text(), log.read_text()[-2000:]
        time.sleep(4.0)  # several SYS_STATUS at 1 Hz
        assert mavproxy.poll() is None, log.read_text()[-2000:]
    finally:
        stop_process(mavproxy)
    text = log.read_text()
    assert "fence breach" not in text, text[-2000:]
    assert svc.alive()
