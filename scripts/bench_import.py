"""Start-up cost of mav-ahrs, each case in fresh interpreters: the median (and min) of ``--repeat`` runs.

Cases (issue #13: ``import mav_ahrs`` and the service's start-up under 0.2 s):

* ``import mav_ahrs``: the package alone (the public API is resolved lazily: no numpy yet);
* ``mav-ahrs run``: ``mav_ahrs.cli.main(["run", ...])`` from its first line to the service's
  ``service up`` log line (every import the run path makes, the config, the service, the fault log
  and two UDP links), and the same from process spawn (+ the interpreter's own start);
* ``floor``: numpy, asyncio and pymavlink's ardupilotmega dialect, which ``run`` cannot do without;
* ``interpreter``: ``python -c pass``, spawn to exit.

In-process times are ``time.perf_counter()`` around the work, so the interpreter's start is not in
them. By default a warm-up run writes the project's ``.pyc`` files first, as a ``pip install`` does;
``--no-pyc`` measures with ``PYTHONDONTWRITEBYTECODE=1`` and no cache, i.e. the project compiled from
source in every process (an editable install in a shell that sets it). The heavy optional modules
(matplotlib, numba, pyarrow, ...) the run path loaded are listed: there should be none.
``--top N`` prints the run path's N largest import costs by top-level package (``-X importtime``).

    .venv/bin/python scripts/bench_import.py [--repeat 5] [--no-pyc] [--top 12] [--limit 0.2]

Exit status 1 when ``--limit S`` is given and a median (``import mav_ahrs``, ``mav-ahrs run``) exceeds it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Optional or test-only packages the service must not load at start-up (top-level module names).
HEAVY = (
    "matplotlib",
    "numba",
    "llvmlite",
    "pyarrow",
    "pandas",
    "scipy",
    "dask",
    "distributed",
    "pyulog",
    "rich",
    "aiomqtt",
    "paho",
    "serial",
    "serial_asyncio_fast",
    "PIL",
    "lxml",
    "pymavlink.mavutil",
)

_IMPORT_CHILD = """
import json, sys, time
t0 = time.perf_counter()
{stmt}
dt = time.perf_counter() - t0
print(json.dumps({{"s": dt, "modules": sorted(sys.modules)}}))
"""

# The real run path, stopped at its "service up" line (logged once the links are open, before the
# task group starts): the stdout line is the time since this script's first line and sys.modules.
_RUN_CHILD = """
import time
t0 = time.perf_counter()
import json, logging, os, sys


class _Up(logging.Handler):
    def emit(self, record):
        if record.getMessage().startswith("service up"):
            dt = time.perf_counter() - t0
            sys.stdout.write(json.dumps({"s": dt, "modules": sorted(sys.modules)}) + "\\n")
            sys.stdout.flush()
            os._exit(0)


logging.getLogger("mav_ahrs.service").addHandler(_Up())
from mav_ahrs.cli import main

