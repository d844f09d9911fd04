"""The replay's PNG plots: ours against the references, the errors, the innovation test ratios, the
health flags, the input rates, and (with --compare) the open filters beside ours."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.core.health import HealthFlags
from mav_ahrs.replay.engine import AID_NAMES, ReplayResult
from mav_ahrs.replay.metrics import errors, phases

PLOTS = ("attitude.png", "errors.png", "test_ratios.png", "flags.png", "inputs.png")  # with a solution
NO_SOLUTION_PLOTS = ("attitude.png", "inputs.png")  # without one: the references and the input rates only
COMPARE_PLOT = "compare.png"  # only with --compare (peers to compare)
_FLAG_ORDER = [f for f in HealthFlags if f.value and f.name]
_COLORS = [
    "tab:orange",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
]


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


@dataclass
class _Figures:
    """What every figure of one replay shares: the solution from alignment on, its times from the
    first IMU sample, the armed shading, and a colour per reference."""

    plt: Any
    result: ReplayResult
    out_dir: Path
    t0: float
    sol: Any
    ts: Any
    shade: Callable[[Any], None]
    ref_color: dict[str, str]


def write_plots(
    result: ReplayResult, out_dir: Path, recording_interval_s: float, window_s: tuple[float, float] | None
) -> list[str]:
    plt = _plt()
    t0 = result.t0_s
    sol = _aligned_only(result.solution)
    colors = _COLORS

    def shade(ax: Any) -> None:
        for label, a, b in phases(result):
            if "armed" in label and "disarmed" not in label:
                ax.axvspan(a - t0, b - t0, color="0.93", zorder=0)
        if window_s is not None:
            ax.axvline(window_s[0], color="0.5", ls=":", lw=0.8)
            ax.axvline(window_s[1], color="0.5", ls=":", lw=0.8)

    refs = [s for s in result.references if s.kind == "attitude"]
    refs += [s for s in result.references if s.kind == "altitude"]
    ref_color = {s.name: colors[i % len(colors)] for i, s in enumerate(refs)}
    figs = _Figures(plt, result, out_dir, t0, sol, sol.t_s - t0, shade, ref_color)
    written = [_attitude_plot(figs)]
    if not figs.ts.size:  # no solution: errors, test ratios and flags would be empty canvases
        written.append(_inputs_plot(plt, result, out_dir, t0))
        return written
    written.append(_errors_plot(figs, recording_interval_s))
    written.append(_test_ratios_plot(figs))
    written.append(_flags_plot(figs))
    written.append(_inputs_plot(plt, result, out_dir, t0))
    if result.peers:
        written.append(_compare_plot(plt, result, sol, out_dir, colors))
    return written


def _attitude_plot(figs: _Figures) -> str:
    plt, result, out_dir, t0, sol, ts = figs.plt, figs.result, figs.out_dir, figs.t0, figs.sol, figs.ts
    shade, ref_color = figs.shade, figs.ref_color
    att_refs = [s for s in result.references if s.kind == "attitude"]
    alt_refs = [s for s in result.references if s.kind == "altitude"]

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
    return "attitude.png"


def _errors_plot(figs: _Figures, recording_interval_s: float) -> str:
    plt, result, out_dir, t0, sol, ts = figs.plt, figs.result, figs.out_dir, figs.t0, figs.sol, figs.ts
    shade, ref_color = figs.shade, figs.ref_color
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
    return "errors.png"


def _test_ratios_plot(figs: _Figures) -> str:
    plt, out_dir, sol, ts = figs.plt, figs.out_dir, figs.sol, figs.ts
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
    return "test_ratios.png"


def _flags_plot(figs: _Figures) -> str:
    plt, out_dir, sol, ts = figs.plt, figs.out_dir, figs.sol, figs.ts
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
    return "flags.png"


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
        return -float((sol.pressure_altitude_m - sol.altitude_relative_m)[-1])
    if not ok.any():
        return 0.0
    t = s.t_s[ok]
    first = t < t[0] + 10.0
    d = np.interp(t[first], sol.t_s, sol.altitude_relative_m) - s.values[ok][first]
    return float(np.median(d))
