"""Replay outputs: the estimate as CSV (and Parquet if pyarrow is present), the summary as CSV and
JSON, PNG plots and one self-contained HTML page (inline CSS, no scripts, the PNGs beside it)."""

from __future__ import annotations

import csv
import html
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.core.health import HealthFlags, flag_names
from mav_ahrs.replay.engine import AID_NAMES, ReplayResult
from mav_ahrs.replay.metrics import Row, errors, phases

ESTIMATE_COLUMNS = (
    "t_s", "qw", "qx", "qy", "qz", "roll_deg", "pitch_deg", "yaw_deg", "alt_amsl_m", "alt_rel_m", "climb_m_s",
    "sigma_roll_deg", "sigma_pitch_deg", "sigma_yaw_deg", "sigma_alt_m", "gyro_bias_x_deg_s",
    "gyro_bias_y_deg_s", "gyro_bias_z_deg_s", "flags", "flag_names", "test_ratio_gravity",
    "test_ratio_mag_heading", "test_ratio_baro_height",
)  # fmt: skip
PLOTS = ("attitude.png", "errors.png", "test_ratios.png", "flags.png", "inputs.png")  # with a solution
NO_SOLUTION_PLOTS = ("attitude.png", "inputs.png")  # without one: the references and the input rates only
COMPARE_PLOT = "compare.png"  # only with --compare (peers to compare)


def _compare(result: ReplayResult) -> list[Any]:
    if not result.peers:
        return []
    from mav_ahrs.replay.compare import compare_rows

    return compare_rows(result, result.peers)


_FLAG_ORDER = [f for f in HealthFlags if f.value and f.name]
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
                 f"{sol.altitude_amsl_m[i]:.3f}", f"{sol.altitude_relative_m[i]:.3f}",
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
        f"span       {result.t0_s:.1f} .. {result.t_end_s:.1f} s autopilot time "
        f"({result.t_end_s - result.t0_s:.1f} s)",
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


# ---------------------------------------------------------------------------- plots
def _plt() -> Any:
    from mav_ahrs.io.startup import require

    matplotlib = require("matplotlib", "plot", "plotting the replay", "or replay with --no-plots")

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def unwrapped_deg(y: Any, near: float | None = None) -> Any:
    """Heading in degrees without the 0/360 jumps (finite samples unwrapped, NaN kept), shifted by a
    whole number of turns so that its first value is within 180 deg of ``near`` (ours, for a reference)."""
    y = np.asarray(y, dtype=float).copy()
    ok = np.isfinite(y)
    if not ok.any():
        return y
    y[ok] = np.degrees(np.unwrap(np.radians(y[ok])))
    if near is not None and math.isfinite(near):
        y[ok] -= 360.0 * np.round((y[ok][0] - near) / 360.0)
    return y


def on_turn_of(y: Any, t: Any, ours_t: Any, ours_deg: Any) -> Any:
    """A reference heading (deg) put, sample by sample, on the turn of our unwrapped heading at that
    time: where the two agree the curves overlay, and a disagreement shows as itself, never as 360."""
    y = np.asarray(y, dtype=float)
    ours_at = np.interp(t, ours_t, ours_deg)
    return y + 360.0 * np.round((ours_at - y) / 360.0)


