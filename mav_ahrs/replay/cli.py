"""``mav-ahrs replay LOG [LOG...]``: recorded logs through the live estimator, with a report."""

from __future__ import annotations

import argparse
import math
import os
import stat
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from mav_ahrs.replay.fleet import LogSummary, Settings, format_fleet, replay_to_dir, run_fleet, write_fleet


def _window(text: str) -> tuple[float, float]:
    a, sep, b = text.partition(":")
    try:
        lo, hi = float(a or 0.0), float(b) if b else float("inf")
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END seconds, got {text!r}") from None
    if not sep or hi <= lo:
        raise argparse.ArgumentTypeError(f"expected START:END seconds with END > START, got {text!r}")
    return lo, hi


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mav-ahrs replay",
        description="Replay .tlog / DataFlash .bin / PX4 .ulg logs through the estimator and compare it "
        "with the autopilot's own solution (and SITL truth where present).",
    )
    p.add_argument("logs", nargs="+", help="log files (.tlog, .bin, .ulg: recognised by content)")
    p.add_argument("--out", type=Path, default=Path("out/replay"), help="output folder (default out/replay)")
    p.add_argument("--no-plots", action="store_true", help="CSV, summary and HTML only")
    p.add_argument(
        "--tlog-out",
        action="store_true",
        help="also write with_estimate.tlog: the log's stream plus our messages",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument(
        "--fast", action="store_true",
        help="compiled filter kernels (numba, pip install mav-ahrs[fast]) on logs long enough to pay back "
        "their load time",
    )  # fmt: skip
    p.add_argument("--jobs", type=int, default=1, help="replay N logs at once on local processes")
    p.add_argument(
        "--dask", metavar="ADDRESS", help="run on a Dask distributed scheduler, e.g. tcp://host:8786"
    )
    p.add_argument(
        "--realtime", action="store_true", help="re-broadcast the log and our estimate on UDP, paced"
    )
    p.add_argument(
        "--udp", default="127.0.0.1:14550", help="--realtime destination HOST:PORT (default 127.0.0.1:14550)"
    )
    p.add_argument("--speed", type=float, default=1.0, help="--realtime pace, x real time (default 1)")
    p.add_argument(
        "--rate", type=float, default=50.0, help="solution recording rate Hz; 0 = every IMU sample"
    )
    p.add_argument("--window", type=_window, help="metrics over START:END s from the first IMU sample")
    p.add_argument(
        "--imu",
        help="IMU stream by label, e.g. IMU[1], or a blend of a .bin's, IMU[0]+IMU[1] (default: instance 0, "
        "or the blend of a .bin's IMUs sampled together)",
    )
    p.add_argument("--mag", help="magnetometer stream by label, e.g. MAG[1]")
    p.add_argument("--baro", help="barometer stream by label, e.g. BARO[1]")
    p.add_argument(
        "--calibration", metavar="FILE", help="apply a calibration file to the samples as the service does"
    )
    p.add_argument("--min-imu-rate", type=float, default=20.0, help="sparse-input threshold, Hz (default 20)")
    p.add_argument(
        "--compare", metavar="NAMES",
        help="also run open filters on the same samples, beside ours in the tables and plots: vqf,fusion "
        "(pip install mav-ahrs[bench])",
    )  # fmt: skip
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="estimator.KEY=VALUE or ingest.KEY=VALUE override (TOML value; repeatable)",
    )  # fmt: skip
    return p


def _progress(name: str, plots: bool) -> Callable[[float], None]:
    """The bar on a terminal, then a line while the report (and plots) are written."""
    last = [0.0]

    def show(frac: float) -> None:
        now = time.monotonic()
        if frac < 1.0 and now - last[0] < 0.5:
            return
        last[0] = now
        bar = "#" * int(frac * 30)
        print(
            f"\r{name[:40]:40s} [{bar:30s}] {frac:4.0%}",
            end="\n" if frac >= 1.0 else "",
            file=sys.stderr,
            flush=True,
        )
        if frac >= 1.0:
            print(f"writing the report{' and plots' if plots else ''}", file=sys.stderr, flush=True)

    return show


PIPE_STEP = 0.1  # a progress line per 10 % of the log...
PIPE_EVERY_S = 10.0  # ...or per 10 s, whichever comes first


def pipe_progress(
    name: str, plots: bool, out: TextIO | None = None, clock: Callable[[], float] = time.monotonic
) -> Callable[[float], None]:
    """Progress for a pipe or a file (no bar): one plain line per 10 % or per 10 s, and one when the
    report (and plots) are being written, so a long replay is never silent."""
    start = clock()
    last = {"step": 0, "t": start}

    def show(frac: float) -> None:
        now = clock()
        step = int(frac / PIPE_STEP + 1e-9)
        if frac < 1.0 and step <= last["step"] and now - last["t"] < PIPE_EVERY_S:
            return
        last["step"], last["t"] = max(step, int(last["step"])), now
        tail = f"; writing the report{' and plots' if plots else ''}" if frac >= 1.0 else ""
        print(f"{name}: {frac:4.0%} replayed, {now - start:.0f} s{tail}", file=out or sys.stderr, flush=True)

    return show


