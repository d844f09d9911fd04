#!/usr/bin/env python3
"""Accuracy table: every SITL scenario through the estimator, offline, plus the paper's pure-SINS baseline.

Prints one row per scenario (roll/pitch and heading RMSE and max, altitude RMSE beside the plain ISA
conversion of the same pressures, climb-rate RMSE, time to a valid solution, final gyro-bias error,
2-sigma consistency), then the targets beside the measured figures. Usage: scripts/evaluate.py
[SCENARIO ...] [--seed N] [--jobs N] [--json PATH]

``--ardupilot [LOG ...]``: instead, ArduPilot SITL's development tlogs (../shared/data/ardupilot-sitl:
cruise, compass, vibe, plane) through ``mav-ahrs replay`` with default options (plus every ``--set``),
scored against SIM_STATE over the armed segment, beside EKF3's ATTITUDE (and ``--compare vqf,fusion``);
then issue 11's targets. Definitions: mav_ahrs/replay/truth.py.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor

from mav_ahrs.replay.sitl_eval import CALIBRATION_SCENARIOS, TARGETS, Metrics, evaluate, format_table
from sitl import scenario_names


def _one(job: tuple[str, int, bool]) -> Metrics:
    name, seed, pure = job
    return evaluate(name, seed=seed, pure_sins=pure)[0]


def _ardupilot_one(job: tuple[str, tuple[str, ...], str, tuple[str, ...]]) -> list[object]:
    from mav_ahrs.replay.ardupilot import evaluate_ardupilot

    name, sets, label, compare = job
    return evaluate_ardupilot(name, sets, label, compare)


def ardupilot(args: argparse.Namespace) -> int:
    import time

    from mav_ahrs.replay.ardupilot import (
        ARDUPILOT_LOGS,
        NO_GNSS_LABEL,
        NO_GNSS_SET,
        ardupilot_log,
        ardupilot_target_lines,
        format_ardupilot_table,
    )

    names = args.scenarios or list(ARDUPILOT_LOGS)
    unknown = [n for n in names if n not in ARDUPILOT_LOGS]
    if unknown:
        raise SystemExit(f"unknown ArduPilot log(s) {unknown}; have {', '.join(ARDUPILOT_LOGS)}")
    compare = tuple(c.strip() for c in args.compare.split(",") if c.strip()) if args.compare else ()
    t0 = time.perf_counter()
    for n in names:  # decompress once, here, not in four racing workers
        ardupilot_log(n)
    jobs = [(n, tuple(args.set), args.label, compare) for n in names]
    if not args.set:  # issue 11's tilt and heading targets are for the GNSS aid switched off
        jobs += [(n, (NO_GNSS_SET,), NO_GNSS_LABEL, ()) for n in names]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        groups = list(pool.map(_ardupilot_one, jobs))
    # One EKF3 row per log: the no-GNSS pass scores the same ATTITUDE again, so only ours is kept.
    rows = [r for job, g in zip(jobs, groups, strict=True) for r in (g[:1] if job[2] == NO_GNSS_LABEL else g)]
    sets = " ".join(f"--set {s}" for s in args.set)
    sets = sets or f"default options; '{NO_GNSS_LABEL}' rows: --set {NO_GNSS_SET}"
    print(f"ArduPilot SITL logs vs SIM_STATE, armed segment ({sets}; {time.perf_counter() - t0:.0f} s wall)")
    print(format_ardupilot_table(rows))  # type: ignore[arg-type]
    print(
        "total: angle of q_est^-1 q_truth; tilt: angle between body down axes; roll/pitch/yaw: Euler "
        "differences; yaw60: yaw after 60 s armed; 2σ: share |e| < 2 sigma; NEES: mean e'P^-1 e "
        "(diag sigma, consistent = 3); hdgV: share HEADING_VALID; alt/ISA: baro-inertial / plain ISA "
        "altitude RMSE, mean error over the 5 s before arming removed; AMSL: altitude_amsl (datumed on "
        "the GNSS altitude) RMSE, nothing removed"
    )
    print("\ntargets (issue 11):")
    print("\n".join(ardupilot_target_lines(rows)))  # type: ignore[arg-type]
    for r in rows:
        for note in getattr(r, "notes", []):
            print(f"note: {r.log} {r.estimator}: {note}")  # type: ignore[attr-defined]
    if args.json:
        with open(args.json, "w") as f:
            json.dump([r.as_dict() for r in rows], f, indent=1)  # type: ignore[attr-defined]
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", help="default: all (with --ardupilot: the log names)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", help="also write the rows as JSON")
    parser.add_argument("--ardupilot", action="store_true", help="the ArduPilot SITL tlogs vs SIM_STATE")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="--ardupilot: estimator.KEY=VALUE / ingest.KEY=VALUE for every run (repeatable)",
    )  # fmt: skip
    parser.add_argument("--label", default="", help="--ardupilot: a label for this run's rows")
    parser.add_argument("--compare", default="", help="--ardupilot: peer filters too, e.g. vqf,fusion")
    args = parser.parse_args()
    if args.ardupilot:
        return ardupilot(args)
    names = args.scenarios or [n for n in scenario_names() if n not in CALIBRATION_SCENARIOS]
    jobs = [(n, args.seed, False) for n in names] + [("maneuver", args.seed, True)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(_one, jobs))
    print(format_table(rows))
    by = {(m.scenario, m.label): m for m in rows}
    print("\ntargets (default MEMS error levels):")
    checks = []
    for scenario, bound in TARGETS["roll_pitch_rmse_deg"].items():
        checks.append(
            (f"roll/pitch RMSE {scenario}", "deg", by.get((scenario, "aided")), "roll_pitch_rmse_deg", bound)
        )
    for scenario, bound in TARGETS["heading_rmse_deg"].items():
        checks.append(
            (f"heading RMSE {scenario}", "deg", by.get((scenario, "aided")), "heading_rmse_deg", bound)
        )
    for scenario, bound in TARGETS["heading_max_deg"].items():
        checks.append(
            (f"heading max {scenario}", "deg", by.get((scenario, "aided")), "heading_max_deg", bound)
        )
    for scenario, bound in TARGETS["amsl_rmse_m"].items():
        row = by.get((scenario, "aided"))
        checks.append((f"AMSL altitude RMSE {scenario}", "m", row, "amsl_rmse_m", bound))
    aided = [m for m in rows if m.label == "aided"]
    worst_alt = max(aided, key=lambda m: m.altitude_rmse_m)
    checks.append(
        (
            f"altitude RMSE (worst: {worst_alt.scenario})",
            "m",
            worst_alt,
            "altitude_rmse_m",
            TARGETS["altitude_rmse_m"],
        )
    )
    worst_valid = max(aided, key=lambda m: m.time_to_valid_s)
    checks.append(
        (
            f"time to valid (worst: {worst_valid.scenario})",
            "s",
            worst_valid,
            "time_to_valid_s",
            TARGETS["time_to_valid_s"],
        )
    )
    for label, unit, m, field, bound in checks:
        if m is None:
            continue
        value = getattr(m, field)
        verdict = "met" if value <= bound else "NOT met"
        if field == "altitude_rmse_m":  # the simulated baro's own drift bounds what any fusion reaches
            verdict += f" (its plain ISA conversion: {m.isa_altitude_rmse_m:.2f} m)"
        print(f"  {label:<42} {value:8.2f} {unit:<4} target <= {bound:<5} {verdict}")
    worst_cons = min(aided, key=lambda m: m.consistency_2sigma)
    bound = TARGETS["consistency_2sigma"]
    value = worst_cons.consistency_2sigma
    print(
        f"  {'2-sigma consistency (worst: ' + worst_cons.scenario + ')':<42} {value:8.2f} {'frac':<4} "
        f"target >= {bound:<5} {'met' if value >= bound else 'NOT met'}"
    )
    mean_cons = sum(m.consistency_2sigma for m in aided) / len(aided)
    print(f"  {'2-sigma consistency (mean over scenarios)':<42} {mean_cons:8.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([m.as_dict() for m in rows], f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