def write_plots(
    result: ReplayResult, out_dir: Path, recording_interval_s: float, window_s: tuple[float, float] | None
) -> list[str]:
    plt = _plt()
    written = []
    t0 = result.t0_s
    sol = _aligned_only(result.solution)
    ts = sol.t_s - t0
    colors = [
        "tab:orange",
        "tab:green",
        "tab:red",
        "tab:purple",
        "tab:brown",
        "tab:pink",
        "tab:olive",
        "tab:cyan",
    ]

    def shade(ax: Any) -> None:
        for label, a, b in phases(result):
            if "armed" in label and "disarmed" not in label:
                ax.axvspan(a - t0, b - t0, color="0.93", zorder=0)
        if window_s is not None:
            ax.axvline(window_s[0], color="0.5", ls=":", lw=0.8)
            ax.axvline(window_s[1], color="0.5", ls=":", lw=0.8)

    att_refs = [s for s in result.references if s.kind == "attitude"]
    alt_refs = [s for s in result.references if s.kind == "altitude"]
    ref_color = {s.name: colors[i % len(colors)] for i, s in enumerate(att_refs + alt_refs)}

    # 1. roll, pitch, heading, altitude: ours with 2-sigma, and each reference.
    fig, axes = plt.subplots(4, 1, figsize=(12, 11), sharex=True)
    labels = ("roll [deg]", "pitch [deg]", "heading [deg, unwrapped]", "altitude [m]")
    ours_heading = unwrapped_deg(np.degrees(sol.euler_rad[:, 2])) if ts.size else None
    for k, ax in enumerate(axes):
        shade(ax)
        if k < 3:
            for s in att_refs:
                y = np.degrees(s.values[:, k])
                if k == 2:  # on the turn of ours (unwrapped): no 0/360 jumps
                    if ours_heading is not None:
                        y = on_turn_of(y, s.t_s - t0, ts, ours_heading)
                    else:
                        y = unwrapped_deg(y)
                ax.plot(s.t_s - t0, y, ".", ms=1.5, color=ref_color[s.name], label=s.name)
            if ts.size:
                y = np.degrees(sol.euler_rad[:, k]) if k < 2 else ours_heading
                sig = 2.0 * np.degrees(sol.sigma_rpy_rad[:, k])
                sig = np.where(sig > 90, np.nan, sig)
                ax.plot(ts, y, color="tab:blue", lw=0.8, label="mav-ahrs")
                ax.fill_between(ts, y - sig, y + sig, color="tab:blue", alpha=0.2, lw=0, label="mav-ahrs 2σ")
        else:
            if ts.size:
                ours = sol.altitude_relative_m
                sig = 2.0 * np.where(np.isfinite(sol.sigma_altitude_m), sol.sigma_altitude_m, np.nan)
                ax.plot(ts, ours, color="tab:blue", lw=0.8, label="mav-ahrs (relative to power-on)")
                ax.fill_between(ts, ours - sig, ours + sig, color="tab:blue", alpha=0.2, lw=0)
            for s in alt_refs:
                vals = s.values + _shift_to_ours(result, s)
                ax.plot(s.t_s - t0, vals, ".", ms=1.5, color=ref_color[s.name], label=f"{s.name} (shifted)")
        ax.set_ylabel(labels[k])
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, markerscale=5, ncol=4)
    axes[-1].set_xlabel(f"s from the first IMU sample (t = {t0:.1f} s autopilot time); grey: armed")
    title = f"{result.path.name}: ours vs references"
    if not result.verdict.ok:
        title += " (NO SOLUTION: insufficient IMU rate)"
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(out_dir / "attitude.png", dpi=90)
    plt.close(fig)
    written.append("attitude.png")
    if not ts.size:  # no solution: errors, test ratios and flags would be empty canvases
        written.append(_inputs_plot(plt, result, out_dir, t0))
        return written

    # 2. error over time against each reference.
    fig, axes = plt.subplots(4, 1, figsize=(12, 10), sharex=True)
    for k, (q, ax) in enumerate(zip(("roll", "pitch", "heading", "altitude"), axes, strict=True)):
        shade(ax)
        for s in result.references:
            e = errors(result, s, recording_interval_s).get(q)
            if e is None or e[1].size == 0:
                continue
            err = e[1]
            if q == "altitude" and not s.truth:
                from mav_ahrs.replay.metrics import altitude_offset

                err = err - altitude_offset(*e)
            ax.plot(e[0] - t0, err, ".", ms=1.5, color=ref_color[s.name], label=s.name)
        if q != "altitude" and ts.size:
            sig = 2.0 * np.degrees(sol.sigma_rpy_rad[:, k])
            sig = np.where(sig > 90, np.nan, sig)
            ax.plot(ts, sig, color="tab:blue", lw=0.6, alpha=0.6, label="±2σ (ours)")
            ax.plot(ts, -sig, color="tab:blue", lw=0.6, alpha=0.6)
        elif ts.size:
            sig = 2.0 * np.where(np.isfinite(sol.sigma_altitude_m), sol.sigma_altitude_m, np.nan)
            ax.plot(ts, sig, color="tab:blue", lw=0.6, alpha=0.6, label="±2σ (ours)")
            ax.plot(ts, -sig, color="tab:blue", lw=0.6, alpha=0.6)
        ax.set_ylabel(f"{q} error [{'m' if q == 'altitude' else 'deg'}]")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=7, markerscale=5, ncol=4)
    axes[0].set_title("ours minus reference (only where ours is flagged valid)")
    axes[-1].set_xlabel("s from the first IMU sample")
    fig.tight_layout()
    fig.savefig(out_dir / "errors.png", dpi=90)
    plt.close(fig)
    written.append("errors.png")

    # 3. innovation test ratios.
    fig, axes = plt.subplots(len(AID_NAMES), 1, figsize=(12, 7), sharex=True)
    for k, (name, ax) in enumerate(zip(AID_NAMES, axes, strict=True)):
        if ts.size:
            r = sol.test_ratio[:, k]
            fused = sol.fused[:, k]
            ax.semilogy(ts[fused], np.maximum(r[fused], 1e-4), ".", ms=1.5, color="tab:blue", label="fused")
            ax.semilogy(
                ts[~fused], np.maximum(r[~fused], 1e-4), ".", ms=1.5, color="tab:red", label="not fused"
            )
        ax.axhline(1.0, color="k", lw=0.8, ls="--", label="gate")
        ax.set_ylabel(f"{name}\ntest ratio")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, markerscale=5, ncol=3)
    axes[0].set_title("innovation test ratio = innovation² / (gate² · S), latest observation at each output")
    axes[-1].set_xlabel("s from the first IMU sample")
    fig.tight_layout()
    fig.savefig(out_dir / "test_ratios.png", dpi=90)
    plt.close(fig)
    written.append("test_ratios.png")

    # 4. health flags as a raster.
    fig, ax = plt.subplots(figsize=(12, 5.5))
    names = [f.name or "" for f in _FLAG_ORDER]
    if ts.size:
        for i, f in enumerate(_FLAG_ORDER):
            on = (sol.flags & f.value) != 0
            ax.fill_between(
                ts,
                i - 0.4,
                i + 0.4,
                where=on,
                step="post",
                color="tab:green" if "VALID" in names[i] else "tab:orange",
                lw=0,
            )
    else:
        ax.text(0.5, 0.5, "no solution", transform=ax.transAxes, ha="center", fontsize=14)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=7)
    ax.set_ylim(-0.7, len(names) - 0.3)
    ax.set_xlabel("s from the first IMU sample")
    ax.set_title("health flags (green: validity, orange: conditions and events)")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(out_dir / "flags.png", dpi=90)
    plt.close(fig)
    written.append("flags.png")
    written.append(_inputs_plot(plt, result, out_dir, t0))
    if result.peers:
        written.append(_compare_plot(plt, result, sol, out_dir, colors))
    return written


