"""Per-log work as one picklable function, run in-process, on local processes or on a Dask cluster.

``replay_to_dir(path, out_dir, settings)`` replays one log, writes its outputs into ``out_dir`` and
returns a small :class:`LogSummary` row. It never raises: a log that cannot be read gets a row with
its error, so one bad log never sinks a batch.
"""

from __future__ import annotations

import csv
import dataclasses
import html
import math
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import as_completed as as_completed_futures
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mav_ahrs.config import StartupError
from mav_ahrs.replay.engine import ReplayOptions, replay_log
from mav_ahrs.replay.metrics import Row, find_row, format_table, summary_rows

FLEET_COLUMNS = (
    "log", "status", "format", "records", "skipped", "duration_s", "imu_rate_hz", "verdict", "attitude_ref",
    "roll_rmse_deg", "pitch_rmse_deg", "heading_rmse_deg", "altitude_ref", "altitude_rmse_m", "error",
)  # fmt: skip
_ATT_PRIORITY = (
    "truth", "SIM_STATE", "SIMSTATE", "SIM", "groundtruth", "XKQ[0]", "NKQ[0]", "XKF1[0]", "NKF1[0]", "EKF1",
    "vehicle_attitude", "ATTITUDE_QUATERNION", "ATTITUDE", "ATT", "AHRS2", "AHR2",
)  # fmt: skip
_ALT_PRIORITY = (
    "truth.alt_m", "SIM_STATE.alt", "XKF1[0].PD", "NKF1[0].PD", "EKF1.PD", "CTUN.Alt",
    "vehicle_local_position.z",
    "ALTITUDE.altitude_amsl", "GLOBAL_POSITION_INT.relative_alt", "VFR_HUD.alt",
)  # fmt: skip


@dataclass(frozen=True)
class Settings:
    """Picklable replay settings (ReplayOptions without the progress callback) plus output switches."""

    rate_hz: float = 50.0
    min_imu_rate_hz: float = 20.0
    imu: str | None = None
    mag: str | None = None
    baro: str | None = None
    window_s: tuple[float, float] | None = None
    overrides: tuple[str, ...] = ()
    plots: bool = True
    tlog_out: bool = False
    """Also write ``with_estimate.tlog``: the original stream plus our messages (see tlog_out.py)."""
    calibration: str | None = None
    """A calibration store file applied to the samples as the live service does (ReplayOptions)."""
    background: bool | None = None
    """Decode in a second process (ReplayOptions.background); a fleet's parallel jobs set it False."""
    compare: tuple[str, ...] = ()
    """Open filters beside ours on the same samples (ReplayOptions.compare): vqf, fusion."""
    kernels: str | None = None
    """ReplayOptions.kernels: "auto" for ``--fast``."""

    def options(self, progress: Callable[[float], None] | None = None) -> ReplayOptions:
        return ReplayOptions(
            rate_hz=self.rate_hz, min_imu_rate_hz=self.min_imu_rate_hz, imu=self.imu, mag=self.mag,
            baro=self.baro, window_s=self.window_s, overrides=self.overrides, progress=progress,
            calibration=self.calibration, background=self.background, compare=self.compare,
            kernels=self.kernels,
        )  # fmt: skip

    @property
    def recording_interval_s(self) -> float:
        return 1.0 / self.rate_hz if self.rate_hz > 0 else 0.005


@dataclass
class LogSummary:
    log: str
    status: str  # ok | no solution | error
    format: str = ""
    records: int = 0
    skipped: int = 0
    duration_s: float = math.nan
    imu_rate_hz: float = math.nan
    verdict: str = ""
    attitude_ref: str = ""
    roll_rmse_deg: float = math.nan
    pitch_rmse_deg: float = math.nan
    heading_rmse_deg: float = math.nan
    altitude_ref: str = ""
    altitude_rmse_m: float = math.nan
    error: str = ""
    console: list[str] = field(default_factory=list)  # what the per-log console block said
    rows: list[dict[str, Any]] = field(default_factory=list)

    def table_row(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: d[k] for k in FLEET_COLUMNS}


