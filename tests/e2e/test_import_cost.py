"""The light start-up of issue #13: what ``import mav_ahrs`` and ``mav-ahrs run`` load, in fresh processes.

The module checks are the real guard: an eager ``import matplotlib`` (or numba, pyarrow, ...) anywhere on
the service's path fails here. The time bounds are generous breakage bounds (5x the 0.2 s target, best
of three, so a loaded CI machine does not fail them); ``scripts/bench_import.py`` gives the figures.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_import", ROOT / "scripts" / "bench_import.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _bench()


@pytest.fixture
def env() -> Iterator[dict[str, str]]:
    with tempfile.TemporaryDirectory(prefix="import_cost_") as state:
        yield bench.child_env(no_pyc=False, state_dir=state)


def test_import_mav_ahrs_loads_no_heavy_module_and_not_even_numpy(env: dict[str, str]) -> None:
    times, modules = [], []
    for _ in range(3):
        s, _wall, modules = bench.measure(bench.import_code("import mav_ahrs"), env)
        times.append(s)
    assert bench.heavy_loaded(modules) == []
    # The public API resolves on first use (mav_ahrs/__init__.py): the package alone is ~1 ms.
    assert "numpy" not in modules
    assert "mav_ahrs.core.estimator" not in modules
    assert min(times) < 1.0, times


def test_the_public_api_still_imports_from_the_package(env: dict[str, str]) -> None:
    code = bench.import_code(
        "from mav_ahrs import Estimator, EstimatorOutput, EstimatorParams, HealthFlags, config\n"
        "import mav_ahrs\n"
        "assert mav_ahrs.Estimator is Estimator and Estimator.__module__ == 'mav_ahrs.core.estimator'\n"
        "assert mav_ahrs.HealthFlags.ATTITUDE_VALID and mav_ahrs.config is config\n"
        "assert set(mav_ahrs.__all__) <= set(dir(mav_ahrs))\n"
        "try:\n"
        "    mav_ahrs.no_such_name\n"
        "except AttributeError:\n"
        "    pass\n"
        "else:\n"
        "    raise SystemExit('no AttributeError')\n"
    )
    _s, _wall, modules = bench.measure(code, env)
    assert "mav_ahrs.core.estimator" in modules


def test_mav_ahrs_run_starts_without_optional_packages(env: dict[str, str]) -> None:
    # The real path (cli.main(["run", ...])) up to the "service up" line: links open, fault log open.
    times, modules = [], []
    for _ in range(3):
        s, _wall, modules = bench.measure(bench.run_code(), env)
        times.append(s)
    assert bench.heavy_loaded(modules) == []
    # No MQTT configured: not even our MQTT module; no serial link: not the serial transport.
    assert "mav_ahrs.io.mqtt" not in modules
    # What it cannot do without (the floor in docs/performance.md): numpy and ONE pymavlink dialect.
    assert "numpy" in modules and "pymavlink.dialects.v20.ardupilotmega" in modules
    dialects = [m for m in modules if m.startswith("pymavlink.dialects.v") and m.count(".") == 3]
    assert dialects == ["pymavlink.dialects.v20.ardupilotmega"]
    assert min(times) < 1.0, times


def test_heavy_loaded_sees_submodules() -> None:
    # The check itself must be able to fail.
    assert bench.heavy_loaded(["numpy", "matplotlib.pyplot", "numba", "os"]) == ["matplotlib", "numba"]
    assert bench.heavy_loaded(["pymavlink.mavutil"]) == ["pymavlink.mavutil"]
    assert bench.heavy_loaded(["richard"]) == []


def test_bench_import_script_runs() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_import.py"), "--repeat", "1"],
        env=dict(os.environ),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert "import mav_ahrs" in out.stdout
    assert "heavy optional modules loaded by the run path: none" in out.stdout
