"""``mav-ahrs calibrate mag|accel|thermal|gyro|show``: fit from a SITL scenario or a log, print the
report and pass/fail, and write the calibration store.

Exit status: 0 the fit passed (and was written), 1 it failed (nothing written unless ``--force``),
2 bad input (no data, unreadable file, a refused existing ``--out`` file).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mav_ahrs.calibration.accel import STANDARD_GRAVITY, find_static_windows, fit_six_position
from mav_ahrs.calibration.mag import fit_mag
from mav_ahrs.calibration.store import CalibrationError, CalibrationRecord, load_calibration, save_calibration
from mav_ahrs.calibration.thermal import fit_thermal_bias, gyro_bias_at_rest
from mav_ahrs.config import StartupError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SensorData:
    """The streams a calibration needs, from wherever they came."""

    label: str
    imu_t_s: FloatArray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    temperature_c: FloatArray  # NaN where the source has none
    mag_t_s: FloatArray
    mag_gauss: FloatArray
    field_strength_gauss: float | None = None
    gravity_m_s2: float | None = None
    gyro_reference_rad_s: FloatArray | None = None  # the true rate (SITL truth: the bench's known attitude)
    accel_reference_m_s2: FloatArray | None = None


def load_sitl(name: str, seed: int, duration_s: float | None = None) -> SensorData:
    import sitl
    from mav_ahrs.core.earth import normal_gravity

    run = sitl.simulate(name, seed=seed, duration_s=duration_s)
    return SensorData(
        label=f"sitl:{name} seed {seed}",
        imu_t_s=np.asarray(run.imu.t_s, dtype=float),
        gyro_rad_s=np.asarray(run.imu.gyro_rad_s, dtype=float),
        accel_m_s2=np.asarray(run.imu.accel_m_s2, dtype=float),
        temperature_c=np.asarray(run.imu.temperature_c, dtype=float),
        mag_t_s=np.asarray(run.mag.t_s, dtype=float),
        mag_gauss=np.asarray(run.mag.field_gauss, dtype=float),
        field_strength_gauss=float(run.site.field_strength_gauss),
        gravity_m_s2=normal_gravity(math.radians(run.site.latitude_deg), run.site.altitude_m),
        gyro_reference_rad_s=np.asarray(run.truth.gyro_rad_s, dtype=float),
        accel_reference_m_s2=np.asarray(run.truth.accel_m_s2, dtype=float),
    )


def load_log(
    path: str | Path, imu_message: str = "RAW_IMU", imu: str | None = None, mag: str | None = None
) -> SensorData:
    """IMU and mag samples of any log replay reads (.tlog, DataFlash .bin, PX4 .ulg, told apart by
    content), through replay's own readers: the same units, the same stream labels, held compass
    values left out. ``imu`` / ``mag``: the stream by label (``IMU[1]``, ``MAG[0]``, ``RAW_IMU[0]``);
    by default instance 0, else the stream with the most samples."""
    from collections import defaultdict

    from mav_ahrs.io.logs import detect_format, open_source
    from mav_ahrs.io.mavlink.decode import IngestConfig
    from mav_ahrs.io.samples import ImuSample, MagSample

    fmt = detect_format(path)
    imus: dict[str, list[tuple[float, ...]]] = defaultdict(list)
    mags: dict[str, list[tuple[float, ...]]] = defaultdict(list)
    for item in open_source(Path(path), fmt, IngestConfig(imu_message=imu_message)):
        if isinstance(item, ImuSample):
            temp = math.nan if item.temperature_c is None else item.temperature_c
            imus[item.source].append((item.t_s, *item.gyro_rad_s, *item.accel_m_s2, temp))
        elif isinstance(item, MagSample) and not item.held:
            mags[item.source].append((item.t_s, *item.field_gauss))
    imu_label, mag_label = _pick(imus, imu, "IMU"), _pick(mags, mag, "magnetometer")
    a = np.array(imus.get(imu_label or "", []), dtype=float).reshape(-1, 8)
    m = np.array(mags.get(mag_label or "", []), dtype=float).reshape(-1, 4)
    label = f"{path} ({fmt}: {imu_label or 'no IMU'} {len(a)} samples, {mag_label or 'no mag'} {len(m)})"
    return SensorData(label, a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7], m[:, 0], m[:, 1:4])


load_tlog = load_log  # the old name: it read .tlog only


def _pick(streams: dict[str, list[tuple[float, ...]]], label: str | None, what: str) -> str | None:
    """The stream to calibrate: ``label`` (ValueError naming those the log has if it lacks it), else
    instance 0, else the one with the most samples; None if the log has none."""
    if label is not None:
        if label not in streams:
            have = ", ".join(sorted(streams)) or "none"
            raise ValueError(f"no {what} stream {label!r} in the log (it has: {have})")
        return label
    if not streams:
        return None
    zeros = [k for k in streams if k.endswith("[0]")]
    return max(zeros or streams, key=lambda k: len(streams[k]))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mav-ahrs calibrate", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    for name, hlp in (
        ("mag", "magnetometer hard + soft iron (ellipsoid fit) from a tumble through all orientations"),
        ("accel", "accelerometer bias, scale and misalignment from six static axis-up/down poses"),
        ("thermal", "gyro and accel bias(T) polynomials from a stationary thermal run"),
        ("gyro", "gyro bias at rest from a stationary stretch"),
    ):
        s = sub.add_parser(name, help=hlp)
        src = s.add_mutually_exclusive_group(required=True)
        src.add_argument(
            "--from", dest="source", metavar="LOG_OR_SITL", help="a .tlog, .bin or .ulg log, or sitl:SCENARIO"
        )
        src.add_argument("--sitl", metavar="SCENARIO", help="a SITL scenario (name or .toml)")
        s.add_argument("--seed", type=int, default=1, help="SITL seed (default 1)")
        s.add_argument("--duration", type=float, help="SITL duration, s (default: the scenario's)")
        s.add_argument("--imu-message", default="RAW_IMU", help="tlog IMU message (RAW_IMU, SCALED_IMU, ...)")
        s.add_argument("--imu", help="IMU stream by label, e.g. IMU[1] (default: instance 0), as replay's")
        s.add_argument("--mag", help="magnetometer stream by label, e.g. MAG[1] (default: instance 0)")
        s.add_argument("--out", required=True, help="calibration file (created, or its section replaced)")
        s.add_argument("--sensor-id", default="imu0", help="sensor identity stored and checked")
        s.add_argument("--date", help="calibration date, ISO 8601 (default: today, UTC)")
        s.add_argument("--new", action="store_true", help="start a new file instead of updating --out")
        s.add_argument("--force", action="store_true", help="write even if the fit fails")
        if name == "mag":
            s.add_argument("--field-gauss", type=float, help="expected field strength (default: SITL site)")
            s.add_argument(
                "--location",
                metavar="LAT,LON,ALT_M,YEAR",
                help="expected field strength from the WMM2025 at this place and date",
            )
        if name == "accel":
            s.add_argument(
                "--gravity", type=float, help="local gravity, m/s^2 (default: SITL site, else 9.80665)"
            )
        if name == "thermal":
            s.add_argument("--order", type=int, default=2, help="polynomial order (default 2)")
    show = sub.add_parser("show", help="verify a calibration file and print it")
    show.add_argument("file")
    show.add_argument("--sensor-id", help="refuse the file unless it is for this sensor")
    return p


def _field_from_location(spec: str) -> float:
    from mav_ahrs.core.wmm import geomagnetic_field

    lat, lon, alt, year = (float(x) for x in spec.split(","))
    return geomagnetic_field(lat, lon, alt, year).total_nt / 1e5


def _range(t: FloatArray) -> tuple[float, float] | None:
    ok = t[np.isfinite(t)]
    return (float(ok.min()), float(ok.max())) if ok.size else None


def _merge_range(a: tuple[float, float] | None, b: tuple[float, float] | None) -> tuple[float, float] | None:
    if a is None or b is None:
        return a or b
    return (min(a[0], b[0]), max(a[1], b[1]))


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.what == "show":
        return _show(args)
    try:
        if args.sitl or (args.source and args.source.startswith("sitl:")):
            data = load_sitl(args.sitl or args.source[5:], args.seed, args.duration)
        else:
            data = load_log(args.source, args.imu_message, args.imu, args.mag)
    except StartupError as exc:  # a missing extra (pyulog for .ulg): its one line
        print(f"mav-ahrs calibrate: {exc}", file=sys.stderr)
        return 1
    except (OSError, KeyError, ValueError) as exc:
        print(f"cannot read {args.sitl or args.source}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    date = args.date or _dt.datetime.now(_dt.UTC).date().isoformat()
    record = CalibrationRecord(sensor_id=args.sensor_id, date=date)
    if out.exists() and not args.new:
        try:
            record = replace(load_calibration(out, expected_sensor_id=args.sensor_id), date=date)
        except CalibrationError as exc:
            print(
                f"existing {out} is refused ({exc.reason}): {exc}; use --new to start a new file",
                file=sys.stderr,
            )
            return 2
    print(f"source: {data.label}")
    metrics = dict(record.metrics)
    source = dict(record.source)
    fit = {"mag": _fit_mag, "accel": _fit_accel, "gyro": _fit_gyro}.get(args.what, _fit_thermal)
    fitted = fit(args, data, record, metrics, source)
    if fitted is None:
        return 2
    record, passed = fitted
    record = replace(record, metrics=metrics, source=source)
    if not passed and not args.force:
        print(f"not written: the fit failed (use --force to write it anyway); {out} unchanged")
        return 1
    save_calibration(out, record)
    print(f"written: {out} (sensor {record.sensor_id}, {record.date})")
    return 0 if passed else 1


def _show(args: argparse.Namespace) -> int:
    try:
        rec = load_calibration(args.file, expected_sensor_id=args.sensor_id)
    except CalibrationError as exc:
        print(f"REFUSED ({exc.reason}): {exc}", file=sys.stderr)
        return 2
    import json

    print(json.dumps(rec.to_content(), indent=2, sort_keys=True))
    return 0


def _fit_mag(
    args: argparse.Namespace, data: SensorData, record: CalibrationRecord,
    metrics: dict[str, Any], source: dict[str, Any],
) -> tuple[CalibrationRecord, bool] | None:  # fmt: skip
    """Hard and soft iron.

    Fills ``metrics`` and ``source``; None: nothing to fit (said on stderr)."""
    if len(data.mag_gauss) == 0:
        print("no magnetometer samples in the source", file=sys.stderr)
        return None
    B = args.field_gauss
    if B is None and args.location:
        B = _field_from_location(args.location)
    if B is None:
        B = data.field_strength_gauss
    if B is None:
        print("note: no expected field strength (--field-gauss / --location): scale normalised to det S = 1")
    rep = fit_mag(data.mag_gauss, B)
    print(rep.text())
    passed = rep.passed and rep.calibration is not None
    if rep.calibration is not None:
        record = replace(record, mag=rep.calibration)
    metrics["mag"] = rep.metrics()
    source["mag"] = data.label
    return record, passed


def _fit_accel(
    args: argparse.Namespace, data: SensorData, record: CalibrationRecord,
    metrics: dict[str, Any], source: dict[str, Any],
) -> tuple[CalibrationRecord, bool] | None:  # fmt: skip
    """The six-position fit.

    Fills ``metrics`` and ``source``; None: nothing to fit (said on stderr)."""
    g = args.gravity or data.gravity_m_s2 or STANDARD_GRAVITY
    windows = find_static_windows(data.imu_t_s, data.gyro_rad_s, data.accel_m_s2, data.temperature_c)
    arep = fit_six_position(windows, g)
    print(arep.text())
    passed = arep.passed and arep.calibration is not None
    if arep.calibration is not None:
        record = replace(record, accel=arep.calibration)
    temps = [w.mean_temperature_c for w in arep.poses.values()]
    metrics["accel"] = {**arep.metrics(), "temperature_c": float(np.mean(temps)) if temps else math.nan}
    source["accel"] = data.label
    record = replace(
        record, temperature_range_c=_merge_range(record.temperature_range_c, _range(np.array(temps)))
    )
    return record, passed


def _fit_gyro(
    args: argparse.Namespace, data: SensorData, record: CalibrationRecord,
    metrics: dict[str, Any], source: dict[str, Any],
) -> tuple[CalibrationRecord, bool] | None:  # fmt: skip
    """The gyro bias at rest, over the longest stationary stretch.

    Fills ``metrics`` and ``source``; None: nothing to fit (said on stderr)."""
    windows = find_static_windows(data.imu_t_s, data.gyro_rad_s, data.accel_m_s2, data.temperature_c)
    if not windows:
        print(
            "no stationary stretch found (gyro below 3 deg/s, accel spread below 0.15 m/s^2)",
            file=sys.stderr,
        )
        return None
    w = max(windows, key=lambda x: x.end_s - x.start_s)
    sel = (data.imu_t_s >= w.start_s) & (data.imu_t_s <= w.end_s)
    ref = None if data.gyro_reference_rad_s is None else data.gyro_reference_rad_s[sel]
    b = gyro_bias_at_rest(data.gyro_rad_s[sel], ref)
    print(
        f"gyro bias at rest over {w.start_s:.1f}-{w.end_s:.1f} s (deg/s): "
        + " ".join(f"{math.degrees(x):+.4f}" for x in b)
    )
    print("  result               PASS")
    passed = True
    record = replace(record, gyro_bias_rad_s=(float(b[0]), float(b[1]), float(b[2])))
    metrics["gyro"] = {"duration_s": w.end_s - w.start_s}
    source["gyro"] = data.label
    return record, passed


def _fit_thermal(
    args: argparse.Namespace, data: SensorData, record: CalibrationRecord,
    metrics: dict[str, Any], source: dict[str, Any],
) -> tuple[CalibrationRecord, bool] | None:  # fmt: skip
    """Gyro and accel bias against temperature.

    Fills ``metrics`` and ``source``; None: nothing to fit (said on stderr)."""
    if not np.all(np.isfinite(data.temperature_c)):
        print("the IMU stream has no temperature", file=sys.stderr)
        return None
    g_ref = data.gyro_reference_rad_s
    a_ref = data.accel_reference_m_s2
    if a_ref is None:  # stationary: the true specific force is constant, of magnitude g
        mean = data.accel_m_s2.mean(axis=0)
        a_ref = mean / np.linalg.norm(mean) * (data.gravity_m_s2 or STANDARD_GRAVITY)
        print("note: no reference input: earth rate ignored (<= 15 deg/h); accel reference g along the mean")
    grep = fit_thermal_bias(data.imu_t_s, data.gyro_rad_s, data.temperature_c, g_ref, order=args.order)
    arep2 = fit_thermal_bias(data.imu_t_s, data.accel_m_s2, data.temperature_c, a_ref, order=args.order)
    tr = (grep.model.t_min_c, grep.model.t_max_c)
    print(f"thermal bias fit, order {args.order}, {tr[0]:.1f}..{tr[1]:.1f} degC")
    print(f"  gyro residual (1 s means, RMS)   {math.degrees(grep.residual_rms):.5f} deg/s")
    print(f"  accel residual (1 s means, RMS)  {arep2.residual_rms / 9.80665e-3:.3f} mg")
    passed = grep.passed and arep2.passed
    print(f"  result               {'PASS' if passed else 'FAIL'}")
    for r in (*grep.reasons, *arep2.reasons):
        print(f"    - {r}")
    record = replace(
        record,
        gyro_thermal=grep.model,
        accel_thermal=arep2.model,
        temperature_range_c=_merge_range(record.temperature_range_c, tr),
    )
    metrics["thermal"] = {**grep.metrics("gyro"), **arep2.metrics("accel")}
    source["thermal"] = data.label
    return record, passed


if __name__ == "__main__":
    sys.exit(main())
