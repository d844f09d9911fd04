"""The demo, over real UDP: the SITL feeder (a subprocess, ``python -m sitl`` = ``mav-ahrs sitl``) flies a
scenario and streams it as an autopilot would; the AHRS service (:class:`mav_ahrs.service.Service`, in
this process) listens on a free loopback port, fuses, and sends its MAVLink outputs to a ground-station
socket on another free port. A live view (``mav_ahrs.demo.live``) shows the solution against the SITL truth,
the health flags and the message rates; the accuracy table ends it (also on Ctrl-C)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
import sys
import time
from typing import TYPE_CHECKING, Any, TextIO

from mav_ahrs.replay.sitl_eval import SCENARIO_PARAMS, Metrics, format_table

if TYPE_CHECKING:  # the live view is imported when the demo runs
    from mav_ahrs.demo.live import OutputLog

PLAIN_LINE_EVERY_S = 5.0  # flight time between two lines of the plain (non-terminal) log
REFRESH_S = 0.25  # the live view's refresh period (4 Hz)
DRAIN_S = 0.5  # after the feeder ends: this long without a new output ends the run
# Counters that only count throughput (the rate table shows that): the live view lists the others.
_THROUGHPUT = frozenset(
    (
        "rx_messages",
        "tx_messages",
        "statustext",
        "filter_steps",
        "imu",
        "mag",
        "baro",
        "imu_accepted",
        "mag_accepted",
        "baro_accepted",
    )
)


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class _GcsCounter(asyncio.DatagramProtocol):
    """The ground-station end: counts what arrives by message type (header only, no full decode)."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

        self._map = mavlink2.mavlink_map
        self.counts: dict[str, int] = {}

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if len(data) >= 10 and data[0] == 0xFD:
            msg_id = data[7] | data[8] << 8 | data[9] << 16
        elif len(data) >= 6 and data[0] == 0xFE:
            msg_id = data[5]
        else:
            msg_id = -1
        cls = self._map.get(msg_id)
        name = cls.msgname if cls is not None else "unknown"
        self.counts[name] = self.counts.get(name, 0) + 1


def service_overrides(run: Any, port_in: int, port_out: int) -> list[str]:
    """The `mav-ahrs run --set` list a user would give for this SITL run's site and vehicle."""
    site = run.site
    sets = [
        f"input={json.dumps(f'udpin:127.0.0.1:{port_in}')}",
        f"outputs={json.dumps([f'udpout:127.0.0.1:{port_out}'])}",
        f"estimator.latitude_deg={site.latitude_deg!r}",
        f"estimator.longitude_deg={site.longitude_deg!r}",
        f"estimator.altitude_m={site.altitude_m!r}",
        "estimator.decimal_year=2026.5",
    ]
    sets += [f"estimator.{k}={v!r}" for k, v in SCENARIO_PARAMS.get(run.scenario, {}).items()]
    return sets


def service_status_line(service: Any) -> str:
    """Mode, calibration and active built-in-test faults: what the HEARTBEAT, SYS_STATUS and MQTT say."""
    cal = service.calibration_state
    cal_text = "calibrated" if cal.ok else f"uncalibrated ({cal.reason})"
    faults = [f["name"] for f in service.bit.active_summary()]
    return f"mode {service.modes.mode.label} · {cal_text} · faults: {', '.join(faults) or 'none'}"


def run_demo(
    scenario: str = "maneuver",
    seed: int = 1,
    speed: float = 1.0,
    out: TextIO = sys.stdout,
    duration_s: float | None = None,
    *,
    live: bool | None = None,
) -> Metrics | None:
    """Fly ``scenario`` at ``speed`` x real time through the service over UDP; print the live view to
    ``out`` (rich on a terminal, plain lines otherwise, or as ``live`` says), then the accuracy table.

    Returns the metrics of the outputs received (None if there were none, e.g. Ctrl-C at once).
    """
    if not speed > 0:
        raise ValueError("speed must be > 0: the feeder paces real UDP (use e.g. --speed 50 to hurry)")
    from sitl import simulate

    run = simulate(scenario, seed=seed, duration_s=duration_s)  # the truth; the feeder flies the same
    use_rich = out.isatty() if live is None else live
    from mav_ahrs.service import event_loop

    return event_loop.run(_demo(run, scenario, speed, out, use_rich, duration_s))