def replay_to_dir(
    path: str, out_dir: str | None, settings: Settings, progress: Callable[[float], None] | None = None
) -> LogSummary:
    from mav_ahrs.replay.report import describe, write_all

    writer = None
    try:
        hooks: dict[str, Any] = {}
        if settings.tlog_out and out_dir is not None:
            from mav_ahrs.replay.tlog_out import TlogWriter

            Path(out_dir).mkdir(parents=True, exist_ok=True)
            writer = TlogWriter(Path(out_dir) / "with_estimate.tlog")
            hooks = {"on_message": writer.on_message, "on_output": writer.on_output}
        result = replay_log(path, settings.options(progress), **hooks)
        rows = summary_rows(result, settings.recording_interval_s, settings.window_s)
        if out_dir is not None:
            write_all(
                result, rows, Path(out_dir), settings.recording_interval_s, settings.window_s, settings.plots
            )
    except StartupError as exc:  # a missing extra: its one line says what to install
        return LogSummary(log=str(path), status="error", error=str(exc))
    except OSError as exc:  # a missing or unreadable file (or output folder): what the system said
        where = f": {exc.filename}" if exc.filename and str(exc.filename) != str(path) else ""
        return LogSummary(log=str(path), status="error", error=f"{exc.strerror or exc}{where}")
    except Exception as exc:  # noqa: BLE001 - one bad log gets a row with its error, never sinks the batch
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        return LogSummary(log=str(path), status="error", error=f"{type(exc).__name__}: {exc}{where}")
    finally:
        if writer is not None:
            writer.close()
    att = _best(rows, _ATT_PRIORITY, ("roll", "pitch", "heading"))
    alt = _best(rows, _ALT_PRIORITY, ("altitude",))

    def rmse(ref: str, q: str) -> float:
        r = find_row(rows, ref, q)
        return r.rmse if r is not None else math.nan

    console = describe(result, settings.window_s)
    if rows:
        console.append(format_table(rows))
    if result.peers:
        from mav_ahrs.replay.compare import compare_rows, format_compare

        console.append("")
        console.append(format_compare(compare_rows(result, result.peers)))
    return LogSummary(
        log=str(path),
        status="ok" if result.verdict.ok else "no solution",
        format=result.format,
        records=result.stats.records,
        skipped=result.stats.skipped,
        duration_s=result.t_end_s - result.t0_s,
        imu_rate_hz=result.verdict.imu_rate_hz,
        verdict="inertial" if result.verdict.ok else result.verdict.reason.split(":")[0],
        attitude_ref=att,
        roll_rmse_deg=rmse(att, "roll"),
        pitch_rmse_deg=rmse(att, "pitch"),
        heading_rmse_deg=rmse(att, "heading"),
        altitude_ref=alt,
        altitude_rmse_m=rmse(alt, "altitude"),
        console=console,
        rows=[r.as_dict() for r in rows],
    )


def _best(rows: list[Row], priority: Sequence[str], quantities: Sequence[str]) -> str:
    have = {r.reference for r in rows if r.quantity in quantities and r.n > 0}
    return next((p for p in priority if p in have), sorted(have)[0] if have else "")


def out_dirs(paths: Sequence[str], out: Path | None) -> list[str | None]:
    """One output folder per log, named after it (made unique when two logs share a name)."""
    if out is None:
        return [None] * len(paths)
    seen: dict[str, int] = {}
    dirs: list[str | None] = []
    for p in paths:
        name = Path(p).name.replace(".", "_")
        k = seen.get(name, 0)
        seen[name] = k + 1
        dirs.append(str(out / (name if k == 0 else f"{name}-{k}")))
    return dirs


