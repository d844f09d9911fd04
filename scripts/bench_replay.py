#!/usr/bin/env python3
"""Replay throughput vs pymavlink's decode-only pass, and peak memory: is fusion ever the bottleneck?

    .venv/bin/python scripts/bench_replay.py                 # 30 min SITL tlog (200 Hz IMU), made if missing
    .venv/bin/python scripts/bench_replay.py --repeat 8      # also 8 copies back to back: RSS vs size
    .venv/bin/python scripts/bench_replay.py --log FILE      # any .tlog / .bin / .ulg

Each pass runs in its own process, so its peak RSS (ru_maxrss) is its own:

* ``pymavlink decode-only``: ``mavutil.mavlink_connection(tlog).recv_msg()`` until the end, nothing else;
* ``mav-ahrs reader``: our streaming reader alone (records decoded, nothing fused);
* ``replay``: ``mav-ahrs replay`` without plots: survey, Ingest, Estimator, solution at 50 Hz, summary
  (decoding in its background reader process when there are two cores: its peak RSS is printed too);
* ``replay --fast``: the same with the compiled filter kernels (numba), when numba is installed.

Printed: IMU samples per second for each and the ratio replay / decode-only (issue 13: >= 1.0 on every log).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def phase_decode(path: str) -> dict[str, float]:
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil  # type: ignore[import-untyped]

    t0 = time.perf_counter()
    conn = mavutil.mavlink_connection(path, dialect="ardupilotmega")
    n = imu = 0
    while True:
        m = conn.recv_msg()
        if m is None:
            break
        n += 1
        if m.get_type() in ("RAW_IMU", "HIGHRES_IMU", "SCALED_IMU"):
            imu += 1
    return {"s": time.perf_counter() - t0, "messages": n, "imu": imu, "rss_mb": _rss_mb()}


def phase_reader(path: str) -> dict[str, float]:
    from mav_ahrs.io.samples import ImuSample
    from mav_ahrs.replay.engine import iter_items

    t0 = time.perf_counter()
    n = imu = 0
    for item in iter_items(path):
        n += 1
        imu += isinstance(item, ImuSample)
    return {"s": time.perf_counter() - t0, "items": n, "imu": imu, "rss_mb": _rss_mb()}


def phase_replay(path: str, kernels: str = "numpy") -> dict[str, float]:
    from mav_ahrs.replay.engine import ReplayOptions, replay_log
    from mav_ahrs.replay.metrics import summary_rows

    t0 = time.perf_counter()
    r = replay_log(path, ReplayOptions(kernels=kernels))
    rows = summary_rows(r, 0.02)
    return {
        "s": time.perf_counter() - t0,
        "imu": r.timing["imu"].count,
        "imu_accepted": r.estimator_counters.get("imu_accepted", 0),
        "rows": len(rows),
        "rss_mb": _rss_mb(),
        # The background reader process: its own peak (the two add up at worst).
        "reader_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0,
        "cpu_s": r.cpu_s,
    }


def phase_replay_fast(path: str) -> dict[str, float]:
    """The replay with the compiled filter kernels (numba; mav_ahrs/core/kernels.py), as `replay --fast`."""
    return phase_replay(path, "numba")


PHASES = {
    "decode": phase_decode, "reader": phase_reader, "replay": phase_replay, "replay-fast": phase_replay_fast,
}


def run_phase(name: str, path: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--phase", name, str(path)],
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
    ).stdout
    result: dict[str, float] = json.loads(out.strip().splitlines()[-1])
    return result


def make_long_tlog(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    print(f"writing {path} (SITL 'long': 30 min, 200 Hz RAW_IMU) ...", flush=True)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl",
            "--scenario",
            "long",
            "--imu-rate",
            "200",
            "--tlog",
            str(path),
            "--quiet",
        ],
        check=True,
        cwd=ROOT,
    )


def repeated(path: Path, n: int) -> Path:
    big = path.with_name(f"{path.stem}_x{n}{path.suffix}")
    if not big.exists() or big.stat().st_size != n * path.stat().st_size:
        data = path.read_bytes()
        with open(big, "wb") as fh:
            for _ in range(n):
                fh.write(data)
    return big


def bench(path: Path, with_decode: bool = True, fast: bool = False) -> None:
    size = path.stat().st_size / 1e6
    print(f"\n{path.name}: {size:.0f} MB")
    res = {"reader": run_phase("reader", path), "replay": run_phase("replay", path)}
    if fast:
        res["replay-fast"] = run_phase("replay-fast", path)
    if with_decode:
        res["decode"] = run_phase("decode", path)
    imu = res["replay"]["imu"]
    for name, label in (
        ("decode", "pymavlink decode-only"),
        ("reader", "mav-ahrs reader only"),
        ("replay", "replay (numpy kernels)"),
        ("replay-fast", "replay --fast (numba)"),
    ):
        if name not in res:
            continue
        r = res[name]
        reader = f" + reader process {r['reader_rss_mb']:.0f} MB" if r.get("reader_rss_mb") else ""
        print(
            f"  {label:24s} {r['s']:8.1f} s  {imu / r['s']:9.0f} IMU samples/s  "
            f"peak RSS {r['rss_mb']:7.0f} MB{reader}"
        )
    if with_decode:
        for name, label in (("replay", "replay"), ("replay-fast", "replay --fast")):
            if name in res:
                ratio = res["decode"]["s"] / res[name]["s"]
                print(f"  ratio {label} / decode-only throughput: {ratio:.2f} (target >= 1.0, issue 13)")


def _have_numba() -> bool:
    import importlib.util

    return importlib.util.find_spec("numba") is not None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phase", choices=sorted(PHASES), help="one pass alone (replay-fast: with numba)")
    ap.add_argument("path", nargs="?")
    ap.add_argument("--log", type=Path, help="benchmark this log instead of the SITL one")
    ap.add_argument("--repeat", type=int, default=0, help="also a file of N copies of the log (RSS vs size)")
    a = ap.parse_args()
    if a.phase:
        print(json.dumps(PHASES[a.phase](a.path)))
        return 0
    path = a.log or ROOT / "out" / "bench" / "long.tlog"
    if a.log is None and not path.exists():
        make_long_tlog(path)
    is_tlog = path.suffix.lower() == ".tlog"
    fast = _have_numba()
    if not fast:
        print("(numba not installed: no replay --fast pass; pip install -e '.[fast]')")
    bench(path, with_decode=is_tlog, fast=fast)
    if a.repeat > 1:
        bench(repeated(path, a.repeat), with_decode=is_tlog, fast=fast)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
