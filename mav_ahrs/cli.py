"""``mav-ahrs`` command line: demo, sitl, evaluate, run, replay, faults."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    if args_in and args_in[0] == "sitl":
        from sitl.cli import main as sitl_main

        return sitl_main(args_in[1:])
    if args_in and args_in[0] == "replay":
        from mav_ahrs.replay.cli import main as replay_main

        return replay_main(args_in[1:])
    if args_in and args_in[0] == "calibrate":
        from mav_ahrs.calibration.cli import main as cal_main

        return cal_main(args_in[1:])
    if args_in and args_in[0] == "faults":
        return _faults(args_in[1:])
    parser = _parser()
    args = parser.parse_args(args_in)
    if args.command == "run":
        return _run_service(args)
    if args.command == "demo":
        from mav_ahrs.demo.run import run_demo

        if not args.speed > 0:
            parser.error("demo --speed must be > 0 (the feeder paces real UDP; e.g. --speed 50 to hurry)")
        try:
            run_demo(args.scenario, args.seed, args.speed, duration_s=args.duration)
        except (ValueError, KeyError) as exc:
            print(f"mav-ahrs demo: {exc.args[0] if exc.args else exc}", file=sys.stderr)
            return 2
        return 0
    if args.command == "evaluate":
        from mav_ahrs.replay.sitl_eval import evaluate, format_table
        from sitl import scenario_names

        rows = []
        from mav_ahrs.replay.sitl_eval import CALIBRATION_SCENARIOS

        for name in args.scenarios or [n for n in scenario_names() if n not in CALIBRATION_SCENARIOS]:
            rows.append(evaluate(name, seed=args.seed)[0])
        print(format_table(rows))
        return 0
    return 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mav-ahrs", description="Error-state Kalman AHRS for MAVLink")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo", help="SITL feeder -> UDP -> the AHRS service, with a live view; accuracy table at the end"
    )
    demo.add_argument("--scenario", default="maneuver")
    demo.add_argument("--seed", type=int, default=1)
    demo.add_argument("--speed", type=float, default=1.0, help="x real time (default 1; must be > 0)")
    demo.add_argument("--duration", type=float, help="seconds of flight (default: the scenario's)")
    sub.add_parser("sitl", help="run the SITL feeder (see 'mav-ahrs sitl --help')")
    sub.add_parser("replay", help="replay .tlog / .bin / .ulg logs through the estimator (docs/replay.md)")
    sub.add_parser("calibrate", help="mag / accel / thermal / gyro calibration (see docs/calibration.md)")
    sub.add_parser("faults", help="query the built-in-test fault log (see docs/bit.md)")
    _add_run_arguments(
        sub.add_parser("run", help="run the AHRS service: autopilot MAVLink in, attitude/altitude out")
    )
    ev = sub.add_parser("evaluate", help="accuracy table over SITL scenarios (scripts/evaluate.py)")
    ev.add_argument("scenarios", nargs="*")
    ev.add_argument("--seed", type=int, default=1)
    return parser


def _add_run_arguments(run: argparse.ArgumentParser) -> None:
    run.add_argument("--config", help="TOML config file")
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config key, e.g. rates.attitude_hz=25 (repeatable)",
    )
    run.add_argument(
        "--input",
        "--master",  # MAVProxy's name for it
        dest="input",
        help="autopilot link (alias --master): udpin:0.0.0.0:14551 (the default), udpout:H:P, tcp:H:P, "
        "tcpin:H:P, /dev/ttyACM0,921600",
    )
    run.add_argument(
        "--out", action="append", help="ground-station endpoint, e.g. udpout:127.0.0.1:14550 (repeatable)"
    )
    run.add_argument("--mqtt", help="mqtt://HOST:PORT/prefix")
    run.add_argument(
        "--print-config", action="store_true", help="print the effective config as TOML and exit"
    )
    run.add_argument(
        "--factory", action="store_true", help="ask for factory mode at power-on (needs factory_key_hex)"
    )
    run.add_argument("--calibration", metavar="FILE", help="calibration store to apply (docs/calibration.md)")
    run.add_argument(
        "--require-calibration",
        action="store_true",
        help="refuse to start if the calibration file is missing or refused",
    )
    run.add_argument(
        "--record", metavar="FILE", help="factory mode only: write every received frame to this .tlog"
    )
    run.add_argument(
        "-v", "--verbose", action="store_true", help="debug logging; a start-up error shows its traceback"
    )


def _run_service(args: argparse.Namespace) -> int:
    import json
    import logging

    from mav_ahrs.config import ConfigError, config_to_toml, load_config

    overrides = list(args.set)
    for item in overrides:
        name = item.partition("=")[0].strip()
        if name in ("factory_key_hex", "mqtt.password"):
            fix = (
                "use factory_key_file (mode 0600) or $MAV_AHRS_FACTORY_KEY"
                if name == "factory_key_hex"
                else "put it in a mode-0600 config file"
            )
            print(
                f"mav-ahrs: warning: --set {name}=... is visible to every local user "
                f"(ps, /proc/PID/cmdline); {fix}",
                file=sys.stderr,
            )
    if args.input is not None:
        overrides.append(f"input={json.dumps(args.input)}")
    if args.out is not None:
        overrides.append(f"outputs={json.dumps(args.out)}")
    if args.mqtt is not None:
        overrides.append(f"mqtt.url={json.dumps(args.mqtt)}")
    if args.factory:
        overrides.append("factory=true")
    if args.calibration is not None:
        overrides.append(f"calibration_file={json.dumps(args.calibration)}")
    if args.require_calibration:
        overrides.append("calibration_required=true")
    if args.record is not None:
        overrides.append(f"record_tlog={json.dumps(args.record)}")
    try:
        cfg = load_config(args.config, overrides)
    except (ConfigError, OSError) as exc:
        _traceback_if(args.verbose)
        print(f"mav-ahrs: config error: {_one_line(exc)}", file=sys.stderr)
        return 2
    if args.print_config:
        print(config_to_toml(cfg), end="")
        return 0
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from mav_ahrs.calibration.store import CalibrationError
    from mav_ahrs.config import StartupError
    from mav_ahrs.service import event_loop, run_service

    try:
        event_loop.run(run_service(cfg), cfg.event_loop)
    except CalibrationError as exc:  # calibration_required: one line, no traceback
        _traceback_if(args.verbose)
        print(f"mav-ahrs: calibration required, refusing to start ({exc.reason}): {exc}", file=sys.stderr)
        return 2
    except StartupError as exc:  # an endpoint or file the config names: one line, no traceback
        _traceback_if(args.verbose)
        print(f"mav-ahrs: cannot start: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return 0


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _traceback_if(verbose: bool) -> None:
    """With -v the traceback too (for a bug report); without it the one line is the whole story."""
    if verbose:
        import traceback

        traceback.print_exc()


def _faults(argv: list[str]) -> int:
    """``mav-ahrs faults [--db PATH] [--since ISO|SECONDS] [--name N] [--limit N] [--json] [--export F]``."""
    from mav_ahrs.config import FaultsConfig
    from mav_ahrs.health.faultlog import FaultLog, parse_since, rows_to_csv, rows_to_json

    p = argparse.ArgumentParser(prog="mav-ahrs faults", description="query the built-in-test fault log")
    p.add_argument("--db", default=FaultsConfig().db, help="fault-log database (default %(default)s)")
    p.add_argument("--since", help="seconds before now, or an ISO 8601 time (naive = UTC)")
    p.add_argument("--name", help="only this fault")
    p.add_argument("--limit", type=int, help="only the newest N events")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--export", metavar="CSV", help="also write the events to this CSV file")
    a = p.parse_args(argv)
    try:
        since = parse_since(a.since) if a.since else None
        with FaultLog(a.db, readonly=True) as flog:
            rows = flog.query(since, a.name, a.limit)
    except (ValueError, OSError) as exc:
        print(f"mav-ahrs faults: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - sqlite3.DatabaseError: not a fault log
        print(f"mav-ahrs faults: {a.db}: {exc}", file=sys.stderr)
        return 2
    if a.export:
        with open(a.export, "w", newline="") as fh:
            rows_to_csv(rows, fh)
    if a.json:
        print(rows_to_json(rows))
        return 0
    for r in rows:
        t = "-" if r["t_s"] is None else f"{r['t_s']:.3f}"
        print(
            f"{r['wall_iso']}  t={t:>10}  {r['event']:<10} sev={r['severity']}  {r['name']:<22}"
            f" n={r['count']}"
        )
    print(f"{len(rows)} event(s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
