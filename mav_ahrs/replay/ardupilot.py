"""ArduPilot SITL's development tlogs (issue 11; ../shared/data/ardupilot-sitl/README.md) through
``mav-ahrs replay``'s path, scored against SIM_STATE beside EKF3's ATTITUDE, and issue 11's targets.

Used by ``scripts/evaluate.py --ardupilot`` and the tests; the definitions of the scores are in
:mod:`mav_ahrs.replay.truth`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.core.health import HealthFlags

REPO_ROOT = Path(__file__).resolve().parents[2]
ARDUPILOT_DIR = REPO_ROOT / ".." / "shared" / "data" / "ardupilot-sitl"
ARDUPILOT_LOGS = ("cruise", "compass", "vibe", "plane")
ARDUPILOT_CACHE = REPO_ROOT / "out" / "cache"
# Issue 11's targets. Tilt and heading targets are for the GNSS aid switched off: the rows labelled
# NO_GNSS_LABEL (scripts/evaluate.py --ardupilot runs that pass too).
NO_GNSS_LABEL = "no-GNSS"
NO_GNSS_SET = "estimator.enable_gnss_aid=false"
ARDUPILOT_TARGETS: dict[str, Any] = {
    "tilt_rmse_deg": {"cruise": 0.5, "compass": 0.5, "vibe": 0.5, "plane": 1.0},
    "heading_rmse_deg": {"cruise": 2.0, "vibe": 2.0, "plane": 2.0},
    "heading_after60_rmse_deg": {"compass": 5.0},
    "within_2sigma": 0.90,
}
# Where it started (issue 11): total (tilt / yaw) deg, mav-ahrs and EKF3.
ARDUPILOT_BASELINE = {
    "cruise": (9.25, 1.64, 9.10), "compass": (51.06, 1.29, 51.04), "vibe": (5.75, 1.22, 5.62),
    "plane": (61.20, 1.22, 61.19),
}  # fmt: skip


def ardupilot_log(name: str, cache: Any = None) -> Any:
    """The decompressed tlog of one development log (cached; written atomically, safe in parallel)."""
    import lzma
    import os

    src = ARDUPILOT_DIR / f"{name}.tlog.xz"
    if not src.exists():
        raise FileNotFoundError(f"{src} not found (shared/ must sit beside the checkout)")
    out_dir = Path(cache) if cache is not None else ARDUPILOT_CACHE
    out_dir.mkdir(parents=True, exist_ok=True)
    dst = out_dir / f"{name}.tlog"
    if dst.exists() and dst.stat().st_mtime >= src.stat().st_mtime:
        return dst
    tmp = out_dir / f".{name}.tlog.{os.getpid()}"
    with lzma.open(src) as fin, open(tmp, "wb") as fout:
        while chunk := fin.read(1 << 20):
            fout.write(chunk)
    os.replace(tmp, dst)
    return dst


def evaluate_ardupilot(
    name: str,
    overrides: tuple[str, ...] = (),
    label: str = "",
    compare: tuple[str, ...] = (),
    cache: Any = None,
) -> list[Any]:
    """One development log through ``mav-ahrs replay``'s path (default options plus ``overrides``):
    rows for ours, EKF3's ATTITUDE and each ``compare`` filter, scored by mav_ahrs.replay.truth."""
    import time

    from mav_ahrs.replay.engine import ReplayOptions, replay_log
    from mav_ahrs.replay.truth import TruthCollector, score_altitude, score_amsl, score_attitude, score_ekf

    path = ardupilot_log(name, cache)
    col = TruthCollector()
    wall0 = time.perf_counter()
    opts = ReplayOptions(overrides=tuple(overrides), compare=tuple(compare))
    result = replay_log(path, opts, on_message=col.on_message)
    wall = time.perf_counter() - wall0
    truth = col.finish()
    sol = result.solution
    ours = score_attitude(truth, sol.t_s, sol.quat_wxyz, sol.sigma_rpy_rad, name, "mav-ahrs", label)
    ours.wall_s = wall
    # The baro-inertial channel (as the ISA conversion: pre-arm offset removed), then the MSL output.
    ours.altitude_rmse_m, ours.isa_altitude_rmse_m = score_altitude(truth, sol.t_s, sol.pressure_altitude_m)
    datumed = (sol.flags & int(HealthFlags.AMSL_FROM_GNSS)) != 0
    ours.amsl_rmse_m = score_amsl(truth, sol.t_s, sol.altitude_amsl_m, datumed)
    if sol.t_s.size and truth.armed_s is not None:
        lo, hi = truth.armed_s
        a = (sol.t_s >= lo) & (sol.t_s <= hi)
        ours.heading_valid_frac = float(np.mean((sol.flags[a] & int(HealthFlags.HEADING_VALID)) != 0))
    for key in ("mag", "baro"):
        if result.rates and next(r for r in result.rates if r.name == key).count == 0:
            ours.notes.append(f"no {key} samples used")
    rows = [ours, score_ekf(truth, name)]
    for pname, peer in result.peers.items():
        rows.append(score_attitude(truth, peer.t_s, peer.quat_wxyz, None, name, pname, label))
    return rows


