"""Command line: ``python -m sitl`` / ``mav-ahrs sitl``.

Examples::

    python -m sitl --list
    python -m sitl --scenario maneuver --udp 127.0.0.1:14551 --speed 1
    python -m sitl --scenario fixedwing --seed 3 --tlog out/fw.tlog --truth out/fw_truth.csv --speed 0
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .mavlink_out import DEFAULT_MESSAGES, MESSAGE_CHOICES, Impairments, Packet, encode_run, parse_messages
from .runner import TlogWriter, UdpSender, deliver, parse_hostport, write_truth_csv
from .scenario import load_scenario, scenario_names
from .simulation import simulate

DEFAULT_UDP_PORT = 14551
"""Where ``mav-ahrs run`` listens by default (its ``input``), so that the two work with no options;
ground stations listen on 14550."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl",
        description="mav-ahrs built-in SITL: simulated MEMS IMU/mag/baro streamed as MAVLink 2.",
    )
    p.add_argument("--list", action="store_true", help="list the built-in scenarios and exit")
    p.add_argument(
        "--scenario", default="maneuver", help="built-in name or path to a .toml (default maneuver)"
    )
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    p.add_argument(
        "--imu-rate",
        type=float,
        default=None,
        help="IMU rate Hz, 50-1000 (default: the scenario's, else 200)",
    )
    p.add_argument(
        "--mag-rate",
        type=float,
        default=None,
        help="magnetometer rate Hz, 10-100 (default: scenario's, else 50)",
    )
    p.add_argument(
        "--baro-rate",
        type=float,
        default=None,
        help="barometer rate Hz, 10-50 (default: scenario's, else 25)",
    )
    p.add_argument(
        "--udp",
        metavar="HOST:PORT",
        help="send MAVLink over UDP (default 127.0.0.1:14551, where mav-ahrs run listens, if no --tlog)",
    )
    p.add_argument("--tlog", type=Path, help="write a .tlog (8-byte BE usec timestamp + packet per record)")
    p.add_argument("--truth", type=Path, help="truth CSV path (default: beside --tlog as NAME.truth.csv)")
    p.add_argument("--speed", type=float, default=1.0, help="x real time for UDP; 0 = as fast as possible")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--compid", type=int, default=1, help="MAVLink component id (default 1)")
    p.add_argument(
        "--messages",
        default=None,
        help=f"comma list of {', '.join(MESSAGE_CHOICES)} (default {','.join(DEFAULT_MESSAGES)} plus "
        "the GNSS, airspeed and battery messages of scenarios that model them; HEARTBEAT is always sent)",
    )
    p.add_argument("--jitter-ms", type=float, default=0.0, help="timestamp and send-time jitter, ms")
    p.add_argument("--drop-prob", type=float, default=0.0, help="probability a packet is dropped")
    p.add_argument("--dup-prob", type=float, default=0.0, help="probability a packet is duplicated")
    p.add_argument("--quiet", action="store_true", help="no summary on stderr")
    return p


def _check_ranges(p: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    for name, val, lo, hi in (
        ("--imu-rate", a.imu_rate, 50.0, 1000.0),
        ("--mag-rate", a.mag_rate, 10.0, 100.0),
        ("--baro-rate", a.baro_rate, 10.0, 50.0),
    ):
        if val is not None and not lo <= val <= hi:
            p.error(f"{name} must be in [{lo:g}, {hi:g}] Hz")
    for name, val in (("--drop-prob", a.drop_prob), ("--dup-prob", a.dup_prob)):
        if not 0.0 <= val <= 1.0:
            p.error(f"{name} must be in [0, 1]")
    if a.speed < 0 or a.jitter_ms < 0:
        p.error("--speed and --jitter-ms must be >= 0")
    if not (0 < a.sysid < 256 and 0 <= a.compid < 256):
        p.error("--sysid must be 1-255 and --compid 0-255")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    if a.list:
        for name in scenario_names():
            sc = load_scenario(name)
            print(f"{name:12s} {sc.duration_s:7.0f} s  {sc.vehicle:10s} {sc.description}")
        return 0
    _check_ranges(parser, a)
    try:
        messages = parse_messages(a.messages) if a.messages is not None else None
        udp = parse_hostport(a.udp) if a.udp else None
        run = simulate(a.scenario, a.seed, a.imu_rate, a.mag_rate, a.baro_rate, a.duration)
    except (ValueError, KeyError) as e:
        parser.error(str(e))
    if udp is None and a.tlog is None:
        udp = ("127.0.0.1", DEFAULT_UDP_PORT)
    truth_path = a.truth
    if truth_path is None and a.tlog is not None:
        truth_path = a.tlog.with_name(a.tlog.stem + ".truth.csv")
    if truth_path is not None:
        truth_path.parent.mkdir(parents=True, exist_ok=True)
        write_truth_csv(run, truth_path)

    imp = Impairments(a.jitter_ms, a.drop_prob, a.dup_prob)
    packets = encode_run(run, messages, a.sysid, a.compid, imp)
    sinks: list[Callable[[Packet], None]] = []
    fh = None
    sender = None
    if a.tlog is not None:
        a.tlog.parent.mkdir(parents=True, exist_ok=True)
        fh = open(a.tlog, "wb")  # noqa: SIM115 (closed in the finally below)
        sinks.append(TlogWriter(fh))
    if udp is not None:
        sender = UdpSender(udp[0], udp[1], a.speed)
        sinks.append(sender)
    t0 = time.monotonic()
    try:
        n = deliver(packets, sinks)
    except KeyboardInterrupt:
        n = -1
    finally:
        if fh is not None:
            fh.close()
        if sender is not None:
            sender.close()
    if not a.quiet:
        dest = ", ".join(
            s for s in (f"tlog {a.tlog}" if a.tlog else "", f"udp {udp[0]}:{udp[1]}" if udp else "") if s
        )
        print(
            f"sitl: {run.scenario} seed {run.seed}: {run.duration_s:.1f} s simulated, "
            f"{n if n >= 0 else 'interrupted;'} packets -> {dest}"
            f"{f', truth {truth_path}' if truth_path else ''} in {time.monotonic() - t0:.1f} s",
            file=sys.stderr,
        )
    return 0 if n >= 0 else 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
