#!/usr/bin/env python3
"""Per-IMU-sample CPU cost of the mav-ahrs estimator against three reference AHRS filters.

All filters get the same SITL data in the same run: ``sitl.simulate(scenario, seed)``, IMU at
200 Hz, magnetometer at 50 Hz (the barometer, 25 Hz, goes to our estimator only: the references
have no height channel). Each reference gets the data in its own units convention:

* ours ........ ``Estimator.push_imu`` (rad/s, m/s^2), ``push_mag`` (gauss), ``push_baro`` (Pa),
                interleaved by timestamp, then ``output(with_aid_status=False)`` once per IMU
                sample (the service at ``rates.attitude_hz`` = the IMU rate); a second row calls
                ``output`` at the service's default 50 Hz instead (the target is judged on the first);
* imufusion ... x-io Fusion ``Ahrs`` (deg/s, g, mag in arbitrary units), NED convention,
                ``update`` when a new magnetometer sample is due, ``update_no_magnetometer``
                otherwise;
* vqf ......... ``VQF(gyrTs, accTs, magTs)`` (rad/s, m/s^2, any mag unit), per-sample
                ``update(gyr, acc[, mag])``; its ``updateBatch`` (one C++ call for the whole
                record, mag = 0 between samples, which VQF ignores) is timed separately;
* madgwick .... ``ahrs.filters.Madgwick`` (rad/s, m/s^2, mag normalised), ``updateMARG`` when a
                new magnetometer sample is due, ``updateIMU`` otherwise.

Input conversion and filter construction happen outside the timed loop; only the loop is timed
(``time.perf_counter``). The figure is the best of ``--repeats`` runs, in microseconds per IMU
sample. A units sanity check (untimed, one extra pass per reference) reports each reference's
RMS tilt error against truth after its start-up transient: a wrong units convention shows up
there as a large error.

Prints: the estimator's filter rate and the IMU/mag/baro rates, one table (filter, us/sample,
ratio to imufusion, samples/s, tilt RMS), and whether our estimator meets its target of being
within 3x of imufusion. ``--profile`` adds a pyinstrument profile of our loop (text renderer,
call tree and the functions with most self time). ``--json PATH`` saves the figures.

Run (from the repository root):

    .venv/bin/python scripts/bench_speed.py                  # full 180 s maneuver, best of 3
    .venv/bin/python scripts/bench_speed.py --seconds 20 --repeats 1 --profile
    .venv/bin/python scripts/bench_speed.py --json out/bench_speed.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs import Estimator, EstimatorParams
from sitl import simulate

G0 = 9.80665  # m/s^2 per g (the unit imufusion wants)
TARGET_RATIO = 3.0  # ours must cost no more than this many times imufusion per sample
SERVICE_OUTPUT_HZ = 50.0  # rates.attitude_hz's default
CHECK_SKIP_S = 5.0  # start-up transient left out of the tilt check
IMU, MAG, BARO = 2, 0, 1  # at equal timestamps mag and baro go first, as in mav_ahrs.pipeline.batch


# ---------------------------------------------------------------------------- data preparation
class Data:
    """The run's streams, pre-converted once for every filter (outside any timed loop)."""

    def __init__(self, run: Any, seconds: float | None) -> None:
        imu_t = np.asarray(run.imu.t_s, dtype=float)
        mag_t = np.asarray(run.mag.t_s, dtype=float)
        baro_t = np.asarray(run.baro.t_s, dtype=float)
        end = math.inf if seconds is None else float(seconds)
        ni = int(np.searchsorted(imu_t, end, side="right"))
        nm = int(np.searchsorted(mag_t, end, side="right"))
        nb = int(np.searchsorted(baro_t, end, side="right"))
        self.imu_t = imu_t[:ni]
        self.gyro = np.ascontiguousarray(run.imu.gyro_rad_s[:ni], dtype=float)
        self.accel = np.ascontiguousarray(run.imu.accel_m_s2[:ni], dtype=float)
        self.mag_t = mag_t[:nm]
        self.mag = np.ascontiguousarray(run.mag.field_gauss[:nm], dtype=float)
        self.baro_t = baro_t[:nb]
        self.pressure = np.asarray(run.baro.pressure_pa[:nb], dtype=float)
        self.n = ni
        self.duration_s = float(self.imu_t[-1] - self.imu_t[0]) + float(np.median(np.diff(self.imu_t)))
        self.imu_rate_hz = 1.0 / float(np.median(np.diff(self.imu_t)))
        self.mag_rate_hz = 1.0 / float(np.median(np.diff(self.mag_t))) if nm > 1 else math.nan
        self.baro_rate_hz = 1.0 / float(np.median(np.diff(self.baro_t))) if nb > 1 else math.nan
        self.truth_quat = np.asarray(run.truth.quat_wxyz[:ni], dtype=float)

        # Our estimator: one time-ordered event list of plain Python tuples.
        gyro_l = [tuple(r) for r in self.gyro.tolist()]
        accel_l = [tuple(r) for r in self.accel.tolist()]
        mag_l = [tuple(r) for r in self.mag.tolist()]
        events = [(t, IMU, i) for i, t in enumerate(self.imu_t.tolist())]
        events += [(t, MAG, i) for i, t in enumerate(self.mag_t.tolist())]
        events += [(t, BARO, i) for i, t in enumerate(self.baro_t.tolist())]
        events.sort(key=lambda e: (e[0], e[1]))
        self.events: list[tuple[int, float, Any, Any]] = []
        for t, kind, i in events:
            if kind == IMU:
                self.events.append((IMU, t, gyro_l[i], accel_l[i]))
            elif kind == MAG:
                self.events.append((MAG, t, mag_l[i], None))
            else:
                self.events.append((BARO, t, float(self.pressure[i]), None))

        # References: the newest magnetometer sample not yet used, per IMU sample (or None).
        slot = np.searchsorted(self.imu_t, self.mag_t, side="left")  # first IMU sample at/after it
        mag_index: list[int | None] = [None] * ni
        for j, k in enumerate(slot.tolist()):
            if k < ni:
                mag_index[k] = j  # a later sample in the same IMU interval overwrites: newest wins
        self.mag_index = mag_index
        self.n_mag_used = sum(1 for j in mag_index if j is not None)


