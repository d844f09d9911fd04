#!/usr/bin/env python3
"""Reproduce figures 6-8 of Liu & Wu, "Design of AHRS based on MEMS sensor", with SITL data.

The paper shows that a pure strapdown INS (SINS) built from MEMS sensors drifts (fig. 6:
position/height, fig. 7: attitude) and that the aided AHRS keeps the attitude bounded (fig. 8).
Here both solutions come from our estimator on the same simulated flight:
``mav_ahrs.replay.sitl_eval.evaluate(scenario, seed, pure_sins=True)`` (all aids off after the
power-on alignment) and ``evaluate(scenario, seed)`` (gravity, magnetic heading, baro height and
horizontal constraint on). The estimator outputs no horizontal position, so fig. 6 shows the
height channel, the one that diverges fastest (the vertical channel of an INS is unstable).

Writes four PNGs into the output directory (default ``out/figures/``, created if missing):

* ``fig6_pure_sins_height.png``   height: truth, pure SINS, aided; and the height error
* ``fig7_pure_sins_attitude.png`` roll / pitch / yaw: truth vs pure SINS (3 stacked axes)
* ``fig8_ahrs_attitude.png``      roll / pitch / yaw: truth vs aided AHRS with its +/-2 sigma band
* ``fig9_attitude_error.png``     |attitude error| vs truth, pure SINS vs aided (log y axis)

Prints the paths written and a 3-line summary: the final |error| of roll, pitch, yaw (deg) and
height (m) for pure SINS and for the aided AHRS. Estimates are drawn from the end of the
alignment on (before it the output is a placeholder).

Run (from the repository root):

    .venv/bin/python scripts/figures.py
    .venv/bin/python scripts/figures.py --scenario fixedwing --seed 2 --out out/figures_fw
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from mav_ahrs import HealthFlags
from mav_ahrs.replay.sitl_eval import evaluate

PAPER = "Liu & Wu, Design of AHRS based on MEMS sensor"
AXES = ("roll", "pitch", "yaw")
C_TRUTH, C_PURE, C_AIDED = "black", "tab:red", "tab:blue"
DPI = 130


def wrap_deg(a: np.ndarray) -> np.ndarray:
    out: np.ndarray = (a + 180.0) % 360.0 - 180.0
    return out


class Solution:
    """One estimator run, in degrees / metres, with the pre-alignment samples blanked (NaN)."""

    def __init__(self, run: Any, result: Any, label: str) -> None:
        self.label = label
        self.t = np.asarray(result.t_s, dtype=float)
        aligning = (np.asarray(result.flags) & int(HealthFlags.ALIGNING)) != 0
        self.aligned_at_s = float(self.t[np.argmax(~aligning)]) if np.any(~aligning) else float("nan")
        truth_deg = np.degrees(np.asarray(run.truth.euler_rad, dtype=float))
        est_deg = np.degrees(np.asarray(result.euler_rad, dtype=float))
        self.err_deg = wrap_deg(est_deg - truth_deg)
        self.err_deg[aligning] = np.nan
        # Plot angles continuously: yaw unwrapped on the truth, the estimate as truth + wrapped error.
        self.truth_deg = truth_deg.copy()
        self.truth_deg[:, 2] = np.degrees(np.unwrap(np.asarray(run.truth.euler_rad)[:, 2]))
        self.est_deg = self.truth_deg + self.err_deg
        self.sigma_deg = np.degrees(np.asarray(result.sigma_rpy_rad, dtype=float))
        self.sigma_deg[aligning] = np.nan
        self.alt_truth = np.asarray(run.truth.alt_m, dtype=float)
        self.alt = np.asarray(result.pressure_altitude_m, dtype=float).copy()  # baro-inertial, as scored
        self.alt[aligning] = np.nan
        self.alt_err = self.alt - self.alt_truth

    def final_abs_errors(self) -> tuple[float, float, float, float]:
        last = self.err_deg[-1]
        return float(abs(last[0])), float(abs(last[1])), float(abs(last[2])), float(abs(self.alt_err[-1]))


def _mark_alignment(ax: Any, sol: Solution) -> None:
    if np.isfinite(sol.aligned_at_s):
        ax.axvline(sol.aligned_at_s, color="0.6", lw=0.8, ls=":")


def fig6_height(pure: Solution, aided: Solution, tag: str, path: Path) -> None:
    fig, (ax, ax_err) = plt.subplots(
        2, 1, figsize=(10, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    ax.plot(pure.t, pure.alt_truth, color=C_TRUTH, lw=1.6, label="truth")
    ax.plot(pure.t, pure.alt, color=C_PURE, lw=1.2, label="pure SINS (no aiding after alignment)")
    ax.plot(aided.t, aided.alt, color=C_AIDED, lw=1.0, ls="--", label="aided AHRS (baro)")
    ax.set_ylabel("height AMSL [m]")
    ax.set_title(f"Fig. 6 ({PAPER}): pure-SINS height drift\n{tag}", fontsize=11)
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    _mark_alignment(ax, pure)
    ax_err.plot(pure.t, pure.alt_err, color=C_PURE, lw=1.2, label="pure SINS")
    ax_err.plot(aided.t, aided.alt_err, color=C_AIDED, lw=1.0, label="aided AHRS")
    ax_err.axhline(0.0, color="0.5", lw=0.6)
    ax_err.set_ylabel("height error [m]")
    ax_err.set_xlabel("time since power-on [s]  (dotted line: end of alignment)")
    ax_err.legend(loc="best", fontsize=9)
    ax_err.grid(alpha=0.3)
    _mark_alignment(ax_err, pure)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _attitude_figure(sol: Solution, color: str, title: str, path: Path, band: bool) -> None:
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, AXES, strict=True)):
        ax.plot(sol.t, sol.truth_deg[:, k], color=C_TRUTH, lw=1.6, label="truth")
        ax.plot(sol.t, sol.est_deg[:, k], color=color, lw=1.0, label=sol.label)
        if band:
            lo = sol.est_deg[:, k] - 2.0 * sol.sigma_deg[:, k]
            hi = sol.est_deg[:, k] + 2.0 * sol.sigma_deg[:, k]
            ax.fill_between(sol.t, lo, hi, color=color, alpha=0.2, lw=0, label=r"$\pm 2\sigma$ (filter)")
        unit = "yaw, unwrapped [deg]" if name == "yaw" else f"{name} [deg]"
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        _mark_alignment(ax, sol)
        # Keep the pre-convergence sigma band from flattening the motion.
        data = np.concatenate([sol.truth_deg[:, k], sol.est_deg[:, k]])
        data = data[np.isfinite(data)]
        if band and data.size:
            span = max(float(np.ptp(data)), 5.0)
            ax.set_ylim(float(data.min()) - 0.25 * span, float(data.max()) + 0.25 * span)
    axes[0].legend(loc="upper left", fontsize=9, ncol=3)
    axes[0].set_title(title, fontsize=11)
    axes[-1].set_xlabel("time since power-on [s]  (dotted line: end of alignment)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig9_error(pure: Solution, aided: Solution, tag: str, path: Path) -> None:
    floor = 1e-3  # deg: keeps exact zeros on the log axis
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, AXES, strict=True)):
        pure_abs = np.maximum(np.abs(pure.err_deg[:, k]), floor)
        aided_abs = np.maximum(np.abs(aided.err_deg[:, k]), floor)
        ax.plot(pure.t, pure_abs, color=C_PURE, lw=1.0, label="pure SINS |error|")
        ax.plot(aided.t, aided_abs, color=C_AIDED, lw=1.0, label="aided AHRS |error|")
        ax.plot(aided.t, 2.0 * aided.sigma_deg[:, k], color=C_AIDED, lw=0.9, ls=":",
                label=r"aided $2\sigma$ (filter)")
        ax.set_yscale("log")
        top = np.nanmax(np.concatenate([pure_abs, aided_abs]))
        top = max(1.0, float(top) * 8.0) if np.isfinite(top) else 30.0
        ax.set_ylim(1e-2, top)
        ax.set_ylabel(f"|{name} error| [deg]")
        ax.grid(alpha=0.3, which="both")
        _mark_alignment(ax, aided)
    axes[0].legend(loc="upper center", fontsize=9, ncol=3, framealpha=0.9)
    axes[0].set_title(
        f"Attitude error vs truth (cf. Figs. 7-8, Liu & Wu): pure SINS vs aided AHRS\n{tag}", fontsize=11
    )
    axes[-1].set_xlabel("time since power-on [s]  (dotted line: end of alignment)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="maneuver", help="SITL scenario (default maneuver)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("out/figures"), help="output directory")
    args = ap.parse_args(argv)

    _, run, res_pure = evaluate(args.scenario, seed=args.seed, pure_sins=True)
    _, run_aided, res_aided = evaluate(args.scenario, seed=args.seed)
    if not np.array_equal(run.truth.t_s, run_aided.truth.t_s):
        raise RuntimeError("the pure-SINS and aided runs did not simulate the same flight")
    pure = Solution(run, res_pure, "pure SINS")
    aided = Solution(run_aided, res_aided, "aided AHRS")
    tag = f"SITL scenario '{args.scenario}', seed {args.seed} ({run.description})"

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "fig6": out / "fig6_pure_sins_height.png",
        "fig7": out / "fig7_pure_sins_attitude.png",
        "fig8": out / "fig8_ahrs_attitude.png",
        "fig9": out / "fig9_attitude_error.png",
    }
    fig6_height(pure, aided, tag, paths["fig6"])
    _attitude_figure(pure, C_PURE, f"Fig. 7 ({PAPER}): pure-SINS attitude drift\n{tag}",
                     paths["fig7"], band=False)
    _attitude_figure(aided, C_AIDED, f"Fig. 8 ({PAPER}): aided AHRS attitude stays bounded\n{tag}",
                     paths["fig8"], band=True)
    fig9_error(pure, aided, tag, paths["fig9"])
    for p in paths.values():
        print(f"wrote {p}")

    t_end = pure.t[-1]
    print(f"final |error| at t = {t_end:.1f} s   {'roll':>8} {'pitch':>8} {'yaw':>8} {'height':>9}")
    for sol in (pure, aided):
        r, p, y, h = sol.final_abs_errors()
        print(f"  {sol.label:<26} {r:7.2f}° {p:7.2f}° {y:7.2f}° {h:8.2f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
