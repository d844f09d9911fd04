#!/usr/bin/env python3
"""A hash of every replayed solution, per log: the check that a refactor changed no figure.

    .venv/bin/python scripts/fingerprint.py            # the ArduPilot SITL logs (with and without
                                                        # GNSS) and the real logs, one line each
    .venv/bin/python scripts/fingerprint.py --quick    # cruise and the Pixhawk .bin only

Run it before and after a change that should not alter behaviour and diff the output: a single
differing bit anywhere in the recorded solution (attitude, sigma, altitude, biases, flags, test
ratios) changes that log's hash. Figures are printed beside the hash so that a change can be sized.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mav_ahrs.replay.ardupilot import NO_GNSS_SET, ardupilot_log  # noqa: E402
from mav_ahrs.replay.engine import ReplayOptions, replay_log  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real"


def _hash(sol: object) -> str:
    h = hashlib.sha256()
    for name in (
        "t_s", "quat_wxyz", "euler_rad", "altitude_amsl_m", "altitude_relative_m", "climb_rate_m_s",
        "sigma_rpy_rad", "sigma_altitude_m", "gyro_bias_rad_s", "flags", "test_ratio", "fused",
    ):
        a = np.ascontiguousarray(getattr(sol, name))
        h.update(name.encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="cruise and the Pixhawk .bin only")
    args = ap.parse_args()
    jobs: list[tuple[str, Path, tuple[str, ...]]] = []
    names = ("cruise",) if args.quick else ("cruise", "compass", "vibe", "plane")
    for n in names:
        p = ardupilot_log(n)
        jobs.append((n, p, ()))
        if not args.quick:
            jobs.append((f"{n} no-GNSS", p, (NO_GNSS_SET,)))
    reals = ["pixhawk_copter33_log171.bin"] if args.quick else sorted(x.name for x in REAL.iterdir())
    for r in reals:
        if (REAL / r).suffix.lower() in (".bin", ".tlog", ".ulg"):
            jobs.append((r, REAL / r, ()))
    for label, path, overrides in jobs:
        res = replay_log(path, ReplayOptions(overrides=overrides, kernels="numpy", background=False))
        sol = res.solution
        yaw = np.degrees(sol.euler_rad[:, 2]) if len(sol.t_s) else np.zeros(1)
        print(f"{label:34s} {_hash(sol)}  n={len(sol.t_s):6d} yaw_end={yaw[-1]:9.4f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