def _inputs_plot(plt: Any, result: ReplayResult, out_dir: Path, t0: float) -> str:
    """5. input rates (1-s bins) and gaps: the longest interval in each second."""
    fig, axes = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
    for name, color in (("imu", "tab:blue"), ("mag", "tab:green"), ("baro", "tab:red")):
        timing = result.timing.get(name)
        if timing is None or timing.count == 0 or timing.t0_s is None:
            continue
        counts, longest = timing.per_second()
        secs = np.arange(counts.size) + (timing.t0_s - t0)
        source = next(r.source for r in result.rates if r.name == name)
        axes[0].step(secs, counts, where="post", color=color, label=f"{name} ({source})")
        has = np.isfinite(longest)
        if has.any():
            axes[1].semilogy(secs[has], longest[has], ".", ms=2.0, color=color, label=name)
    if result.params is not None:
        axes[1].axhline(result.params.imu_max_dt_s, color="k", ls="--", lw=0.8, label="imu_max_dt_s")
    axes[0].set_ylabel("samples per s")
    axes[1].set_ylabel("longest interval [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=7, markerscale=5, ncol=4)
    axes[0].set_title("input rates and gaps (autopilot timestamps)")
    axes[1].set_xlabel("s from the first IMU sample")
    fig.tight_layout()
    fig.savefig(out_dir / "inputs.png", dpi=90)
    plt.close(fig)
    return "inputs.png"


def _compare_plot(plt: Any, result: ReplayResult, sol: Any, out_dir: Path, colors: list[str]) -> str:
    """Roll, pitch and heading error of ours and each peer against the best attitude reference."""
    from mav_ahrs.replay.compare import euler_at

    refs = [s for s in result.references if s.kind == "attitude"]
    ref = next((s for s in refs if s.truth), refs[0] if refs else None)
    t0 = result.t0_s
    fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    if ref is not None:
        ests = [("mav-ahrs", sol.t_s, sol.euler_rad)]
        ests += [(n, p.t_s, p.euler_rad) for n, p in result.peers.items()]
        ests += [(s.name, s.t_s, s.values) for s in refs if s is not ref and s.name != "ATTITUDE_QUATERNION"]
        for i, (name, t, e) in enumerate(ests):
            vals, ok = euler_at(t, e, ref.t_s, 0.2)
            err = (vals - np.degrees(ref.values) + 180.0) % 360.0 - 180.0
            color = "tab:blue" if i == 0 else colors[(i - 1) % len(colors)]
            for k, ax in enumerate(axes):
                ax.plot(ref.t_s[ok] - t0, err[ok, k], ".", ms=1.2, color=color, label=name)
    for k, (ax, q) in enumerate(zip(axes, ("roll", "pitch", "heading"), strict=True)):
        ax.set_ylabel(f"{q} error [deg]")
        ax.grid(alpha=0.3)
        if k == 0 and ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=7, markerscale=6, ncol=5)
    axes[0].set_title(f"each estimator minus {ref.name if ref is not None else 'reference'} (every sample)")
    axes[-1].set_xlabel("s from the first IMU sample")
    fig.tight_layout()
    fig.savefig(out_dir / COMPARE_PLOT, dpi=90)
    plt.close(fig)
    return COMPARE_PLOT


def _aligned_only(sol: Any) -> Any:
    """The solution from the end of power-on alignment on (before it nothing is an estimate)."""
    aligning = (sol.flags & int(HealthFlags.ALIGNING)) != 0
    if not aligning.any():
        return sol
    keep = ~aligning
    import dataclasses

    return dataclasses.replace(sol, **{f.name: getattr(sol, f.name)[keep] for f in dataclasses.fields(sol)})


def _shift_to_ours(result: ReplayResult, s: Any) -> float:
    """Offset that puts an altitude reference on our relative scale (median over its first 10 s)."""
    sol = _aligned_only(result.solution)
    if sol.t_s.size < 2:
        return -float(s.values[0]) if s.values.size else 0.0
    ok = (s.t_s >= sol.t_s[0]) & (s.t_s <= sol.t_s[-1])
    if s.truth:
        return -float((sol.altitude_amsl_m - sol.altitude_relative_m)[-1])
    if not ok.any():
        return 0.0
    t = s.t_s[ok]
    first = t < t[0] + 10.0
    d = np.interp(t[first], sol.t_s, sol.altitude_relative_m) - s.values[ok][first]
    return float(np.median(d))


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