# ---------------------------------------------------------------------------- timed loops
def loop_ours(data: Data, site: Any, filter_rate_hz: float, output_every: int = 1) -> tuple[float, Estimator]:
    """``output_every``: call ``output`` after every n-th IMU sample (1: all; 4 at 200 Hz: the
    service's default 50 Hz ATTITUDE rate)."""
    est = Estimator(
        EstimatorParams(
            filter_rate_hz=filter_rate_hz,
            latitude_deg=site.latitude_deg,
            longitude_deg=site.longitude_deg,
            altitude_m=site.altitude_m,
        )
    )
    events = data.events
    push_imu, push_mag, push_baro, output = est.push_imu, est.push_mag, est.push_baro, est.output
    n = 0
    t0 = time.perf_counter()
    for kind, t, a, b in events:
        if kind == IMU:
            push_imu(t, a, b)
            n += 1
            if n == output_every:
                n = 0
                output(with_aid_status=False)
        elif kind == MAG:
            push_mag(t, a)
        else:
            push_baro(t, a)
    elapsed = time.perf_counter() - t0
    return elapsed, est


def _imufusion_inputs(data: Data) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray | None]]:
    gyro_deg = np.degrees(data.gyro)
    accel_g = data.accel / G0
    gyro_l = [np.ascontiguousarray(r) for r in gyro_deg]
    accel_l = [np.ascontiguousarray(r) for r in accel_g]
    mag_l = [None if j is None else np.ascontiguousarray(data.mag[j]) for j in data.mag_index]
    return gyro_l, accel_l, mag_l


def _make_imufusion(rate_hz: float) -> Any:
    import imufusion

    ahrs = imufusion.Ahrs()
    ahrs.set_settings(
        imufusion.AhrsSettings(sample_rate=rate_hz, convention=imufusion.CONVENTION_NED, gain=0.5)
    )
    return ahrs