def run_fleet(
    paths: Sequence[str],
    out: Path | None,
    settings: Settings,
    jobs: int = 1,
    dask: str | None = None,
    cluster: Any = None,
    on_done: Callable[[int, int, LogSummary], None] | None = None,
) -> list[LogSummary]:
    """Replay every log: in-process (jobs 1), on ``jobs`` processes, or on a Dask scheduler address.

    ``on_done(done, total, row)`` is called as each log finishes (in completion order); the rows
    come back in the order of ``paths``.
    """
    dirs = out_dirs(paths, out)
    rows: dict[int, LogSummary] = {}

    def finished(i: int, row: LogSummary) -> None:
        rows[i] = row
        if on_done is not None:
            on_done(len(rows), len(paths), row)

    if dask is not None or cluster is not None:
        from distributed import Client, as_completed  # type: ignore[import-untyped, unused-ignore]

        # One log per worker core already: no second reader process inside a worker.
        settings = dataclasses.replace(settings, background=False)
        with Client(cluster if cluster is not None else dask) as client:  # type: ignore[no-untyped-call]
            futures = client.map(replay_to_dir, list(paths), dirs, [settings] * len(paths), pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            for future in as_completed(futures):  # type: ignore[no-untyped-call, unused-ignore]
                finished(index[future.key], future.result())
    elif jobs > 1 and len(paths) > 1:
        settings = dataclasses.replace(settings, background=False)
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            pending = {
                pool.submit(replay_to_dir, p, d, settings): i
                for i, (p, d) in enumerate(zip(paths, dirs, strict=True))
            }
            for future in as_completed_futures(pending):
                finished(pending[future], future.result())
    else:
        for i, (p, d) in enumerate(zip(paths, dirs, strict=True)):
            finished(i, replay_to_dir(p, d, settings))
    return [rows[i] for i in range(len(paths))]


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.3f}"
    return str(v)


def format_fleet(rows: Sequence[LogSummary]) -> str:
    head = (
        f"{'log':40s} {'status':11s} {'fmt':4s} {'records':>8s} {'skip':>5s} {'dur s':>7s} {'IMU Hz':>7s} "
        f"{'attitude ref':14s} {'roll':>6s} {'pitch':>6s} {'hdg':>6s} {'alt ref':18s} {'alt m':>6s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        if r.status == "error":
            lines.append(f"{Path(r.log).name[:40]:40s} {'error':11s} {r.error}")
            continue

        def f(v: float, w: int = 6) -> str:
            return f"{v:{w}.2f}" if math.isfinite(v) else f"{'-':>{w}s}"

        lines.append(
            f"{Path(r.log).name[:40]:40s} {r.status:11s} {r.format:4s} {r.records:8d} {r.skipped:5d} "
            f"{f(r.duration_s, 7)} {f(r.imu_rate_hz, 7)} {r.attitude_ref[:14]:14s} {f(r.roll_rmse_deg)} "
            f"{f(r.pitch_rmse_deg)} {f(r.heading_rmse_deg)} {r.altitude_ref[:18]:18s} {f(r.altitude_rmse_m)}"
        )
    return "\n".join(lines)


def write_fleet(rows: Sequence[LogSummary], out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "fleet_summary.csv"
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(FLEET_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: _cell(v) for k, v in r.table_row().items()})
    dirs = out_dirs([r.log for r in rows], out)
    body = []
    for r, d in zip(rows, dirs, strict=True):
        cells = []
        for k, v in r.table_row().items():
            text = html.escape(_cell(v))
            if k == "log" and r.status != "error" and d is not None:
                text = (
                    f'<a href="{html.escape(Path(d).name)}/report.html">{html.escape(Path(r.log).name)}</a>'
                )
            cells.append(f"<td>{text}</td>")
        cls = (
            ' style="background:#fdd"'
            if r.status == "error"
            else ' style="background:#ffe"'
            if r.status != "ok"
            else ""
        )
        body.append(f"<tr{cls}>{''.join(cells)}</tr>")
    head = "".join(f"<th>{c}</th>" for c in FLEET_COLUMNS)
    page = (
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>mav-ahrs fleet replay</title><style>"
        "body{font-family:system-ui,sans-serif;margin:1.5em}table{border-collapse:collapse;font-size:0.85em}"
        "td,th{border:1px solid #ccc;padding:2px 6px}th{background:#f0f0f0}</style></head><body>"
        f"<h1>mav-ahrs fleet replay: {len(rows)} logs</h1><p>RMSE of ours against each log's best attitude "
        "and altitude reference (deg, m); per-log reports behind the links.</p>"
        f"<table><tr>{head}</tr>{''.join(body)}</table></body></html>"
    )
    html_path = out / "fleet.html"
    html_path.write_text(page)
    return csv_path, html_path