main(["run", "--input", "udpin:127.0.0.1:0", "--out", "udpout:127.0.0.1:9"])
os._exit(3)  # the service came back without saying "service up"
"""


def child_env(no_pyc: bool, state_dir: str) -> dict[str, str]:
    """The environment of a measured process: its own state directory (the fault log)."""
    env = {k: v for k, v in os.environ.items() if k != "STATE_DIRECTORY"}
    env["XDG_STATE_HOME"] = state_dir
    if no_pyc:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    else:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def measure(code: str, env: dict[str, str], python: str = sys.executable) -> tuple[float, float, list[str]]:
    """One fresh process: (in-process seconds, spawn-to-exit seconds, sys.modules at the end)."""
    t0 = time.perf_counter()
    out = subprocess.run(
        [python, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60, check=False
    )
    wall = time.perf_counter() - t0
    lines = [line for line in out.stdout.splitlines() if line.startswith("{")]
    if out.returncode != 0 or not lines:
        raise RuntimeError(f"child failed (exit {out.returncode}):\n{out.stderr[-2000:]}")
    rec = json.loads(lines[-1])
    return float(rec["s"]), wall, list(rec["modules"])


def import_code(stmt: str) -> str:
    return _IMPORT_CHILD.format(stmt=stmt)


def run_code() -> str:
    return _RUN_CHILD


def heavy_loaded(modules: list[str]) -> list[str]:
    """The HEAVY modules (or their submodules) present in ``modules``."""
    found = set()
    for name in modules:
        for heavy in HEAVY:
            if name == heavy or name.startswith(heavy + "."):
                found.add(heavy)
    return sorted(found)


def drop_pycache() -> None:
    for d in (ROOT / "mav_ahrs").rglob("__pycache__"):
        shutil.rmtree(d, ignore_errors=True)


def importtime_top(env: dict[str, str], n: int) -> list[tuple[str, float]]:
    """The run path's import self-time summed per top-level package, largest first (ms)."""
    env = dict(env, PYTHONPROFILEIMPORTTIME="1")
    out = subprocess.run(
        [sys.executable, "-c", run_code()], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    per: dict[str, float] = defaultdict(float)
    for line in out.stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, _cum, name = line[len("import time:") :].split("|")
        per[name.strip().split(".")[0]] += int(self_us) / 1000.0
    return sorted(per.items(), key=lambda kv: -kv[1])[:n]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=5, help="fresh processes per case (default 5)")
    p.add_argument("--no-pyc", action="store_true", help="PYTHONDONTWRITEBYTECODE=1, no cached bytecode")
    p.add_argument("--top", type=int, default=0, metavar="N", help="also the run path's N costliest packages")
    p.add_argument("--limit", type=float, help="exit 1 if a median (import, run) exceeds this many seconds")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error("--repeat must be >= 1")
    with tempfile.TemporaryDirectory(prefix="bench_import_") as state:
        env = child_env(args.no_pyc, state)
        if args.no_pyc:
            drop_pycache()
        else:
            measure(run_code(), env)  # warm-up: writes the .pyc files, loads the OS file cache
        cases = [
            ("import mav_ahrs", import_code("import mav_ahrs")),
            ("mav-ahrs run to 'service up'", run_code()),
            ("floor: numpy+asyncio+pymavlink", import_code(FLOOR)),
            ("interpreter: python -c pass", import_code("pass")),
        ]
        print(
            f"python {sys.version.split()[0]}, {args.repeat} fresh processes per case, "
            f"{'no .pyc (compiled from source each time)' if args.no_pyc else 'with .pyc'}"
        )
        print(f"{'case':<32} {'in-process ms':>20} {'spawn to end ms':>20}")
        print(f"{'':<32} {'median':>10}{'min':>10} {'median':>10}{'min':>10}")
        failed = False
        run_modules: list[str] = []
        for label, code in cases:
            inproc, wall = [], []
            for _ in range(args.repeat):
                s, w, modules = measure(code, env)
                inproc.append(s)
                wall.append(w)
            if label.startswith("mav-ahrs run"):
                run_modules = modules
            med = statistics.median(inproc)
            print(
                f"{label:<32} {med * 1e3:>10.0f}{min(inproc) * 1e3:>10.0f} "
                f"{statistics.median(wall) * 1e3:>10.0f}{min(wall) * 1e3:>10.0f}"
            )
            if args.limit is not None and label.split()[0] in ("import", "mav-ahrs") and med > args.limit:
                failed = True
        heavy = heavy_loaded(run_modules)
        print(f"heavy optional modules loaded by the run path: {', '.join(heavy) if heavy else 'none'}")
        if args.top:
            print(f"run path, import self-time by top-level package (one run, -X importtime, {args.top}):")
            for name, ms in importtime_top(env, args.top):
                print(f"  {name:<28} {ms:>7.1f} ms")
    if failed:
        print(f"over the limit of {args.limit * 1e3:.0f} ms", file=sys.stderr)
        return 1
    return 0


FLOOR = "import numpy, asyncio; from pymavlink.dialects.v20 import ardupilotmega"

if __name__ == "__main__":
    raise SystemExit(main())
