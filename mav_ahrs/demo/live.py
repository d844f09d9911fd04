"""The live terminal view of the demo: what the service estimates, how healthy it is, what flows in and
out, and how far it is from the SITL truth.

Three pieces, kept apart so each can be tested and reused:

* :class:`OutputLog`: the ``Service(on_output=...)`` callback. It keeps every output, looks the SITL
  truth up by the output's *sample* time, and keeps running error statistics; at the end it scores the
  run with :func:`mav_ahrs.replay.sitl_eval.score` (so the closing table means what the offline table means).
* :class:`RateMeter`: per-message rates from the service's growing counters, over a sliding window.
* :class:`LiveView`: draws a rich renderable for a terminal, or one plain line for a log.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.core.health import HealthFlags, flag_names
from mav_ahrs.pipeline.batch import BatchResult
from mav_ahrs.replay.sitl_eval import Metrics, score

# How each health flag is drawn: the good, the informative and the bad.
GOOD_FLAGS = HealthFlags.ATTITUDE_VALID | HealthFlags.HEADING_VALID | HealthFlags.ALTITUDE_VALID
BAD_FLAGS = (
    HealthFlags.BAD_INPUT
    | HealthFlags.TIME_JUMP
    | HealthFlags.IMU_CLIPPING
    | HealthFlags.COVARIANCE_RESET
    | HealthFlags.MAG_DISTURBED
    | HealthFlags.NO_MAG
    | HealthFlags.NO_BARO
)
# Messages the service sends (the rest of the rate table is what it receives).
OUTPUT_ORDER = (
    "HEARTBEAT",
    "ATTITUDE_QUATERNION",
    "ATTITUDE",
    "ALTITUDE",
    "SYS_STATUS",
    "ESTIMATOR_STATUS",
    "STATUSTEXT",
    "COMMAND_ACK",
)


def wrap_deg(a: float) -> float:
    return math.degrees(math.remainder(a, 2.0 * math.pi))


# ---------------------------------------------------------------------------- truth and outputs
@dataclass(frozen=True)
class Truth:
    """SITL truth at the IMU sample times (the same run the feeder flies: same scenario and seed)."""

    t_s: np.ndarray
    euler_rad: np.ndarray  # (N, 3)
    alt_m: np.ndarray
    vel_ned_m_s: np.ndarray  # (N, 3)
    gyro_bias_rad_s: np.ndarray  # (N, 3)

    @classmethod
    def from_run(cls, run: Any) -> Truth:
        tr = run.truth
        return cls(
            np.asarray(tr.t_s),
            np.asarray(tr.euler_rad),
            np.asarray(tr.alt_m),
            np.asarray(tr.vel_ned_m_s),
            np.asarray(tr.gyro_bias_rad_s),
        )

    def index(self, t_s: float) -> int:
        """The truth row of an output stamped t_s (its IMU sample; RAW_IMU carries whole microseconds)."""
        i = int(np.searchsorted(self.t_s, t_s - 1e-4))
        return min(max(i, 0), len(self.t_s) - 1)


@dataclass
class ErrorStats:
    """Running RMSE and max |error| from the first attitude-valid output on (as the table scores)."""

    n: int = 0
    sum_sq: np.ndarray = field(default_factory=lambda: np.zeros(5))
    max_abs: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def add(self, err: np.ndarray) -> None:
        self.n += 1
        self.sum_sq += err * err
        np.maximum(self.max_abs, np.abs(err), out=self.max_abs)

    @property
    def rmse(self) -> np.ndarray:
        return np.sqrt(self.sum_sq / self.n) if self.n else np.full(5, math.nan)


@dataclass(frozen=True)
class Current:
    """The newest output beside its truth: [roll, pitch, yaw] deg, altitude m, climb m/s."""

    out: EstimatorOutput
    estimate: np.ndarray  # (5,)
    truth: np.ndarray  # (5,)
    error: np.ndarray  # (5,)
    two_sigma: np.ndarray  # (5,)


@dataclass(frozen=True)
class _Run:
    """The truth rows of the outputs, shaped as :func:`score` reads a SimulationRun."""

    scenario: str
    seed: int
    truth: Truth


class OutputLog:
    """``Service(cfg, on_output=log)``: records each output and its error against the truth."""

    def __init__(self, truth: Truth) -> None:
        self.truth = truth
        self.current: Current | None = None
        self.stats = ErrorStats()
        self.nonfinite = 0
        self._rows: list[tuple[Any, ...]] = []
        self._valid_seen = False

    def __len__(self) -> int:
        return len(self._rows)

    def __call__(self, o: EstimatorOutput) -> None:
        i = self.truth.index(o.time_s)
        tr = self.truth
        # The baro-inertial height, as the offline table scores it (AMSL adds the GNSS's vertical error).
        est = np.array([*(math.degrees(v) for v in o.euler_rad), o.pressure_altitude_m, o.climb_rate_m_s])
        tru = np.array(
            [*(math.degrees(float(v)) for v in tr.euler_rad[i]), tr.alt_m[i], -tr.vel_ned_m_s[i, 2]]
        )
        err = est - tru
        err[:3] = [wrap_deg(math.radians(e)) for e in err[:3]]
        sig = 2.0 * np.array(
            [
                math.degrees(o.sigma_roll_rad),
                math.degrees(o.sigma_pitch_rad),
                math.degrees(o.sigma_yaw_rad),
                o.sigma_altitude_m,
                o.sigma_climb_rate_m_s,
            ]
        )
        if not (np.isfinite(est).all() and all(math.isfinite(q) for q in o.quaternion_wxyz)):
            self.nonfinite += 1
        self.current = Current(o, est, tru, err, sig)
        if o.flags & HealthFlags.ATTITUDE_VALID:
            self._valid_seen = True
        if self._valid_seen:
            self.stats.add(err)
        self._rows.append(
            (
                o.time_s,
                o.quaternion_wxyz,
                o.euler_rad,
                o.altitude_amsl_m,
                o.altitude_relative_m,
                o.climb_rate_m_s,
                (o.sigma_roll_rad, o.sigma_pitch_rad, o.sigma_yaw_rad),
                o.sigma_altitude_m,
                o.gyro_bias_rad_s,
                o.accel_bias_m_s2,
                o.mag_bias_gauss,
                int(o.flags),
                i,
                o.pressure_altitude_m,
            )
        )

    def metrics(self, scenario: str, seed: int, label: str = "live udp") -> Metrics | None:
        """Score every output received so far exactly as the offline evaluation scores a batch."""
        if not self._rows:
            return None
        cols = list(zip(*self._rows, strict=True))

        def arr(k: int) -> np.ndarray:
            return np.asarray(cols[k], dtype=float)

        idx = np.asarray(cols[12], dtype=np.int64)
        result = BatchResult(
            t_s=arr(0),
            quat_wxyz=arr(1),
            euler_rad=arr(2),
            altitude_amsl_m=arr(3),
            pressure_altitude_m=arr(13),
            altitude_relative_m=arr(4),
            climb_rate_m_s=arr(5),
            sigma_rpy_rad=arr(6),
            sigma_altitude_m=arr(7),
            gyro_bias_rad_s=arr(8),
            accel_bias_m_s2=arr(9),
            mag_bias_gauss=arr(10),
            flags=np.asarray(cols[11], dtype=np.int64),
            accepted=np.ones(len(idx), dtype=bool),
            counters={},
        )
        tr = self.truth
        at = Truth(
            tr.t_s[idx], tr.euler_rad[idx], tr.alt_m[idx], tr.vel_ned_m_s[idx], tr.gyro_bias_rad_s[idx]
        )
        return score(_Run(scenario, seed, at), result, label)


# ---------------------------------------------------------------------------- rates
class RateMeter:
    """Rates (per second of wall clock) of growing per-type counters, over a sliding window."""

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._snaps: collections.deque[tuple[float, dict[str, int]]] = collections.deque()

    def update(self, now: float, counts: Mapping[str, int]) -> None:
        self._snaps.append((now, dict(counts)))
        while len(self._snaps) > 2 and now - self._snaps[1][0] >= self.window_s:
            self._snaps.popleft()

    def rates(self) -> dict[str, float]:
        if len(self._snaps) < 2:
            return {}
        (t0, c0), (t1, c1) = self._snaps[0], self._snaps[-1]
        dt = t1 - t0
        if dt <= 0:
            return {}
        return {k: (v - c0.get(k, 0)) / dt for k, v in c1.items()}

    @property
    def totals(self) -> dict[str, int]:
        return dict(self._snaps[-1][1]) if self._snaps else {}


# ---------------------------------------------------------------------------- the view
@dataclass
class LiveInfo:
    """What the view says about the setup (fixed for a run)."""

    scenario: str
    seed: int
    speed: float
    duration_s: float
    route: str  # e.g. "SITL feeder -> udp 127.0.0.1:5000 -> service -> udp 127.0.0.1:5001 -> GCS socket"


class LiveView:
    """Call :meth:`sample` ~4 times a second, then draw with :meth:`render` (rich) or :meth:`line`."""

    def __init__(
        self,
        info: LiveInfo,
        log: OutputLog,
        rx_counts: Callable[[], Mapping[str, int]],
        tx_counts: Callable[[], Mapping[str, int]],
        gcs_counts: Callable[[], Mapping[str, int]] | None = None,
        counters: Callable[[], Mapping[str, int]] | None = None,
        service_status: Callable[[], str] | None = None,
    ) -> None:
        self.info = info
        self._service_status = service_status
        self.log = log
        self._sources = {"in": rx_counts, "out": tx_counts}
        if gcs_counts is not None:
            self._sources["gcs"] = gcs_counts
        self._counters = counters
        self.meters = {k: RateMeter() for k in self._sources}
        self.wall_s = 0.0
        self.status = "waiting for the SITL feeder"
        self._frozen: dict[str, dict[str, float]] | None = None

    def freeze_rates(self) -> None:
        """Keep showing the rates as they were (the stream has ended); totals still update."""
        if self._frozen is None:
            self._frozen = {k: m.rates() for k, m in self.meters.items()}

    def rates(self, which: str) -> dict[str, float]:
        if self._frozen is not None:
            return self._frozen.get(which, {})
        return self.meters[which].rates()

    def sample(self, wall_s: float) -> None:
        self.wall_s = wall_s
        for k, src in self._sources.items():
            self.meters[k].update(wall_s, src())

    # -------------------------------------------------------------- plain text (logs, pipes, tests)
    def line(self) -> str:
        cur = self.log.current
        rates = self.rates("in")
        out_rates = self.rates("out")
        io = f"in {sum(rates.values()):6.0f}/s out {sum(out_rates.values()):6.0f}/s"
        if cur is None:
            return f"wall {self.wall_s:5.1f}s  {self.status}  {io}"
        o, e = cur.out, cur.error
        r, p, y, alt, climb = cur.estimate
        status = f"  {self._service_status()}" if self._service_status is not None else ""
        return (
            f"t={o.time_s:6.1f}s  roll {r:6.1f}°({e[0]:+5.2f})  pitch {p:6.1f}°({e[1]:+5.2f})  "
            f"yaw {y:7.1f}°({e[2]:+5.2f})  alt {alt:7.1f}m({e[3]:+5.2f})  climb {climb:+5.1f}m/s  "
            f"{io}  [{','.join(flag_names(o.flags))}]{status}"
        )

    # -------------------------------------------------------------- rich
    def render(self) -> Any:
        from rich.console import Group
        from rich.panel import Panel
        from rich.text import Text

        info = self.info
        head, sol, flags, rates = self._head(), self._solution(), self._flags(), self._rates()
        parts: list[Any] = [head, Text(""), sol, flags]
        if self._service_status is not None:
            parts.append(Text.assemble(("service ", "bold"), self._service_status()))
        parts += [Text(""), rates]
        if self._counters is not None:
            c = {k: v for k, v in self._counters().items() if v}
            if c:
                parts.append(
                    Text("counted  " + "  ".join(f"{k}={v}" for k, v in sorted(c.items())), style="dim")
                )
        parts.append(Text("Ctrl-C stops the run and prints the accuracy table", style="dim italic"))
        title = f"mav-ahrs live · SITL '{info.scenario}' seed {info.seed}"
        return Panel(Group(*parts), title=title, title_align="left", border_style="blue", expand=False)


    def _head(self) -> Any:
        from rich.progress_bar import ProgressBar
        from rich.table import Table
        from rich.text import Text

        info = self.info
        cur = self.log.current
        t_flight = cur.out.time_s if cur is not None else 0.0
        head = Table.grid(padding=(0, 1))
        head.add_column(no_wrap=True)
        head.add_row(Text(info.route, style="dim"))
        head.add_row(
            Text.assemble(
                ("flight time ", "bold"),
                f"{t_flight:6.1f} s of {info.duration_s:.0f} s ",
                (f"({info.speed:g}x real time, wall {self.wall_s:.1f} s)", "dim"),
            )
        )
        head.add_row(
            ProgressBar(total=max(info.duration_s, 1e-9), completed=min(t_flight, info.duration_s), width=50)
        )
        return head

    def _solution(self) -> Any:
        from rich import box
        from rich.table import Table
        from rich.text import Text

        cur = self.log.current
        sol = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, title_justify="left")
        sol.title = Text("solution vs SITL truth", style="bold")
        sol.add_column("", no_wrap=True, min_width=13)
        sol.add_column("", style="dim", no_wrap=True, min_width=3)
        for name in ("estimate", "truth", "error", "±2σ", "rmse", "max|err|"):
            sol.add_column(name, justify="right", no_wrap=True)
        labels = ("roll", "pitch", "yaw", "altitude baro", "climb rate")
        units = ("deg", "deg", "deg", "m", "m/s")
        fmt = ("{:+.2f}", "{:+.2f}", "{:.2f}", "{:.2f}", "{:+.2f}")
        rmse = self.log.stats.rmse
        mx = self.log.stats.max_abs
        scored = self.log.stats.n > 0
        for k in range(5):
            if cur is None:
                sol.add_row(labels[k], units[k], *(["—"] * 6))
                continue
            err, band = cur.error[k], cur.two_sigma[k]
            sol.add_row(
                labels[k],
                units[k],
                fmt[k].format(cur.estimate[k]),
                fmt[k].format(cur.truth[k]),
                Text(f"{err:+.2f}", style="green" if abs(err) <= band else "yellow"),
                f"{band:.2f}",
                f"{rmse[k]:.2f}" if scored else "—",
                f"{mx[k]:.2f}" if scored else "—",
            )
        return sol

    def _flags(self) -> Any:
        from rich.text import Text

        cur = self.log.current
        flags = Text("health  ", style="bold")
        if cur is None:
            flags.append(self.status, style="dim")
        else:
            names = flag_names(cur.out.flags) or ["NONE"]
            for n in names:
                f = HealthFlags[n] if n != "NONE" else HealthFlags.NONE
                style = "bold green" if f & GOOD_FLAGS else "bold red" if f & BAD_FLAGS else "yellow"
                flags.append(f" {n} ", style=f"{style} reverse")
                flags.append(" ")
            missing = [n for n in ("ATTITUDE_VALID", "HEADING_VALID", "ALTITUDE_VALID") if n not in names]
            if missing:
                flags.append("not " + ", ".join(m.split("_")[0].lower() for m in missing) + " valid", "red")
        return flags

    def _rates(self) -> Any:
        from rich import box
        from rich.table import Table
        from rich.text import Text

        info = self.info
        rates = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, title_justify="left")
        note = "" if info.speed == 1 else f" ({info.speed:g}x the flight-time rates)"
        rates.title = Text.assemble(("service messages, per second of wall clock", "bold"), (note, "dim"))
        rates.add_column("message", no_wrap=True, min_width=19)
        has_gcs = "gcs" in self.meters
        for name in ("in /s", "out /s", *(["at GCS /s"] if has_gcs else []), "in total", "out total"):
            rates.add_column(name, justify="right", no_wrap=True)
        r_in, r_out = self.rates("in"), self.rates("out")
        r_gcs = self.rates("gcs") if has_gcs else {}
        tot_in, tot_out = self.meters["in"].totals, self.meters["out"].totals
        inputs = sorted(tot_in, key=lambda n: (-tot_in[n], n))
        outputs = [n for n in OUTPUT_ORDER if n in tot_out] + sorted(set(tot_out) - set(OUTPUT_ORDER))

        def hz(v: float | None) -> str:
            return "" if v is None else f"{v:.1f}"

        for n in inputs:
            row = [n, hz(r_in.get(n, 0.0)), hz(r_out.get(n)) if n in tot_out else ""]
            if has_gcs:
                row.append(hz(r_gcs.get(n)) if n in tot_out else "")
            rates.add_row(*row, f"{tot_in[n]}", f"{tot_out[n]}" if n in tot_out else "")
        for n in outputs:
            if n in tot_in:
                continue
            row = [n, "", hz(r_out.get(n, 0.0))]
            if has_gcs:
                row.append(hz(r_gcs.get(n, 0.0)))
            rates.add_row(*row, "", f"{tot_out[n]}", style="cyan")
        if not inputs and not outputs:
            rates.add_row("(nothing yet)", "", "", *([""] if has_gcs else []), "", "")
        return rates
