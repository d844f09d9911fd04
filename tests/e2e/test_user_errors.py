"""Errors a new user meets first (issue #12): a missing extra names the pip install to run, and replay's
exit status says whether every log gave a solution.

A missing extra is made real without uninstalling anything: a directory on PYTHONPATH holds a package
of that name whose import fails, which shadows the installed one for the child process only.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest
from conftest import HOST, MAV_AHRS, free_udp_port

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="shared real logs not present")
QUIET = ("--set", "faults.db=none", "--set", "params_file=none", "--set", "selftest.enabled=false")
LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ (INFO|WARNING) mav_ahrs\.")
PROGRESS_LINE = re.compile(r"^\S+: (reading \(|\s*\d+% replayed)")  # replay on a pipe (docs/replay.md)


def _hidden(tmp_path: Path, *modules: str) -> dict[str, str]:
    """An environment in which ``modules`` cannot be imported (as if the extra were not installed)."""
    root = tmp_path / "hidden"
    for m in modules:
        (root / m).mkdir(parents=True)
        (root / m / "__init__.py").write_text(f"raise ImportError('{m} hidden by the test')\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _run(
    *args: str, env: dict[str, str] | None = None, cwd: Path | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [MAV_AHRS, *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=cwd,
        stdin=subprocess.DEVNULL,
    )


def _last_line(proc: subprocess.CompletedProcess[str], status: int, prefix: str) -> str:
    """Exit ``status``, no traceback, the error as the last stderr line; every other line a log record."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == status, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr
    assert lines and lines[-1].startswith(prefix), proc.stderr
    assert all(LOG_LINE.match(ln) or PROGRESS_LINE.match(ln) for ln in lines[:-1]), proc.stderr
    return lines[-1]


def test_mqtt_without_aiomqtt_names_the_extra(tmp_path: Path) -> None:
    env = _hidden(tmp_path, "aiomqtt")
    args = ("run", "--input", f"udpin:{HOST}:{free_udp_port()}", "--mqtt", f"mqtt://{HOST}:1/x", *QUIET)
    proc = _run(*args, env=env)
    line = _last_line(proc, 1, "mav-ahrs: cannot start: ")
    assert "aiomqtt" in line and 'pip install "mav-ahrs[mqtt]"' in line, line
    # checked before any link opens: nothing about links or the service coming up precedes it
    assert not any(w in proc.stderr for w in ("udpin", "listening", "service up")), proc.stderr
    print(line)


def test_serial_input_without_pyserial_names_the_extra_instead_of_running_on(tmp_path: Path) -> None:
    env = _hidden(tmp_path, "serial_asyncio_fast", "serial")
    proc = _run("run", "--input", "/dev/ttyUSB7,921600", *QUIET, env=env)
    line = _last_line(proc, 1, "mav-ahrs: cannot start: ")
    assert "serial input /dev/ttyUSB7,921600" in line and 'pip install "mav-ahrs[serial]"' in line, line
    assert "service up" not in proc.stderr  # no dead input left running
    print(line)


@needs_real
def test_replay_without_matplotlib_says_no_plots_works_and_it_does(tmp_path: Path) -> None:
    env = _hidden(tmp_path, "matplotlib")
    log = str(REAL / "ardusub_bluerov2_small.BIN")
    proc = _run("replay", log, "--out", str(tmp_path / "out"), env=env)
    line = _last_line(proc, 1, "mav-ahrs replay: ")
    assert 'pip install "mav-ahrs[plot]"' in line and "--no-plots" in line, line
    assert not (tmp_path / "out").exists()  # refused before the replay, not after it
    print(line)
    ok = _run("replay", log, "--out", str(tmp_path / "out"), "--no-plots", "--quiet", env=env)
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "out" / "ardusub_bluerov2_small_BIN" / "estimate.csv").exists()


@needs_real
def test_ulog_without_pyulog_names_the_extra(tmp_path: Path) -> None:
    env = _hidden(tmp_path, "pyulog")
    proc = _run(
        "replay", str(REAL / "px4_auav_x21_sample.ulg"), "--out", str(tmp_path), "--no-plots", env=env
    )
    line = _last_line(proc, 1, "mav-ahrs replay: ")
    assert "px4_auav_x21_sample.ulg" in line and 'pip install "mav-ahrs[replay]"' in line, line
    assert "ImportError" not in line and ".py:" not in line  # not a Python error with its source line
    print(line)


@needs_real
def test_replay_exit_status_no_solution(tmp_path: Path) -> None:
    """A ground-station tlog with 2 Hz RAW_IMU: replayed, reported, and exit status 3 (NO SOLUTION)."""
    proc = _run(
        "replay", str(REAL / "apm_copter_2013-10-13_18-50-10.tlog"), "--out", str(tmp_path), "--no-plots"
    )
    line = _last_line(proc, 3, "mav-ahrs replay: ")
    assert "NO SOLUTION (insufficient IMU rate, IMU at 1.9 Hz)" in line, line
    assert "verdict    NO SOLUTION" in proc.stdout  # the report is still printed
    print(line)


@needs_real
def test_fleet_with_a_missing_file_exits_non_zero(tmp_path: Path) -> None:
    missing = tmp_path / "not_there.bin"
    proc = _run(
        "replay",
        str(REAL / "ardusub_bluerov2_small.BIN"),
        str(missing),
        "--out",
        str(tmp_path / "o"),
        "--no-plots",
    )
    assert proc.returncode == 1, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("mav-ahrs replay: ")]
    assert errors == [f"mav-ahrs replay: {missing}: No such file or directory"], proc.stderr
    assert "ardusub_bluerov2_small.BIN: ok" in proc.stderr  # the good log was still replayed
    assert (tmp_path / "o" / "fleet.csv").exists() or any((tmp_path / "o").glob("fleet*"))
    print(errors[0])


def test_replay_of_a_missing_log_is_one_line(tmp_path: Path) -> None:
    """A single log that is not there: its one error line, nothing before it, exit status 1."""
    missing = tmp_path / "not_there.tlog"
    proc = _run("replay", str(missing), "--out", str(tmp_path / "o"), "--no-plots")
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.splitlines() == [f"mav-ahrs replay: {missing}: No such file or directory"], proc.stderr
    assert proc.stdout == ""
