"""MAVProxy's own ``param`` commands against our component (3 processes, loopback UDP).

Topology::

    SITL (static bench) --> service input (udpin:A)
    service output (udpout:S) <--> MAVProxy master (udpin:S): our telemetry in, MAVProxy's requests back

MAVProxy is driven on stdin (its interactive shell reads lines with ``input()``) and read on stdout.
``--target-system 1 --target-component 200`` points its ``param`` commands at us: ``param fetch``
sends PARAM_REQUEST_LIST to (1, 200), and ``param show`` shows the (1, 200) table.

Signing: ``signing key PASSPHRASE`` makes MAVProxy sign everything it sends on its masters with
sha256(PASSPHRASE) (``SigningModule.passphrase_to_key``), so the service's ``factory_key_hex`` is that
digest in hex. It is ``signing key``, not ``signing setup``: setup would also send SETUP_SIGNING to the
target, which we do not take (the key is configuration, not something a GCS installs). MAVProxy keeps
accepting our unsigned telemetry because its ``allow_unsigned`` setting defaults to on.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import HOST, ServiceProcess, free_udp_port, start_feeder, stop_process

from mav_ahrs.calibration.mag import MagCalibration
from mav_ahrs.calibration.store import CalibrationRecord, load_calibration, save_calibration
from mav_ahrs.service import param_table

MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
pytestmark = [
    pytest.mark.timeout(90),
    pytest.mark.skipif(not os.access(MAVPROXY, os.X_OK), reason=f"MAVProxy not installed at {MAVPROXY}"),
]
PASSPHRASE = "mav-ahrs-factory"
KEY_HEX = hashlib.sha256(PASSPHRASE.encode("ascii")).hexdigest()  # as MAVProxy's signing module derives it
SENSOR = "imu7"
PROMPT = r"^(?:MAV> )*"  # the shell's prompt is printed without a newline, so it prefixes the next line


class MavProxy:
    """MAVProxy with stdin for commands and stdout collected by a thread."""

    def __init__(self, cwd: Path, master_port: int) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(cwd))  # HOME: no user's startup scripts
        self.proc = subprocess.Popen(
            [
                MAVPROXY,
                f"--master=udpin:{HOST}:{master_port}",
                "--target-system=1",
                "--target-component=200",
                "--no-state",
                "--default-modules=link,param,signing",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            cwd=cwd,
            env=env,
        )
        self._chunks: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        while chunk := self.proc.stdout.read1(65536):  # type: ignore[attr-defined]
            with self._lock:
                self._chunks.append(chunk.decode(errors="replace"))

    def text(self) -> str:
        with self._lock:
            return "".join(self._chunks)

    def cmd(self, line: str) -> int:
        """Send a command; returns the output offset to search from for its answer."""
        mark = len(self.text())
        assert self.proc.stdin is not None
        self.proc.stdin.write((line + "\n").encode())
        self.proc.stdin.flush()
        return mark

    def wait_for(self, pattern: str, timeout_s: float, since: int = 0) -> re.Match[str]:
        end = time.monotonic() + timeout_s
        while True:
            m = re.search(pattern, self.text()[since:], re.MULTILINE)
            if m is not None:
                return m
            if time.monotonic() > end or self.proc.poll() is not None:
                raise AssertionError(
                    f"MAVProxy never printed /{pattern}/; its output:\n{self.text()[-4000:]}"
                )
            time.sleep(0.02)

    def show(self, pattern: str, expected: int, timeout_s: float = 5.0) -> dict[str, float]:
        """``param show PATTERN``: the name -> value lines it prints (all at once, from its cache)."""
        since = self.cmd(f"param show {pattern}")
        line = PROMPT + r"([A-Z][A-Z0-9_]*)\s+(\S+)\s*$"
        end = time.monotonic() + timeout_s
        while True:
            found = {m[1]: float(m[2]) for m in re.finditer(line, self.text()[since:], re.MULTILINE)}
            if len(found) >= expected or time.monotonic() > end:
                return found
            time.sleep(0.02)

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()  # EOF ends its shell
        stop_process(self.proc)


def _record() -> CalibrationRecord:
    s = np.array([[1.05, 0.02, -0.01], [0.02, 0.97, 0.03], [-0.01, 0.03, 1.01]])
    return CalibrationRecord(
        sensor_id=SENSOR,
        date="2026-12-01",
        mag=MagCalibration(np.array([0.12, -0.25, 0.07]), s),
        gyro_bias_rad_s=(0.004, -0.002, 0.001),
    )


def _stored(path: Path) -> dict[str, float]:
    return param_table.cal_values(load_calibration(path, SENSOR))


@pytest.fixture
def rig(
    start_service: Callable[..., ServiceProcess], tmp_path: Path
) -> Iterator[Callable[[bool], tuple[ServiceProcess, MavProxy]]]:
    """``rig(factory)``: the service (store pre-filled), MAVProxy on its output, then the SITL bench feed
    that ends power-on; returns once the service announced its mode through MAVProxy."""
    procs: list[Any] = []

    def make(factory: bool) -> tuple[ServiceProcess, MavProxy]:
        save_calibration(tmp_path / "cal.json", _record())
        p_in, p_out = free_udp_port(), free_udp_port()
        service = start_service(
            "--input",
            f"udpin:{HOST}:{p_in}",
            "--out",
            f"udpout:{HOST}:{p_out}",
            *(["--factory"] if factory else []),
            *(
                "--set",
                "system_id=1",
                "--set",
                f"factory_key_hex='{KEY_HEX}'",
                "--set",
                f"sensor_id='{SENSOR}'",
            ),
            *("--set", f"calibration_file={json.dumps(str(tmp_path / 'cal.json'))}"),
            *("--set", f"params_file={json.dumps(str(tmp_path / 'params.json'))}"),
        )
        mavproxy = MavProxy(tmp_path, p_out)
        procs.append(mavproxy)
        mavproxy.wait_for(r"Detected vehicle 1:200", 20.0)
        # A bench at rest, disarmed (a SITL run reports armed in its very last HEARTBEAT: stopped before).
        procs.append(start_feeder(p_in, duration_s=120.0, speed=4.0, extra=("--scenario", "static")))
        mavproxy.wait_for(r"AP: AHRS: factory mode$" if factory else r"AP: AHRS: normal mode$", 20.0)
        return service, mavproxy

    yield make
    for p in procs:
        if isinstance(p, MavProxy):
            p.close()
        else:
            stop_process(p)


def test_mavproxy_param_fetch_and_show_read_our_params_and_a_signed_set_is_stored(
    rig: Callable[[bool], tuple[ServiceProcess, MavProxy]], tmp_path: Path
) -> None:
    service, mp = rig(True)
    cal_path = tmp_path / "cal.json"
    # WHEN MAVProxy fetches our parameter list
    mp.wait_for(r"Received 41 parameters", 10.0, since=mp.cmd("param fetch"))
    # THEN `param show` lists every CAL_* with the stored values (float32 on the wire)
    shown = mp.show("CAL_*", expected=len(param_table.CAL_PARAMS))
    expected = param_table.cal_values(_record())
    assert shown.keys() == expected.keys()
    for name, value in expected.items():
        assert shown[name] == pytest.approx(value, rel=1e-6, abs=1e-7), name
    assert mp.show("AHRS_MAG_GATE", expected=1) == {"AHRS_MAG_GATE": 3.0}

    # WHEN MAVProxy sets a value without signing: refused (it retries 3 times, then gives up)
    since = mp.cmd("param set CAL_MAG_OFS_X 0.3")
    mp.wait_for(r"AP: AHRS: write refused \(unsigned\)", 5.0, since=since)
    failed = mp.wait_for(
        r"Failed to set CAL_MAG_OFS_X to 0.3 \(invalid returned value (\S+)\)", 10.0, since=since
    )
    assert float(failed[1]) == pytest.approx(0.12, rel=1e-6)
    assert _stored(cal_path) == expected

    # WHEN it signs with the factory key and sets it again: accepted and persisted
    mp.wait_for(r"Setup signing key", 5.0, since=mp.cmd(f"signing key {PASSPHRASE}"))
    since = mp.cmd("param set CAL_MAG_OFS_X 0.3")
    mp.wait_for(r"AP: AHRS: CAL_MAG_OFS_X set, applies at power-on", 10.0, since=since)
    stored = _stored(cal_path)
    assert stored["CAL_MAG_OFS_X"] == pytest.approx(0.3, rel=1e-6)
    assert {k: v for k, v in stored.items() if k != "CAL_MAG_OFS_X"} == {
        k: v for k, v in expected.items() if k != "CAL_MAG_OFS_X"
    }
    assert mp.show("CAL_MAG_OFS_X", expected=1)["CAL_MAG_OFS_X"] == pytest.approx(0.3, rel=1e-6)
    # AND a signed but invalid value (soft iron not positive definite) is refused, the store untouched
    since = mp.cmd("param set CAL_MAG_ODI_X 0.45")
    mp.wait_for(r"AP: AHRS: CAL_MAG_ODI_X not set", 5.0, since=since)
    assert _stored(cal_path) == stored

    assert service.alive(), service.log_text()[-3000:]
    assert service.stop() == 0
    c = service.final_counters()["counters"]
    assert c["param_set_accepted"] == 1 and c["param_set_unsigned"] >= 1 and c["param_set_invalid"] >= 1, c
    assert c["param_set_bad_signature"] == 0 and c["internal_errors"] == 0 and c["rx_bad_data"] == 0, c


def test_mavproxy_signed_param_set_is_refused_in_normal_mode(
    rig: Callable[[bool], tuple[ServiceProcess, MavProxy]], tmp_path: Path
) -> None:
    service, mp = rig(False)
    mp.wait_for(r"Received 41 parameters", 10.0, since=mp.cmd("param fetch"))
    mp.wait_for(r"Setup signing key", 5.0, since=mp.cmd(f"signing key {PASSPHRASE}"))
    # WHEN a correctly signed write arrives in normal mode
    since = mp.cmd("param set CAL_GYR_OFS_Z 0.01")
    # THEN it is locked out: MAVProxy sees the unchanged value and gives up; the store is untouched
    mp.wait_for(r"AP: AHRS: params locked \(normal mode\)", 5.0, since=since)
    failed = mp.wait_for(
        r"Failed to set CAL_GYR_OFS_Z to 0.01 \(invalid returned value (\S+)\)", 10.0, since=since
    )
    assert float(failed[1]) == pytest.approx(0.001, rel=1e-6)
    assert _stored(tmp_path / "cal.json") == param_table.cal_values(_record())
    assert mp.show("CAL_GYR_OFS_Z", expected=1)["CAL_GYR_OFS_Z"] == pytest.approx(0.001, rel=1e-6)
    assert service.stop() == 0
    c = service.final_counters()["counters"]
    assert c["param_set_locked"] >= 1 and c["param_set_accepted"] == 0 and c["internal_errors"] == 0, c