def _fleet_progress(done: int, total: int, row: LogSummary) -> None:
    status = row.error if row.status == "error" else row.status
    print(f"[{done}/{total}] {Path(row.log).name}: {status}", file=sys.stderr, flush=True)


def _size_mb(path: str) -> str | None:
    """The file's size for the 'reading' line; None when it cannot be read (its one error line follows)."""
    try:
        return f"{os.path.getsize(path) / 1e6:.1f} MB"
    except OSError:
        return None


def _not_a_log_file(path: str) -> str | None:
    """Why ``path`` must not be opened (a FIFO or a device would block the reader forever), or None.

    A missing file is left to the replay, which reports it per log."""
    try:
        mode = os.stat(path).st_mode  # stat never blocks, even on a FIFO with no writer
    except OSError:
        return None
    if stat.S_ISREG(mode):
        return None
    kind = (
        "a directory" if stat.S_ISDIR(mode)
        else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
        else "a character device" if stat.S_ISCHR(mode)
        else "a block device" if stat.S_ISBLK(mode)
        else "a socket" if stat.S_ISSOCK(mode)
        else "not a regular file"
    )  # fmt: skip
    return f"{path}: is {kind}, not a log file; record the stream to a file first (e.g. a .tlog)"


EXIT_ERROR = 1  # a log could not be replayed (missing, unreadable, a missing extra): its one line on stderr
EXIT_USAGE = 2  # a bad option, or a path that is not a log file
EXIT_NO_SOLUTION = 3  # every log was read, but at least one gave NO SOLUTION (reason on stderr)


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 every log replayed with a solution, EXIT_ERROR if any log failed, else
    EXIT_NO_SOLUTION if any gave none, EXIT_USAGE for a bad option or a path that is not a file."""
    args = build_parser().parse_args(argv)
    for log in args.logs:
        why = _not_a_log_file(str(log))
        if why is not None:
            print(f"mav-ahrs replay: {why}", file=sys.stderr)
            return 2
    if not args.no_plots and not args.realtime:  # before minutes of replay, not after them
        from mav_ahrs.io.startup import MissingExtra, require

        try:
            require("matplotlib", "plot", "plotting the replay", "or replay with --no-plots")
        except MissingExtra as exc:
            print(f"mav-ahrs replay: {exc}", file=sys.stderr)
            return EXIT_ERROR
    from mav_ahrs.replay.compare import parse_compare

    try:
        compare = parse_compare(args.compare)
    except ValueError as exc:
        print(f"mav-ahrs replay: {exc}", file=sys.stderr)
        return 2
    settings = Settings(
        rate_hz=args.rate, min_imu_rate_hz=args.min_imu_rate, imu=args.imu, mag=args.mag, baro=args.baro,
        window_s=args.window, overrides=tuple(args.set), plots=not args.no_plots, tlog_out=args.tlog_out,
        calibration=args.calibration, compare=compare, kernels="auto" if args.fast else None,
    )  # fmt: skip
    if args.realtime:
        from mav_ahrs.replay.realtime import rebroadcast

        for log in args.logs:
            stats = rebroadcast(log, args.udp, args.speed, settings, quiet=args.quiet)
            if not args.quiet:
                print(stats)
        return 0
    paths = [str(p) for p in args.logs]
    single = len(paths) == 1 and args.dask is None
    if single:
        name = Path(paths[0]).name
        show: Callable[[float], None] | None = None
        if not args.quiet:
            tty = sys.stderr.isatty()
            show = _progress(name, not args.no_plots) if tty else pipe_progress(name, not args.no_plots)
            size = _size_mb(paths[0])
            if size is not None:
                print(f"{name}: reading ({size})", file=sys.stderr, flush=True)
        from mav_ahrs.replay.fleet import out_dirs

        rows = [replay_to_dir(paths[0], out_dirs(paths, args.out)[0], settings, show)]
    else:
        rows = run_fleet(
            paths, args.out, settings, jobs=args.jobs, dask=args.dask,
            on_done=None if args.quiet else _fleet_progress,
        )  # fmt: skip
    failed = no_solution = 0
    for r in rows:
        if r.status == "error":
            failed += 1
            print(f"mav-ahrs replay: {r.log}: {r.error}", file=sys.stderr)
            continue
        if r.status == "no solution":
            no_solution += 1
            rate = f", IMU at {r.imu_rate_hz:.1f} Hz" if math.isfinite(r.imu_rate_hz) else ""
            print(f"mav-ahrs replay: {r.log}: NO SOLUTION ({r.verdict}{rate})", file=sys.stderr)
        if not args.quiet:
            print(f"== {r.log}")
            print("\n".join(r.console))
            print()
    if not single:
        csv_path, html_path = write_fleet(rows, args.out)
        if not args.quiet:
            print(format_fleet(rows))
            print(f"\nfleet summary: {csv_path}, {html_path}")
    elif not args.quiet and rows[0].status != "error":
        from mav_ahrs.replay.fleet import out_dirs

        print(f"report: {Path(out_dirs(paths, args.out)[0] or '.') / 'report.html'}")
    return EXIT_ERROR if failed else EXIT_NO_SOLUTION if no_solution else 0


if __name__ == "__main__":
    raise SystemExit(main())