def loop_imufusion(data: Data, record: bool = False) -> tuple[float, np.ndarray | None]:
    gyro_l, accel_l, mag_l = _imufusion_inputs(data)
    ahrs = _make_imufusion(data.imu_rate_hz)
    update, update_no_mag = ahrs.update, ahrs.update_no_magnetometer
    quats = np.zeros((data.n, 4)) if record else None
    t0 = time.perf_counter()
    if quats is None:
        for g, a, m in zip(gyro_l, accel_l, mag_l, strict=True):
            if m is None:
                update_no_mag(g, a)
            else:
                update(g, a, m)
    else:
        for i, (g, a, m) in enumerate(zip(gyro_l, accel_l, mag_l, strict=True)):
            if m is None:
                update_no_mag(g, a)
            else:
                update(g, a, m)
            quats[i] = ahrs.get_quaternion()
    return time.perf_counter() - t0, quats


def _make_vqf(data: Data) -> Any:
    from vqf import VQF

    ts = 1.0 / data.imu_rate_hz
    mag_ts = 1.0 / data.mag_rate_hz if math.isfinite(data.mag_rate_hz) else ts
    return VQF(ts, ts, mag_ts)


def loop_vqf(data: Data, record: bool = False) -> tuple[float, np.ndarray | None]:
    gyro_l = [np.ascontiguousarray(r) for r in data.gyro]
    accel_l = [np.ascontiguousarray(r) for r in data.accel]
    mag_l = [None if j is None else np.ascontiguousarray(data.mag[j]) for j in data.mag_index]
    vqf = _make_vqf(data)
    update = vqf.update
    quats = np.zeros((data.n, 4)) if record else None
    t0 = time.perf_counter()
    if quats is None:
        for g, a, m in zip(gyro_l, accel_l, mag_l, strict=True):
            if m is None:
                update(g, a)
            else:
                update(g, a, m)
    else:
        for i, (g, a, m) in enumerate(zip(gyro_l, accel_l, mag_l, strict=True)):
            if m is None:
                update(g, a)
            else:
                update(g, a, m)
            quats[i] = vqf.getQuat9D()
    return time.perf_counter() - t0, quats


def loop_vqf_batch(data: Data) -> tuple[float, np.ndarray]:
    mag_full = np.zeros((data.n, 3))  # VQF ignores [0, 0, 0] magnetometer samples
    for i, j in enumerate(data.mag_index):
        if j is not None:
            mag_full[i] = data.mag[j]
    gyro = np.ascontiguousarray(data.gyro)
    accel = np.ascontiguousarray(data.accel)
    vqf = _make_vqf(data)
    t0 = time.perf_counter()
    out = vqf.updateBatch(gyro, accel, mag_full)
    elapsed = time.perf_counter() - t0
    return elapsed, np.asarray(out["quat9D"])


def loop_madgwick(data: Data, record: bool = False) -> tuple[float, np.ndarray | None]:
    from ahrs.common.orientation import ecompass
    from ahrs.filters import Madgwick

    gyro_l = [np.ascontiguousarray(r) for r in data.gyro]
    accel_l = [np.ascontiguousarray(r) for r in data.accel]
    mag_l = [None if j is None else np.ascontiguousarray(data.mag[j]) for j in data.mag_index]
    filt = Madgwick(frequency=data.imu_rate_hz)
    # Initial attitude as the package's own batch mode does (accelerometer + magnetometer e-compass).
    q = np.asarray(ecompass(data.accel[0], data.mag[0], frame="NED", representation="quaternion"))
    update_imu, update_marg = filt.updateIMU, filt.updateMARG
    quats = np.zeros((data.n, 4)) if record else None
    t0 = time.perf_counter()
    for i, (g, a, m) in enumerate(zip(gyro_l, accel_l, mag_l, strict=True)):
        q = update_imu(q, g, a) if m is None else update_marg(q, g, a, m)
        if quats is not None:
            quats[i] = q
    return time.perf_counter() - t0, quats