def _f(v: float, w: int = 6, d: int = 2) -> str:
    return f"{v:{w}.{d}f}" if isinstance(v, float) and math.isfinite(v) else f"{'-':>{w}}"


def format_ardupilot_table(rows: list[Any]) -> str:
    head = (
        f"{'log':<8}{'estimator':<17}{'label':<10}{'N':>6}{'total':>7}{'tilt':>6}{'roll':>6}{'pitch':>6}"
        f"{'yaw':>7}{'yaw60':>7} {'2σ r / p / y':>16}{'NEES':>7}{'hdgV':>5}{'alt':>6}{'ISA':>6}{'AMSL':>6}"
        f"{'wall':>6}"
    )
    units = (
        f"{'':<41}{'deg':>7}{'deg':>6}{'deg':>6}{'deg':>6}{'deg':>7}{'deg':>7} {'frac':>16}{'(3)':>7}"
        f"{'':>5}{'m':>6}{'m':>6}{'m':>6}{'s':>6}"
    )
    lines = [head, units, "-" * len(head)]
    for r in rows:
        w2 = " / ".join(f"{v:.2f}" if math.isfinite(v) else "-" for v in r.within_2sigma)
        hv = f"{r.heading_valid_frac:5.2f}" if math.isfinite(r.heading_valid_frac) else f"{'':5}"
        lines.append(
            f"{r.log:<8}{r.estimator[:16]:<17}{r.label[:9]:<10}{r.n:6d}{_f(r.total_rmse_deg, 7)}"
            f"{_f(r.tilt_rmse_deg)}{_f(r.roll_rmse_deg)}{_f(r.pitch_rmse_deg)}{_f(r.yaw_rmse_deg, 7)}"
            f"{_f(r.yaw_rmse_after60_deg, 7)} {w2:>16}{_f(r.nees, 7, 1)}{hv}{_f(r.altitude_rmse_m)}"
            f"{_f(r.isa_altitude_rmse_m)}{_f(r.amsl_rmse_m)}{_f(r.wall_s, 6, 0)}"
        )
    return "\n".join(lines)


def ardupilot_target_lines(rows: list[Any]) -> list[str]:
    """Issue 11's targets beside the measured figures of our rows (met / NOT met)."""
    out = []
    ekf = {r.log: r for r in rows if r.estimator.startswith("EKF3")}
    for r in rows:
        if r.estimator != "mav-ahrs":
            continue
        tag = f"{r.log}{' [' + r.label + ']' if r.label else ''}"
        checks: list[tuple[str, float, str, float]] = []
        e = ekf.get(r.log)
        gnss_off = r.label == NO_GNSS_LABEL
        if e is not None and not gnss_off:
            checks.append(("total attitude RMSE deg, <= EKF3's", r.total_rmse_deg, "<=", e.total_rmse_deg))
        t = ARDUPILOT_TARGETS
        if gnss_off and r.log in t["tilt_rmse_deg"]:
            checks.append(("tilt RMSE deg (GNSS aid off)", r.tilt_rmse_deg, "<=", t["tilt_rmse_deg"][r.log]))
        if gnss_off and r.log in t["heading_rmse_deg"]:
            checks.append(
                ("heading RMSE deg (GNSS aid off)", r.yaw_rmse_deg, "<=", t["heading_rmse_deg"][r.log])
            )
        if gnss_off and r.log in t["heading_after60_rmse_deg"]:
            checks.append(
                ("heading RMSE deg after 60 s armed (GNSS off)", r.yaw_rmse_after60_deg, "<=",
                 t["heading_after60_rmse_deg"][r.log])
            )  # fmt: skip
        for k, axis in enumerate(("roll", "pitch", "yaw")):
            checks.append((f"within 2 sigma, {axis}", r.within_2sigma[k], ">=", t["within_2sigma"]))
        checks.append(("altitude RMSE m, <= plain ISA's", r.altitude_rmse_m, "<=", r.isa_altitude_rmse_m))
        base = ARDUPILOT_BASELINE.get(r.log)
        start = f"  (issue start: {base[0]:.2f} ({base[1]:.2f} / {base[2]:.2f}))" if base else ""
        out.append(f"{tag}{start}")
        for text, value, op, bound in checks:
            d = 3 if "altitude" in text else 2
            if not (math.isfinite(value) and math.isfinite(bound)):
                verdict = "NOT met (no figure)"
            else:
                verdict = "met" if (value <= bound if op == "<=" else value >= bound) else "NOT met"
            out.append(f"  {text:<46} {_f(value, 7, d)}  target {op} {_f(bound, 6, d)}  {verdict}")
    return out
