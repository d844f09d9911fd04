"""Replay outputs: the estimate as CSV (and Parquet if pyarrow is present), the summary as CSV and
JSON, PNG plots (mav_ahrs/replay/plots.py) and one self-contained HTML page (inline CSS, no scripts,
the PNGs beside it)."""

from __future__ import annotations

import csv
import html
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.core.health import flag_names
from mav_ahrs.replay.engine import ReplayResult
from mav_ahrs.replay.metrics import Row
from mav_ahrs.replay.plots import (
    COMPARE_PLOT,
    NO_SOLUTION_PLOTS,
    PLOTS,
    on_turn_of,
    unwrapped_deg,
    write_plots,
)

__all__ = [  # the plots' names too: the report is the replay outputs' one import
    "COMPARE_PLOT",
    "ESTIMATE_COLUMNS",
    "NO_SOLUTION_PLOTS",
    "PLOTS",
    "REF_HOLD_S",
    "describe",
    "on_turn_of",
    "reference_columns",
    "rows_table_html",
    "summary_dict",
    "unwrapped_deg",
    "write_all",
    "write_estimate_csv",
    "write_faults",
    "write_html",
    "write_plots",
    "write_summary",
]

ESTIMATE_COLUMNS = (
    "t_s", "qw", "qx", "qy", "qz", "roll_deg", "pitch_deg", "yaw_deg", "alt_amsl_m", "alt_pressure_m",
    "alt_rel_m", "climb_m_s",
    "sigma_roll_deg", "sigma_pitch_deg", "sigma_yaw_deg", "sigma_alt_m", "gyro_bias_x_deg_s",
    "gyro_bias_y_deg_s", "gyro_bias_z_deg_s", "flags", "flag_names", "test_ratio_gravity",
    "test_ratio_mag_heading", "test_ratio_baro_height",
)  # fmt: skip


def _compare(result: ReplayResult) -> list[Any]:
    if not result.peers:
        return []
    from mav_ahrs.replay.compare import compare_rows

    return compare_rows(result, result.peers)


REF_HOLD_S = 0.5
"""A reference column holds the reference's latest sample at or before the row's time, this long at most."""


def reference_columns(result: ReplayResult) -> tuple[list[str], Any]:
    """The columns after ESTIMATE_COLUMNS: ``t_rel_s`` (seconds from the first IMU sample: the plots'
    time axis) and each reference at our rows' times (its latest sample, held for REF_HOLD_S):
    ``<name>_roll_deg/_pitch_deg/_yaw_deg`` or ``<name>_alt_m`` (the reference's own altitude), so a
    plotting tool overlays them with no resampling of its own."""
    t = result.solution.t_s
    names, cols = ["t_rel_s"], [t - result.t0_s]
    for ref in result.references:
        if not ref.t_s.size:
            continue
        stem = re.sub(r"[^0-9A-Za-z]+", "_", ref.name).strip("_")
        i = np.searchsorted(ref.t_s, t, side="right") - 1
        idx = np.clip(i, 0, ref.t_s.size - 1)
        ok = (i >= 0) & (t - ref.t_s[idx] <= REF_HOLD_S)
        if ref.kind == "attitude":
            for k, q in enumerate(("roll", "pitch", "yaw")):
                names.append(f"{stem}_{q}_deg")
                cols.append(np.where(ok, np.degrees(ref.values[idx, k]), np.nan))
        else:
            names.append(f"{stem}_alt_m")
            cols.append(np.where(ok, ref.values[idx], np.nan))
    return names, np.column_stack(cols) if t.size else np.zeros((0, len(names)))