# ---------------------------------------------------------------------------- checks and report
def _body_vertical(q: np.ndarray) -> np.ndarray:
    """Earth z axis in body axes (third row of the body->earth DCM) for (N, 4) wxyz quaternions."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    v = np.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], axis=1)
    norm: np.ndarray = np.linalg.norm(v, axis=1, keepdims=True)
    return v / norm


def tilt_rms_deg(data: Data, quats: np.ndarray) -> float:
    """RMS angle between estimated and true vertical, insensitive to z-up vs z-down earth frames."""
    est = _body_vertical(quats)
    tru = _body_vertical(data.truth_quat)
    cos = np.clip(np.abs(np.sum(est * tru, axis=1)), 0.0, 1.0)
    err = np.degrees(np.arccos(cos))
    keep = data.imu_t >= data.imu_t[0] + CHECK_SKIP_S
    if not np.any(keep):
        keep = np.ones_like(keep)
    return float(np.sqrt(np.mean(err[keep] ** 2)))


def best_of(repeats: int, fn: Callable[[], tuple[float, Any]]) -> tuple[float, Any]:
    best, last = math.inf, None
    for _ in range(repeats):
        elapsed, last = fn()
        best = min(best, elapsed)
    return best, last


def _self_times(frame: Any, acc: dict[str, float]) -> None:
    """Aggregate pyinstrument self time per function over the whole (unprocessed) call tree."""
    if not frame.is_synthetic:
        cls = frame.class_name
        name = f"{cls}.{frame.function}" if cls else frame.function
        key = f"{name}  {frame.file_path_short}:{frame.line_no}"
        acc[key] = acc.get(key, 0.0) + frame.total_self_time
    for child in frame.children:
        _self_times(child, acc)


def run_profile(data: Data, site: Any, filter_rate_hz: float, lines: int, top: int = 20) -> str:
    from pyinstrument import Profiler

    profiler = Profiler(interval=0.0005)
    profiler.start()
    loop_ours(data, site, filter_rate_hz)
    profiler.stop()
    tree = profiler.output_text(unicode=True, color=False, show_all=False).splitlines()
    out = ["", f"pyinstrument profile of our loop (call tree, first {lines} lines):"]
    out += tree[:lines]
    if len(tree) > lines:
        out.append(f"  ... ({len(tree) - lines} more lines)")
    root = profiler.last_session.root_frame() if profiler.last_session else None
    if root is not None:
        acc: dict[str, float] = {}
        _self_times(root, acc)
        total = sum(acc.values()) or 1.0
        out += ["", f"functions by self time (top {top}, whole tree):"]
        for key, sec in sorted(acc.items(), key=lambda kv: -kv[1])[:top]:
            out.append(f"  {sec:7.3f} s {100 * sec / total:5.1f}%  {key}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="maneuver", help="SITL scenario (default maneuver)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", "-n", type=int, default=3, help="best of N timed runs (default 3)")
    ap.add_argument("--seconds", type=float, default=None, help="use only the first S seconds of data")
    ap.add_argument(
        "--filter-rate", type=float, default=EstimatorParams().filter_rate_hz, help="estimator filter_rate_hz"
    )
    ap.add_argument("--profile", action="store_true", help="profile our loop with pyinstrument")
    ap.add_argument("--profile-lines", type=int, default=60, help="call-tree lines to print")
    ap.add_argument("--no-check", action="store_true", help="skip the untimed units/tilt check")
    ap.add_argument("--json", type=Path, default=None, metavar="PATH", help="save the figures as JSON")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    run = simulate(args.scenario, seed=args.seed)
    data = Data(run, args.seconds)
    if data.n < 2:
        ap.error("--seconds leaves fewer than 2 IMU samples")
    site = run.site

    print(f"mav-ahrs speed benchmark: scenario {args.scenario!r} seed {args.seed}, "
          f"{data.duration_s:.1f} s of data, {data.n} IMU samples, best of {args.repeats}")
    print(f"IMU {data.imu_rate_hz:.0f} Hz, mag {data.mag_rate_hz:.0f} Hz, baro {data.baro_rate_hz:.0f} Hz; "
          f"our estimator filter_rate {args.filter_rate:.0f} Hz "
          f"(covariance + aids every {data.imu_rate_hz / args.filter_rate:.0f} IMU samples)")
    print(f"Python {platform.python_version()} on {platform.machine()}; references get "
          f"{data.n_mag_used} magnetometer updates")

    rows: list[dict[str, Any]] = []

    def add(name: str, api: str, seconds: float, quats: np.ndarray | None, note: str = "") -> None:
        us = seconds / data.n * 1e6
        rows.append({
            "filter": name,
            "api": api,
            "us_per_sample": us,
            "samples_per_s": data.n / seconds,
            "tilt_rms_deg": tilt_rms_deg(data, quats) if quats is not None else None,
            "note": note,
        })

    sec, est = best_of(args.repeats, lambda: loop_ours(data, site, args.filter_rate))
    counters = est.counters
    add("mav_ahrs (ours)", "push_imu/mag/baro + output", sec, None,
        "ours: accuracy is scored by mav_ahrs.replay.sitl_eval, not here")
    every = max(1, round(data.imu_rate_hz / SERVICE_OUTPUT_HZ))
    sec_50, _ = best_of(args.repeats, lambda: loop_ours(data, site, args.filter_rate, every))
    add("ours, output 50Hz", f"the same, output every {every}th sample", sec_50, None,
        f"ours with output() at the service's default ATTITUDE rate ({SERVICE_OUTPUT_HZ:g} Hz); the "
        "target is judged on the row above")
    for name, api, fn in (
        ("imufusion", "Ahrs.update[_no_magnetometer]", loop_imufusion),
        ("vqf", "VQF.update (per sample)", loop_vqf),
        ("ahrs Madgwick", "updateMARG / updateIMU", loop_madgwick),
    ):
        sec, _ = best_of(args.repeats, lambda fn=fn: fn(data))
        quats = None if args.no_check else fn(data, record=True)[1]
        add(name, api, sec, quats)
    sec, q_batch = best_of(args.repeats, lambda: loop_vqf_batch(data))
    add("vqf batch", "VQF.updateBatch (one call)", sec, None if args.no_check else q_batch,
        "vqf batch: one C++ call for the whole record, not per-sample; for scale only")

    ref = next(r for r in rows if r["filter"] == "imufusion")["us_per_sample"]
    for r in rows:
        r["ratio_to_imufusion"] = r["us_per_sample"] / ref

    print()
    head = f"{'filter':<17} {'us/sample':>10} {'x imufusion':>12} {'samples/s':>12} {'tilt RMS':>9}  api"
    print(head)
    print("-" * (len(head) + 24))
    notes: list[str] = []
    for r in rows:
        tilt = f"{r['tilt_rms_deg']:.2f} deg" if r["tilt_rms_deg"] is not None else "-"
        mark = ""
        if r["note"]:
            notes.append(r["note"])
            mark = f" [{len(notes)}]"
        print(
            f"{r['filter']:<17} {r['us_per_sample']:>10.2f} {r['ratio_to_imufusion']:>11.1f}x "
            f"{r['samples_per_s']:>12,.0f} {tilt:>9}  {r['api']}{mark}"
        )
    for k, note in enumerate(notes, 1):
        print(f"  [{k}] {note}")
    print(
        f"  tilt RMS: untimed check pass, angle between estimated and true vertical after "
        f"t = {CHECK_SKIP_S:.0f} s (the references estimate no accelerometer bias, so the simulated "
        f"turn-on bias shows up here)"
    )

    ours = rows[0]
    met = ours["ratio_to_imufusion"] <= TARGET_RATIO
    budget = ours["us_per_sample"] * data.imu_rate_hz / 1e6
    print()
    print(f"target: ours within {TARGET_RATIO:.0f}x of imufusion per IMU sample -> "
          f"{ours['ratio_to_imufusion']:.1f}x: {'MET' if met else 'NOT MET'}")
    print(f"ours at {data.imu_rate_hz:.0f} Hz uses {100 * budget:.1f}% of one core on this machine; "
          f"filter steps {counters.get('filter_steps')}, IMU accepted {counters.get('imu_accepted')}, "
          f"mag accepted {counters.get('mag_accepted')}, baro accepted {counters.get('baro_accepted')}")

    if args.profile:
        print(run_profile(data, site, args.filter_rate, args.profile_lines))

    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {
            "scenario": args.scenario,
            "seed": args.seed,
            "seconds_of_data": data.duration_s,
            "imu_samples": data.n,
            "repeats": args.repeats,
            "imu_rate_hz": data.imu_rate_hz,
            "mag_rate_hz": data.mag_rate_hz,
            "baro_rate_hz": data.baro_rate_hz,
            "filter_rate_hz": args.filter_rate,
            "python": platform.python_version(),
            "machine": platform.machine(),
            "target_ratio_to_imufusion": TARGET_RATIO,
            "target_met": met,
            "estimator_counters": counters,
            "rows": rows,
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
