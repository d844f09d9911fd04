"""Our solution against each reference: RMSE, max and bias, overall and per flight phase.

Our solution is interpolated to each reference sample's time (never extrapolated, never across a
gap of more than 3 recording intervals). Only samples where our output is flagged valid count:
ATTITUDE_VALID for roll and pitch, HEADING_VALID for heading, ALTITUDE_VALID for altitude. The
error is ours minus the reference, wrapped to +-180 deg for angles.

Altitude references are compared with their offset removed (the median difference over the first
10 s of valid overlap, stated in the row): relative ones are relative to their own zero (home, the
EKF origin, a ground calibration), and an absolute one is compared with our baro-inertial height,
the ISA pressure altitude, which differs from a GNSS AMSL height by the day's QNH (our
altitude_amsl takes its datum from the GNSS altitude: mav_ahrs.core.amsl_datum). Only simulator
truth (same ISA atmosphere) is compared absolutely.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mav_ahrs.core.health import HealthFlags

if TYPE_CHECKING:  # annotations only: the engine imports compare, which imports this module
    from mav_ahrs.replay.engine import ReplayResult, Series, Solution

FloatArray = np.ndarray
QUANTITIES = ("roll", "pitch", "heading", "altitude")
_VALID = {
    "roll": int(HealthFlags.ATTITUDE_VALID),
    "pitch": int(HealthFlags.ATTITUDE_VALID),
    "heading": int(HealthFlags.HEADING_VALID),
    "altitude": int(HealthFlags.ALTITUDE_VALID),
}
OFFSET_WINDOW_S = 10.0


@dataclass(frozen=True)
class Row:
    reference: str
    quantity: str  # roll | pitch | heading | altitude
    phase: str  # "all" or e.g. "armed LOITER"
    n: int
    coverage: float  # fraction of the reference's samples in the span where ours is valid
    rmse: float  # deg or m
    max_abs: float
    bias: float
    unit: str
    note: str = ""

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def wrap_deg(a: FloatArray) -> FloatArray:
    out: FloatArray = (a + 180.0) % 360.0 - 180.0
    return out


def interpolate(
    sol: Solution, t: FloatArray, values: FloatArray, max_gap_s: float
) -> tuple[FloatArray, FloatArray]:
    """Linear interpolation of ``values`` (rows at sol.t_s) to ``t``; second output: usable mask."""
    ts = sol.t_s
    idx = np.searchsorted(ts, t, side="right")
    ok = (idx > 0) & (idx < ts.size)
    i1 = np.clip(idx, 1, max(ts.size - 1, 1))
    i0 = i1 - 1
    if ts.size < 2:
        return np.full((t.size, *values.shape[1:]), np.nan), np.zeros(t.size, bool)
    span = ts[i1] - ts[i0]
    ok &= span <= max_gap_s
    w = np.where(span > 0, (t - ts[i0]) / np.where(span > 0, span, 1.0), 0.0)
    if values.ndim == 2:
        w = w[:, None]
    out = values[i0] + w * (values[i1] - values[i0])
    return out, ok


def _angles_unwrapped(euler_rad: FloatArray) -> FloatArray:
    deg = np.degrees(euler_rad)
    return np.column_stack(
        [np.degrees(np.unwrap(euler_rad[:, k])) if k == 2 else deg[:, k] for k in range(3)]
    )


def errors(
    result: ReplayResult, ref: Series, recording_interval_s: float
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """quantity -> (reference times, our error) where both exist and ours is valid."""
    sol = result.solution
    out: dict[str, tuple[FloatArray, FloatArray]] = {}
    if sol.t_s.size < 2 or ref.t_s.size == 0:
        return out
    # A long log's kept solution may have been thinned (engine.MAX_RECORDED_ROWS): use its real spacing.
    spacing = float(np.median(np.diff(sol.t_s)))
    max_gap = max(3.0 * recording_interval_s, 3.0 * spacing, 0.05)
    flags = sol.flags
    if ref.kind == "attitude":
        ours, ok = interpolate(sol, ref.t_s, _angles_unwrapped(sol.euler_rad), max_gap)
        refd = np.degrees(ref.values)
        for k, q in enumerate(("roll", "pitch", "heading")):
            valid = _valid_at(sol.t_s, flags, _VALID[q], ref.t_s, ok)
            err = wrap_deg(ours[:, k] - refd[:, k])
            out[q] = (ref.t_s[valid], err[valid])
    else:
        src = sol.pressure_altitude_m if ref.absolute else sol.altitude_relative_m
        ours, ok = interpolate(sol, ref.t_s, src, max_gap)
        valid = _valid_at(sol.t_s, flags, _VALID["altitude"], ref.t_s, ok)
        err = ours - ref.values
        out["altitude"] = (ref.t_s[valid], err[valid])
    return out


def _valid_at(ts: FloatArray, flags: FloatArray, bit: int, t: FloatArray, ok: FloatArray) -> FloatArray:
    """Both bracketing recorded outputs carry the validity bit."""
    idx = np.clip(np.searchsorted(ts, t, side="right"), 1, max(ts.size - 1, 1))
    good = (flags & bit) != 0
    res: FloatArray = ok & good[idx - 1] & good[idx]
    return res


def altitude_offset(t: FloatArray, err: FloatArray) -> float:
    if err.size == 0:
        return 0.0
    first = t < t[0] + OFFSET_WINDOW_S
    return float(np.median(err[first]))


def phases(result: ReplayResult) -> list[tuple[str, float, float]]:
    """(label, start, end) from the log's arming and mode events: consecutive spans with one label merged,
    a label that comes back later numbered (``#1``, ``#2``)."""
    t0, t1 = result.t0_s, result.t_end_s
    if not result.events or t1 <= t0:
        return []
    armed: bool | None = None
    mode: str | None = None
    marks: list[tuple[float, str]] = []
    ordered = sorted(result.events, key=lambda e: e.t_s)
    first_arming = next((e.kind for e in ordered if e.kind in ("armed", "disarmed")), None)
    if first_arming is not None:
        armed = first_arming == "disarmed"  # before the first arming event: the opposite state
    for ev in ordered:
        if ev.kind in ("armed", "disarmed"):
            armed = ev.kind == "armed"
        elif ev.kind == "mode":
            mode = ev.value
        else:
            continue
        label = " ".join(
            s for s in ("armed" if armed else "disarmed" if armed is False else "", mode or "") if s
        )
        marks.append((max(ev.t_s, t0), label))
    out: list[tuple[str, float, float]] = []
    first_label = marks[0][1] if marks else ""
    if marks and marks[0][0] > t0:
        out.append(("before " + first_label, t0, marks[0][0]))
    for i, (ts, label) in enumerate(marks):
        te = marks[i + 1][0] if i + 1 < len(marks) else t1
        if te <= ts:
            continue
        if out and out[-1][0] == label:
            out[-1] = (label, out[-1][1], te)
        else:
            out.append((label, ts, te))
    return _numbered(out)


def _numbered(spans: list[tuple[str, float, float]]) -> list[tuple[str, float, float]]:
    """A label that comes back later ("armed STABILIZE", a crash, "armed STABILIZE" again) is numbered,
    "armed STABILIZE #1", "#2": the tables key rows by phase, and a repeat must not hide the first."""
    seen: dict[str, int] = {}
    for label, _, _ in spans:
        seen[label] = seen.get(label, 0) + 1
    k: dict[str, int] = {}
    out = []
    for label, a, b in spans:
        if seen[label] > 1:
            k[label] = k.get(label, 0) + 1
            label = f"{label} #{k[label]}"
        out.append((label, a, b))
    return out


def summary_rows(
    result: ReplayResult, recording_interval_s: float, window_s: tuple[float, float] | None = None
) -> list[Row]:
    rows: list[Row] = []
    lo, hi = (-math.inf, math.inf)
    if window_s is not None:
        lo, hi = result.t0_s + window_s[0], result.t0_s + window_s[1]
    phase_list = phases(result)
    for ref in result.references:
        errs = errors(result, ref, recording_interval_s)
        in_span = (ref.t_s >= max(lo, result.t0_s)) & (ref.t_s <= min(hi, result.t_end_s))
        span_n = int(in_span.sum())
        for q, (t, e) in errs.items():
            sel = (t >= lo) & (t <= hi)
            t, e = t[sel], e[sel]
            note = ""
            if q == "altitude" and not ref.truth and e.size:
                off = altitude_offset(t, e)
                e = e - off
                note = f"offset {off:+.2f} m removed"
            unit = "m" if q == "altitude" else "deg"
            rows.append(_row(ref.name, q, "all", t, e, span_n, unit, note))
            for label, ts, te in phase_list:
                m = (t >= ts) & (t < te)
                if m.sum() == 0:
                    continue
                pn = int((in_span & (ref.t_s >= ts) & (ref.t_s < te)).sum())
                rows.append(_row(ref.name, q, label, t[m], e[m], pn, unit, note))
    return rows


def _row(
    name: str, q: str, phase: str, t: FloatArray, e: FloatArray, span_n: int, unit: str, note: str
) -> Row:
    n = int(e.size)
    if n == 0:
        return Row(name, q, phase, 0, 0.0, math.nan, math.nan, math.nan, unit, note)
    return Row(
        name, q, phase, n, n / span_n if span_n else 0.0, float(np.sqrt(np.mean(e**2))),
        float(np.max(np.abs(e))), float(np.mean(e)), unit, note,
    )  # fmt: skip


def find_row(rows: list[Row], reference: str, quantity: str, phase: str = "all") -> Row | None:
    return next(
        (r for r in rows if r.reference == reference and r.quantity == quantity and r.phase == phase), None
    )


def format_table(rows: list[Row], phases_too: bool = True) -> str:
    """One line per reference and phase: roll, pitch, heading (deg) and altitude (m) RMSE / max / bias."""
    keyed: dict[tuple[str, str], dict[str, Row]] = {}
    for r in rows:
        if r.phase != "all" and not phases_too:
            continue
        keyed.setdefault((r.reference, r.phase), {})[r.quantity] = r
    head = (
        f"{'reference':26s} {'phase':22s} {'N':>6s} {'cov':>4s} | {'roll rmse/max/bias':>19s} | "
        f"{'pitch rmse/max/bias':>19s} | {'heading rmse/max/bias':>21s} | {'alt m rmse/max/bias':>20s}"
    )
    lines = [head, "-" * len(head)]

    def cell(r: Row | None, width: int) -> str:
        if r is None or r.n == 0:
            return f"{'-':>{width}s}"
        return f"{r.rmse:6.2f} {r.max_abs:6.2f} {r.bias:+6.2f}".rjust(width)

    for (ref, phase), qs in keyed.items():
        any_row = next(iter(qs.values()))
        lines.append(
            f"{ref[:26]:26s} {phase[:22]:22s} {any_row.n:6d} {any_row.coverage:4.0%} | "
            f"{cell(qs.get('roll'), 19)} | "
            f"{cell(qs.get('pitch'), 19)} | {cell(qs.get('heading'), 21)} | {cell(qs.get('altitude'), 20)}"
        )
    notes = sorted({f"{r.reference}: {r.note}" for r in rows if r.note and r.phase == "all"})
    lines += [f"  ({n})" for n in notes]
    return "\n".join(lines)


def sitl_metrics(result: ReplayResult, truth_csv: str | Path) -> Any:
    """The offline evaluation's own figures (``mav_ahrs.replay.sitl_eval.score``) for a replayed SITL tlog.

    Needs a replay recorded after every IMU sample (``rate_hz=0``): the truth file is at the IMU
    sample times, and ``score`` pairs them sample by sample, exactly as it does offline.
    """
    from types import SimpleNamespace

    from mav_ahrs.replay.sitl_eval import score

    with open(truth_csv) as fh:
        header = fh.readline().strip().split(",")
    data = np.loadtxt(truth_csv, delimiter=",", skiprows=1, ndmin=2)
    col = {n: i for i, n in enumerate(header)}
    sol = result.solution
    t_truth = data[:, col["t_s"]]
    idx = np.searchsorted(t_truth, sol.t_s - 1e-7)
    idx = np.clip(idx, 0, t_truth.size - 1)
    if sol.t_s.size == 0 or np.max(np.abs(t_truth[idx] - sol.t_s)) > 1e-5:
        raise ValueError(
            "sitl_metrics needs a replay recorded at every IMU sample (rate_hz=0) of a SITL tlog"
        )
    rows = data[idx]

    def cols(*names: str) -> FloatArray:
        return np.asarray(rows[:, [col[n] for n in names]], dtype=float)

    truth = SimpleNamespace(
        euler_rad=cols("roll_rad", "pitch_rad", "yaw_rad"),
        alt_m=rows[:, col["alt_m"]],
        vel_ned_m_s=cols("vn", "ve", "vd"),
        gyro_bias_rad_s=cols("gyro_bias_x", "gyro_bias_y", "gyro_bias_z"),
    )
    run = SimpleNamespace(truth=truth, scenario=Path(truth_csv).name.split(".")[0], seed=0)
    batch = SimpleNamespace(
        t_s=sol.t_s, flags=sol.flags, euler_rad=sol.euler_rad, altitude_amsl_m=sol.altitude_amsl_m,
        pressure_altitude_m=sol.pressure_altitude_m, climb_rate_m_s=sol.climb_rate_m_s,
        sigma_rpy_rad=sol.sigma_rpy_rad, gyro_bias_rad_s=sol.gyro_bias_rad_s,
    )  # fmt: skip
    return score(run, batch, label="replay")  # type: ignore[arg-type]  # duck-typed BatchResult