def write_estimate_csv(result: ReplayResult, path: Path) -> int:
    sol = result.solution
    deg = np.degrees
    extra_names, extra = reference_columns(result)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow((*ESTIMATE_COLUMNS, *extra_names))
        names: dict[int, str] = {}
        for i in range(sol.t_s.size):
            f = int(sol.flags[i])
            if f not in names:
                names[f] = "|".join(flag_names(f))
            e = deg(sol.euler_rad[i])
            s = deg(sol.sigma_rpy_rad[i])
            b = deg(sol.gyro_bias_rad_s[i])
            w.writerow(
                [f"{sol.t_s[i]:.6f}", *(f"{v:.7f}" for v in sol.quat_wxyz[i]), *(f"{v:.4f}" for v in e),
                 f"{sol.altitude_amsl_m[i]:.3f}", f"{sol.pressure_altitude_m[i]:.3f}",
                 f"{sol.altitude_relative_m[i]:.3f}",
                 f"{sol.climb_rate_m_s[i]:.3f}", *(f"{v:.4f}" for v in s), f"{sol.sigma_altitude_m[i]:.3f}",
                 *(f"{v:.5f}" for v in b), f, names[f],
                 *("" if math.isnan(v) else f"{v:.4f}" for v in sol.test_ratio[i]),
                 f"{extra[i, 0]:.6f}", *("" if math.isnan(v) else f"{v:.4f}" for v in extra[i, 1:])]
            )  # fmt: skip
    try:  # Parquet as well when pyarrow is installed (optional)
        import pyarrow as pa  # type: ignore[import-not-found, import-untyped, unused-ignore]
        import pyarrow.csv as pacsv  # type: ignore[import-not-found, import-untyped, unused-ignore]
        import pyarrow.parquet as pq  # type: ignore[import-not-found, import-untyped, unused-ignore]
    except ImportError:
        pass
    else:
        table: Any = pacsv.read_csv(path)
        pq.write_table(table, path.with_suffix(".parquet"))
        del pa
    return int(sol.t_s.size)


def write_summary(result: ReplayResult, rows: list[Row], out_dir: Path) -> None:
    with open(out_dir / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(Row.__dataclass_fields__))
        w.writeheader()
        for r in rows:
            w.writerow(r.as_dict())
    (out_dir / "summary.json").write_text(
        json.dumps(summary_dict(result, rows), indent=1, default=_json_default)
    )


def _json_default(o: object) -> object:
    if isinstance(o, float | np.floating):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, np.integer):
        return int(o)
    return str(o)


def summary_dict(result: ReplayResult, rows: list[Row]) -> dict[str, Any]:
    return {
        "log": str(result.path),
        "format": result.format,
        "read": result.stats.as_dict(),
        "reader_counters": {k: v for k, v in result.reader_counters.items() if v},
        "estimator_counters": {k: v for k, v in result.estimator_counters.items() if v},
        "site": result.site,
        "date": result.date,
        "streams": result.streams,
        "verdict": {"ok": result.verdict.ok, "reason": result.verdict.reason},
        "rates": [r.__dict__ for r in result.rates],
        "references": sorted({s.name for s in result.references}),
        "notes": result.notes,
        "compare": [r.as_dict() for r in _compare(result)],
        "warnings": result.warnings,
        "sensor_faults": result.sensor_faults,
        "sensor_rates_hz": result.sensor_rates,
        "rows": [r.as_dict() for r in rows],
        "duration_s": result.t_end_s - result.t0_s,
        "wall_s": result.wall_s,
    }


def _bad_by_message(counts: Any, top: int = 5) -> list[str]:
    """The bad records by the message they claim to be, most first (one line; none if there are none)."""
    if not counts:
        return []
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    shown = ", ".join(f"{name} {n}" for name, n in ranked[:top])
    more = f", {len(ranked) - top} more" if len(ranked) > top else ""
    return [f"bad by msg {shown}{more}"]


