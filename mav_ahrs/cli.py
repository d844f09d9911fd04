"""``mav-ahrs`` command line: demo, sitl, evaluate."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    if args_in and args_in[0] == "sitl":
        from sitl.cli import main as sitl_main

        return sitl_main(args_in[1:])
    parser = argparse.ArgumentParser(prog="mav-ahrs", description="Error-state Kalman AHRS for MAVLink")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the estimator live on the built-in SITL and print accuracy")
    demo.add_argument("--scenario", default="maneuver")
    demo.add_argument("--seed", type=int, default=1)
    demo.add_argument("--speed", type=float, default=20.0, help="x real time; 0 = as fast as possible")
    sub.add_parser("sitl", help="run the SITL feeder (see 'mav-ahrs sitl --help')")
    ev = sub.add_parser("evaluate", help="accuracy table over SITL scenarios (scripts/evaluate.py)")
    ev.add_argument("scenarios", nargs="*")
    ev.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(args_in)
    if args.command == "demo":
        from mav_ahrs.demo import run_demo

        run_demo(args.scenario, args.seed, args.speed)
        return 0
    if args.command == "evaluate":
        from mav_ahrs.demo import format_table
        from mav_ahrs.evaluation import evaluate
        from sitl import scenario_names

        rows = []
        for name in args.scenarios or scenario_names():
            rows.append(evaluate(name, seed=args.seed)[0])
        print(format_table(rows))
        return 0
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