async def _demo(
    run: Any, scenario: str, speed: float, out: TextIO, use_rich: bool, duration_s: float | None
) -> Metrics | None:
    from mav_ahrs.config import load_config
    from mav_ahrs.demo.live import OutputLog, Truth
    from mav_ahrs.service import Service

    loop = asyncio.get_running_loop()
    gcs_transport, gcs = await loop.create_datagram_endpoint(_GcsCounter, local_addr=("127.0.0.1", 0))
    port_out = int(gcs_transport.get_extra_info("sockname")[1])
    port_in = free_udp_port()
    cfg = load_config(None, service_overrides(run, port_in, port_out))
    log = OutputLog(Truth.from_run(run))
    service = Service(cfg, on_output=log)
    feeder_cmd = [
        sys.executable, "-m", "sitl", "--scenario", scenario, "--seed", str(run.seed),
        "--udp", f"127.0.0.1:{port_in}", "--speed", f"{speed:g}", "--quiet",
    ]  # fmt: skip
    if duration_s is not None:
        feeder_cmd += ["--duration", repr(float(duration_s))]
    route = f"SITL feeder -> udp 127.0.0.1:{port_in} -> service -> udp :{port_out} -> GCS socket"
    view = _live_view(run, speed, route, log, service, gcs)
    out.write(
        f"mav-ahrs demo: SITL scenario '{run.scenario}' (seed {run.seed}, {run.duration_s:.0f} s at "
        f"{speed:g}x) over loopback UDP, site {run.site.latitude_deg:.4f}, {run.site.longitude_deg:.4f}\n"
        f"feeder : python {' '.join(feeder_cmd[1:])}\n"
        f"service: {cfg.input} -> {', '.join(cfg.outputs)}\n"
    )
    if not use_rich:
        out.write("live: estimate (error vs truth), messages/s in and out of the service, [health flags]\n")
    out.flush()

    interrupted = asyncio.Event()
    stop_service = asyncio.Event()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, interrupted.set)
            installed.append(sig)

    service_task = asyncio.create_task(service.run(stop_service), name="service")
    feeder: asyncio.subprocess.Process | None = None
    live_cm: Any = None
    t0 = time.monotonic()
    try:
        await asyncio.sleep(0.2)  # the service binds its port
        if service_task.done():
            service_task.result()  # raises what stopped it (e.g. the port was taken)
        feeder = await asyncio.create_subprocess_exec(
            *feeder_cmd,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            start_new_session=True,  # Ctrl-C reaches us only; we stop the feeder ourselves
        )
        feeder_done = asyncio.create_task(feeder.wait())
        if use_rich:
            from rich.console import Console
            from rich.live import Live

            console = Console(file=out, force_terminal=True)
            live_cm = Live(view.render(), console=console, auto_refresh=False, transient=False)
            live_cm.start()
        await _watch(view, log, out, live_cm, service_task, feeder_done, interrupted, t0)
    finally:
        if feeder is not None and feeder.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                feeder.terminate()
            await feeder.wait()
        stop_service.set()
        with contextlib.suppress(asyncio.CancelledError):
            await service_task
        if live_cm is not None:
            view.sample(time.monotonic() - t0)
            live_cm.update(view.render(), refresh=True)
            live_cm.stop()
        gcs_transport.close()
        for sig in installed:
            loop.remove_signal_handler(sig)
    return await _closing_table(run, out, log, service, gcs, feeder, interrupted.is_set())


def _live_view(run: Any, speed: float, route: str, log: OutputLog, service: Any, gcs: _GcsCounter) -> Any:
    from mav_ahrs.demo.live import LiveInfo, LiveView

    info = LiveInfo(run.scenario, run.seed, speed, run.duration_s, route)
    return LiveView(
        info,
        log,
        rx_counts=lambda: service.stats.rx_by_type,
        tx_counts=lambda: service.stats.tx_by_type,
        gcs_counts=lambda: gcs.counts,
        counters=lambda: {
            k: v
            for k, v in {
                **service.stats.counters,
                **service.ingest.counters,
                **service.estimator.counters,
            }.items()
            if k not in _THROUGHPUT
        },
        service_status=lambda: service_status_line(service),
    )


async def _watch(
    view: Any, log: OutputLog, out: TextIO, live_cm: Any, service_task: asyncio.Task[Any],
    feeder_done: asyncio.Task[Any], interrupted: asyncio.Event, t0: float,
) -> None:  # fmt: skip
    """Refresh the view until Ctrl-C, the service stops, or the feeder is done and the outputs drained."""
    view.status = "SITL feeder starting"
    next_line = PLAIN_LINE_EVERY_S
    quiet_since: float | None = None
    last_n = -1
    while not interrupted.is_set():
        now = time.monotonic()
        view.sample(now - t0)
        if live_cm is not None:
            live_cm.update(view.render(), refresh=True)
        elif log.current is not None and log.current.out.time_s >= next_line:
            out.write(view.line() + "\n")
            out.flush()
            next_line = (log.current.out.time_s // PLAIN_LINE_EVERY_S + 1) * PLAIN_LINE_EVERY_S
        if service_task.done():
            break
        if feeder_done.done():
            view.status = "SITL feeder finished"
            view.freeze_rates()  # the rates while it streamed, not their decay
            if len(log) != last_n:
                last_n, quiet_since = len(log), now
            elif quiet_since is not None and now - quiet_since >= DRAIN_S:
                break
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(interrupted.wait(), REFRESH_S)


async def _closing_table(
    run: Any, out: TextIO, log: OutputLog, service: Any, gcs: _GcsCounter,
    feeder: asyncio.subprocess.Process | None, interrupted: bool,
) -> Metrics | None:  # fmt: skip
    if feeder is not None and feeder.returncode not in (0, None) and not interrupted:
        err = (await feeder.stderr.read()).decode(errors="replace") if feeder.stderr else ""
        out.write(f"\nSITL feeder exited with {feeder.returncode}:\n{err}\n")
    t_end = log.current.out.time_s if log.current is not None else 0.0
    if interrupted:
        out.write(f"\ninterrupted at {t_end:.1f} s of {run.duration_s:.0f} s flight time\n")
    metrics = log.metrics(run.scenario, run.seed)
    if metrics is None:
        out.write("\nno output received from the service: no accuracy table\n")
        return None
    rate = len(log) / max(t_end, 1e-9)
    out.write(
        f"\naccuracy against SITL truth ({len(log)} outputs over UDP, {rate:.0f} per flight second, "
        "scored from the first valid sample):\n"
    )
    out.write(format_table([metrics]) + "\n")

    def counts(d: dict[str, int]) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(d.items()) if v) or "none"

    out.write(
        f"non-finite outputs: {log.nonfinite}\n"
        f"service in : {counts(service.stats.rx_by_type)}\n"
        f"service out: {counts(service.stats.tx_by_type)}; at the GCS socket: {sum(gcs.counts.values())}\n"
        f"input counters: {counts(service.ingest.counters)}\n"
        f"estimator counters: {counts(service.estimator.counters)}\n"
    )
    out.flush()
    return metrics