def describe(result: ReplayResult, window_s: tuple[float, float] | None = None) -> list[str]:
    """The plain-words header: what was read, what was used, and the sparse-input verdict."""
    st = result.stats
    lines = [
        f"log        {result.path.name} ({result.format}, {st.bytes_total / 1e6:.1f} MB): "
        f"{st.records} records read, "
        f"{st.skipped} skipped {dict(st.bad) or ''}".rstrip()
        + (f", {st.bytes_skipped} garbage bytes" if st.bytes_skipped else "")
        + (f", truncated tail {st.truncated_tail_bytes} bytes" if st.truncated_tail_bytes else ""),
        *_bad_by_message(st.bad_by_message),
        (f"span       {result.t0_s:.1f} .. {result.t_end_s:.1f} s autopilot time "
        f"({result.t_end_s - result.t0_s:.1f} s)"),
        f"site       {result.site}",
        f"date       {result.date}",
    ]
    for r in result.rates:
        if r.count == 0:
            faulted = any(k.startswith(r.name.upper() + "_") for k in result.sensor_faults)
            what = "NONE USED (see WARNING)" if faulted else "none in the log"
            lines.append(f"input      {r.name:4s} {what}")
            continue
        gap = f", {r.gaps} gaps > {r.gap_threshold_s:g} s (longest {r.max_gap_s:.2f} s)" if r.gaps else ""
        lines.append(f"input      {r.name:4s} {r.source}: {r.count} samples, {r.rate_hz:.1f} Hz median{gap}")
    refs = sorted({s.name for s in result.references})
    lines.append(f"references {', '.join(refs) if refs else 'none found'}")
    if window_s is not None:
        lines.append(f"metrics    over {window_s[0]:g} .. {window_s[1]:g} s from the first IMU sample")
    if result.verdict.ok:
        lines.append(
            f"verdict    inertial replay: {result.verdict.imu_source} at {result.verdict.imu_rate_hz:.0f} Hz"
        )
    else:
        lines.append(f"verdict    NO SOLUTION: {result.verdict.reason}")
    lines += [f"note       {n}" for n in result.notes]
    lines += [f"WARNING    {w}" for w in result.warnings]
    return lines


def write_faults(result: ReplayResult, out_dir: Path) -> Path | None:
    """The replay's sensor faults as fault-log entries (faults.sqlite, mav_ahrs.health.faultlog's schema)."""
    path = out_dir / "faults.sqlite"
    for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        p.unlink(missing_ok=True)
    if not result.sensor_faults:
        return None
    import time

    from mav_ahrs.health.bit import FaultEvent
    from mav_ahrs.health.faultlog import FaultLog

    now = time.time()
    events = [
        FaultEvent(name, 3, "occurrence", result.t0_s, now, count, {"log": str(result.path), "warning": w})
        for (name, count), w in zip(result.sensor_faults.items(), result.warnings, strict=False)
    ]
    with FaultLog(path) as log:
        log.write(events)
    return path


# ---------------------------------------------------------------------------- HTML
_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;max-width:1300px;color:#222}
h1{font-size:1.4em} h2{font-size:1.15em;margin-top:1.6em}
table{border-collapse:collapse;font-size:0.85em} td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}
th{background:#f0f0f0} td.l,th.l{text-align:left}
.bad{background:#fdd;padding:0.6em;border-left:4px solid #c00}
.ok{background:#dfd;padding:0.6em;border-left:4px solid #080}
pre{background:#f8f8f8;padding:0.6em;font-size:0.8em;white-space:pre-wrap}
img{max-width:100%;border:1px solid #ddd}
"""


def _fmt(v: float) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.2f}"


def _head(*names: str) -> str:
    return "<tr>" + "".join(f"<th>{html.escape(n)}</th>" for n in names) + "</tr>"


def rows_table_html(rows: list[Row]) -> str:
    """One row per reference and phase; RMSE / max / bias of each quantity (deg; altitude m)."""
    keyed: dict[tuple[str, str], dict[str, Row]] = {}
    for r in rows:
        keyed.setdefault((r.reference, r.phase), {})[r.quantity] = r
    qs = ("roll", "pitch", "heading", "altitude")
    head1 = "<tr>" + "".join(f"<th rowspan=2>{h}</th>" for h in ("reference", "phase", "N", "coverage"))
    head1 += "".join(f"<th colspan=3>{q}{' [m]' if q == 'altitude' else ' [deg]'}</th>" for q in qs) + "</tr>"
    head2 = "<tr>" + "<th>RMSE</th><th>max</th><th>bias</th>" * len(qs) + "</tr>"
    body = []
    for (ref, phase), by_q in keyed.items():
        first = next(iter(by_q.values()))
        cells = []
        for q in qs:
            qr = by_q.get(q)
            if qr is None or qr.n == 0:
                cells.append("<td>–</td>" * 3)
            else:
                cells.append(f"<td>{_fmt(qr.rmse)}</td><td>{_fmt(qr.max_abs)}</td><td>{qr.bias:+.2f}</td>")
        style = "" if phase == "all" else ' style="color:#555"'
        body.append(
            f"<tr{style}><td class=l>{html.escape(ref)}</td><td class=l>{html.escape(phase)}</td>"
            f"<td>{first.n}</td><td>{first.coverage:.0%}</td>{''.join(cells)}</tr>"
        )
    notes = sorted({f"{r.reference}: {r.note}" for r in rows if r.note and r.phase == "all"})
    foot = f"<p style='font-size:0.85em'>{html.escape('; '.join(notes))}</p>" if notes else ""
    return f"<table>{head1}{head2}{''.join(body)}</table>{foot}"


def _compare_html(result: ReplayResult) -> str:
    rows = _compare(result)
    if not rows:
        return ""
    body = "".join(
        f"<tr><td class=l>{html.escape(r.estimator)}</td><td class=l>{html.escape(r.reference)}</td>"
        f"<td class=l>{r.phase}</td><td>{r.n}</td><td>{_fmt(r.roll_rmse_deg)}</td>"
        f"<td>{_fmt(r.pitch_rmse_deg)}</td><td>{_fmt(r.heading_rmse_deg)}</td></tr>"
        for r in rows
    )
    head = _head("estimator", "vs reference", "phase", "N", "roll RMSE", "pitch RMSE", "heading RMSE")
    return (
        "<h2>Beside the open filters (deg; the same samples, every sample)</h2>"
        f"<table>{head}{body}</table>"
    )


def write_html(
    result: ReplayResult,
    rows: list[Row],
    out_dir: Path,
    plots: list[str],
    window_s: tuple[float, float] | None = None,
) -> Path:
    v = result.verdict
    verdict = (
        f"<p class=ok>Inertial replay of {html.escape(v.imu_source)} at {v.imu_rate_hz:.0f} Hz.</p>"
        if v.ok
        else f"<p class=bad><b>No solution.</b> {html.escape(v.reason)}</p>"
    )
    rates = "".join(
        f"<tr><td class=l>{r.name}</td><td class=l>{html.escape(r.source)}</td><td>{r.count}</td>"
        f"<td>{_fmt(r.rate_hz)}</td><td>{_fmt(r.median_dt_s)}</td><td>{_fmt(r.p99_dt_s)}</td>"
        f"<td>{_fmt(r.max_gap_s)}</td><td>{r.gaps} (&gt; {r.gap_threshold_s:g} s)</td></tr>"
        for r in result.rates
    )
    rates_head = _head(
        "stream", "source", "samples", "rate Hz", "median dt s", "p99 dt s", "max gap s", "gaps"
    )
    imgs = "".join(
        f'<h2>{html.escape(p.removesuffix(".png").replace("_", " "))}</h2><img src="{p}" alt="{p}">'
        for p in plots
    )
    page = f"""<!DOCTYPE html>
<html lang=en><head><meta charset=utf-8><title>mav-ahrs replay: {html.escape(result.path.name)}</title>
<style>{_CSS}</style></head><body>
<h1>mav-ahrs replay: {html.escape(result.path.name)}</h1>
{verdict}
<pre>{html.escape(chr(10).join(describe(result, window_s)))}</pre>
<h2>Summary: ours minus each reference (deg; altitude m)</h2>
{rows_table_html(rows) if rows else "<p>No comparison: no solution, or no reference overlaps it.</p>"}
{_compare_html(result)}
<h2>Input streams</h2>
<table>{rates_head}{rates}</table>
{imgs}
<p style="font-size:0.8em;color:#666">Errors count only where our output is flagged valid; altitude
references are compared with their offset removed (except simulator truth). Heading is true north
when the site is known, else magnetic.</p>
</body></html>
"""
    path = out_dir / "report.html"
    path.write_text(page)
    return path


def write_all(
    result: ReplayResult,
    rows: list[Row],
    out_dir: Path,
    recording_interval_s: float,
    window_s: tuple[float, float] | None,
    plots: bool = True,
) -> dict[str, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"estimate": out_dir / "estimate.csv", "summary": out_dir / "summary.csv"}
    write_estimate_csv(result, files["estimate"])
    write_summary(result, rows, out_dir)
    faults = write_faults(result, out_dir)
    if faults is not None:
        files["faults"] = faults
    names = write_plots(result, out_dir, recording_interval_s, window_s) if plots else []
    files["report"] = write_html(result, rows, out_dir, names, window_s)
    for n in names:
        files[n] = out_dir / n
    return files
