"""One recorded log -> the same Estimator the live service runs -> arrays, references and input rates.

One streaming pass over the file (for a .tlog, after a look at its first seconds to choose which
messages carry the sensors):

1. **Survey** (the start of the stream: a minute of IMU data, or 64 MB): which instances carry the
   sensors, the date for the magnetic model, and the IMU rate. Its items are kept, so nothing is
   decoded twice.
2. **Replay**: every sample in time order through the sample pipeline the live service runs
   (:mod:`mav_ahrs.pipeline`: calibration, estimator, the site learned from the fixes as they come,
   the sample-time clock of the recording; for a .tlog through :class:`~mav_ahrs.io.mavlink.decode.Ingest`,
   as the service feeds it), the references kept as they come. A SITL truth file's first row is the
   site from the start when the log has no fix.

With two cores the decoding runs in a child process (:mod:`mav_ahrs.replay.background`) while this
one fuses.

Sparse input: when the chosen IMU stream's median interval is longer than the estimator's
``imu_max_dt_s`` or its rate is under ``min_imu_rate_hz`` (default 20 Hz), every interval would be
a time jump that the estimator refuses to integrate: the attitude could not follow the vehicle, and
any figure would describe the power-on alignment, not the flight. The estimator is then **not run**;
the verdict is printed and written in the report, and the references and input rates are still
reported (see docs/replay.md).

The parts: results.py (options and results), log_survey.py (the survey and the set-up from it),
replay_pass.py (the pass), series.py (the kept solution and references); their public names are
importable from here too.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.store import CalibrationError, load_calibration
from mav_ahrs.core import kernels
from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.wmm import decimal_year
from mav_ahrs.io import imu_blend
from mav_ahrs.io.logs import detect_format, open_source
from mav_ahrs.io.logs.records import Item
from mav_ahrs.io.mavlink.decode import IngestConfig
from mav_ahrs.replay import background
from mav_ahrs.replay.log_survey import (
    FAST_MIN_IMU_SAMPLES,
    SURVEY_IMU_SPAN_S,
    SURVEY_MAX_BYTES,
    SURVEY_MAX_ITEMS,
    ReplaySetup,
    Survey,
    auto_kernels,
    configs_from_overrides,
    estimated_imu_samples,
    setup_from_survey,
    survey,
)
from mav_ahrs.replay.replay_pass import ReplayPass
from mav_ahrs.replay.results import (
    AID_NAMES,
    MIN_IMU_RATE_HZ,
    ReplayOptions,
    ReplayResult,
    Series,
    Solution,
    StreamRates,
    Verdict,
    imu_verdict,
)
from mav_ahrs.replay.series import load_truth, truth_path_for

__all__ = [
    "AID_NAMES",
    "FAST_MIN_IMU_SAMPLES",
    "MIN_IMU_RATE_HZ",
    "SURVEY_IMU_SPAN_S",
    "SURVEY_MAX_BYTES",
    "SURVEY_MAX_ITEMS",
    "ReplayOptions",
    "ReplayResult",
    "Series",
    "Solution",
    "StreamRates",
    "Survey",
    "Verdict",
    "estimated_imu_samples",
    "iter_items",
    "load_truth",
    "replay_log",
    "survey",
    "truth_path_for",
]


# ---------------------------------------------------------------------------- replay
def replay_log(
    path: str | Path,
    opts: ReplayOptions | None = None,
    tap: Callable[[Item], None] | None = None,
    on_output: Callable[[EstimatorOutput], None] | None = None,
    on_message: Callable[[int, Any], None] | None = None,
) -> ReplayResult:
    """Replay one log. Raises only for a file that holds no usable data (or bad options).

    Hooks for the re-broadcast: ``tap(item)`` sees every item of the replay pass, ``on_output`` every
    recorded solution, ``on_message(wall_us, msg)`` every decoded MAVLink message of a .tlog.
    """
    opts = opts or ReplayOptions()
    path = Path(path)
    wall0, cpu0 = time.perf_counter(), _cpu_s()
    fmt = detect_format(path)
    _, user_ingest, user_keys = configs_from_overrides(opts.overrides)

    ingest_cfg: IngestConfig | None = None
    tlog_unix: float | None = None
    tlog_survey = None
    if fmt == "tlog":
        from mav_ahrs.io.logs.tlog import survey_tlog

        # Which messages carry the sensors shows in seconds; the site is the item survey's job.
        tsv = survey_tlog(path, SURVEY_MAX_BYTES, imu_span_s=10.0, wait_for_fix=False)
        ingest_over = {
            k.split(".", 1)[1]: getattr(user_ingest, k.split(".", 1)[1])
            for k in user_keys
            if k.startswith("ingest.")
        }
        opts, chosen = _tlog_streams(opts, tsv)
        ingest_cfg = tsv.ingest_config(**chosen, **ingest_over)
        tlog_survey = tsv
        if tsv.first_wall_us is not None and decimal_year(tsv.first_wall_us * 1e-6) is not None:
            tlog_unix = tsv.first_wall_us * 1e-6
        if tsv.unix_time_s:
            tlog_unix = tsv.unix_time_s
    use_background = opts.background
    if use_background is None:
        use_background = tap is None and on_message is None and background.available()
    # Started before the survey so that the child decodes while this process surveys.
    replay_source = background.BackgroundSource(path, fmt, ingest_cfg) if use_background else None
    if opts.kernels in ("numpy", "numba"):
        kernels.select(opts.kernels)  # compiled kernels load (numba: ~0.5 s) while the child decodes
    elif opts.kernels is None:
        kernels.load()
    try:
        result = _replay(path, fmt, opts, tap, on_output, on_message, ingest_cfg, tlog_unix, replay_source)
        if tlog_survey is not None:
            _sensor_warnings(result, tlog_survey.labels())
    finally:
        if replay_source is not None:
            replay_source.close()
    result.cpu_s = _cpu_s() - cpu0
    result.wall_s = time.perf_counter() - wall0
    return result


def _tlog_streams(opts: ReplayOptions, tsv: Any) -> tuple[ReplayOptions, dict[str, str]]:
    """--imu / --mag / --baro on a tlog: any stream the log has, by label (``RAW_IMU[0]``,
    ``HIGHRES_IMU``, ``SCALED_IMU2``, ``SCALED_PRESSURE``); canonical labels and ingest choices."""
    from mav_ahrs.io.logs.tlog import parse_stream_label, stream_label

    have = tsv.labels()
    chosen: dict[str, str] = {}
    canon: dict[str, str] = {}
    for role, what in (("imu", "IMU"), ("mag", "magnetometer"), ("baro", "barometer")):
        label = getattr(opts, role)
        if label is None:
            continue
        if role == "imu" and imu_blend.SEPARATOR in label:
            raise ValueError(
                f"IMU blend {label!r}: a blend needs IMUs sampled at the same instants (a DataFlash log's "
                "IMU instances); a tlog's IMU streams are not"
            )
        mtype, inst = parse_stream_label(label)
        lab = stream_label(mtype, inst)
        if lab not in have[role]:
            raise ValueError(f"{what} {label!r} is not in the log (it has {', '.join(have[role]) or 'none'})")
        chosen[role] = canon[role] = lab
    new = dataclasses.replace(opts, imu=canon.get("imu", opts.imu), mag=canon.get("mag", opts.mag))
    return dataclasses.replace(new, baro=canon.get("baro", opts.baro)), chosen


def _sensor_warnings(result: ReplayResult, labels: dict[str, list[str]]) -> None:
    """A sensor the log carries whose every sample was rejected (by ingest or by the estimator) is a
    loud warning with a named fault, never a quiet "none"."""
    rc, ec = result.reader_counters, result.estimator_counters
    for role, what in (("imu", "IMU"), ("mag", "magnetometer"), ("baro", "barometer")):
        rate = next((r for r in result.rates if r.name == role), None)
        emitted = rate.count if rate is not None else 0
        benign = (f"{role}_stale", f"{role}_held", "mag_unit_rescaled")
        reasons = {k: v for k, v in rc.items() if k.startswith(role + "_") and v and k not in benign}
        reasons.update({k: v for k, v in ec.items() if k.startswith(role + "_rejected") and v})
        accepted = ec.get(f"{role}_accepted", emitted) if result.verdict.ok else emitted
        source = result.streams.get(role, "-")
        where = source if source != "-" else ", ".join(labels.get(role, [])) or "-"
        if accepted == 0 and (labels.get(role) or reasons):
            why = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) or "no sample emitted"
            result.sensor_faults[f"{role.upper()}_ALL_REJECTED"] = int(sum(reasons.values()))
            result.warnings.append(
                f"{what}: every sample rejected ({where}: {why}); the solution runs without it"
            )
            continue
        aid = {"mag": 1, "baro": 2}.get(role)
        fused = result.solution.fused
        if aid is not None and accepted > 0 and fused.shape[0] and not fused[:, aid].any():
            result.sensor_faults[f"{role.upper()}_NEVER_FUSED"] = accepted
            result.warnings.append(
                f"{what}: {accepted} samples of {where} accepted but none ever fused "
                f"({AID_NAMES[aid]} gated or rejected throughout)"
            )


def _cpu_s() -> float:
    """CPU of this process and of its finished children (the background reader)."""
    import resource

    child = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + child.ru_utime + child.ru_stime


def _open(
    path: Path, fmt: str, on_message: Callable[[int, Any], None] | None,
    ingest_cfg: IngestConfig | None, replay_source: Any,
) -> tuple[Any, Iterator[Item], list[Item], Survey]:  # fmt: skip
    """The source, its item stream, the items the survey kept (to replay first) and the survey."""
    # One pass: the survey's items are kept and the replay goes on from the same stream. Only a
    # per-message hook (re-broadcast, tlog copy), called as messages are decoded, needs the survey
    # to read the start of the log on its own first, so that it sees the messages in step with us.
    kept: list[Item] = []
    source = replay_source if replay_source is not None else open_source(path, fmt, ingest_cfg)
    if on_message is not None and fmt == "tlog":
        first = open_source(path, fmt, ingest_cfg)
        sv = survey(iter(first), lambda: first.bytes_consumed)
        source.messages = on_message
        stream = iter(source)
    else:
        stream = iter(source)
        sv = survey(stream, lambda: source.bytes_consumed, keep=kept)
    return source, stream, kept, sv


def _replay(
    path: Path,
    fmt: str,
    opts: ReplayOptions,
    tap: Callable[[Item], None] | None,
    on_output: Callable[[EstimatorOutput], None] | None,
    on_message: Callable[[int, Any], None] | None,
    ingest_cfg: IngestConfig | None,
    tlog_unix: float | None,
    replay_source: Any,
) -> ReplayResult:
    notes: list[str] = []
    cal = Corrector()
    if opts.calibration is not None:
        try:  # refused as the service refuses it at power-on, but here it is the caller's error
            cal = Corrector.from_record(load_calibration(opts.calibration))
        except CalibrationError as exc:
            raise ValueError(str(exc)) from exc
        notes.append(f"calibration {opts.calibration} applied to the samples (as the live service does)")
    source, stream, kept, sv = _open(path, fmt, on_message, ingest_cfg, replay_source)
    if opts.kernels == "auto":
        notes.append(auto_kernels(sv, path.stat().st_size))
    setup = setup_from_survey(path, fmt, opts, sv, tlog_unix)
    notes += setup.imu_notes
    run = ReplayPass(setup, opts, cal, on_output)
    items = itertools.chain(kept, stream)
    if opts.progress is None:
        for item in items:
            if tap is not None:
                tap(item)
            run.item(item)
    else:
        tick = _progress_ticker(opts.progress, max(path.stat().st_size, 1))
        # The byte position after each item: the survey's record of the kept items, then the source's.
        at = itertools.chain(sv.kept_at, iter(lambda: source.bytes_consumed, -1))
        for item, pos in zip(items, at):  # noqa: B905 - `at` is endless; the items end the loop
            if tap is not None:
                tap(item)
            run.item(item)
            tick(pos)
        opts.progress(1.0)
    run.end()
    return _result(path, fmt, opts, source, setup, run, notes + run.notes + run.blend_notes())


PROGRESS_STEP = 0.01  # progress is reported at each 1 % of the log's bytes...
PROGRESS_EVERY_ITEMS = 1024  # ...and every so many items, so that a display by time gets its turn


def _progress_ticker(show: Callable[[float], None], total: int) -> Callable[[int], None]:
    """Call ``show(fraction of the log's bytes)`` at each 1 % and every PROGRESS_EVERY_ITEMS items: any
    log, however small, gets its steps (the display decides what to print: a bar, or a line per 10 %).
    The fraction stays below 1: 1.0 is the end of the pass, reported once, after the last item."""
    step = max(int(total * PROGRESS_STEP), 1)
    state = {"next": 0, "n": 0}

    def tick(pos: int) -> None:
        state["n"] += 1
        if pos >= state["next"] or state["n"] % PROGRESS_EVERY_ITEMS == 0:
            state["next"] = pos + step
            show(min(pos / total, 0.999))

    return tick


def _result(
    path: Path, fmt: str, opts: ReplayOptions, source: Any, setup: ReplaySetup, run: ReplayPass,
    notes: list[str],
) -> ReplayResult:  # fmt: skip
    """The replay's result, with the verdict over the whole log and the notes on what it saw."""
    est = run.est
    params = est.params if est is not None else setup.params  # with a site learned on the way
    references = run.refs.series() + setup.truth
    imu_t, mag_t, baro_t = run.imu_t, run.mag_t, run.baro_t
    for timing in (imu_t, mag_t, baro_t):
        timing.finish()
    if not (imu_t.count or mag_t.count or baro_t.count or references):
        st = source.stats
        raise ValueError(
            f"no usable data: {st.records} records read, {st.skipped} bad, {st.bytes_skipped} of "
            f"{st.bytes_total} bytes garbage, no sensor samples and no references"
        )
    # The verdict again over the whole log (the survey saw only its start).
    verdict = setup.verdict
    full = imu_verdict(
        setup.imu, imu_t.count, imu_t.percentile_dt_s(50.0) if imu_t.intervals else math.inf, params,
        opts.min_imu_rate_hz,
    )  # fmt: skip
    if verdict.ok and not full.ok:
        notes.append(f"over the whole log: {full.reason}")
    elif not verdict.ok:
        verdict = full if not full.ok else verdict
    labels = {"imu": setup.imu or "-", "mag": setup.mag or "-", "baro": setup.baro or "-"}
    notes += _log_notes(fmt, opts, source, params, labels["baro"], run)
    return ReplayResult(
        path=path,
        format=fmt,
        stats=source.stats,
        reader_counters=source.counters(),
        estimator_counters=dict(est.counters) if est is not None else {},
        params=params,
        site=run.site_note,
        date=setup.date_note,
        verdict=verdict,
        rates=[StreamRates.of(k, labels[k], t) for k, t in zip(labels, (imu_t, mag_t, baro_t), strict=True)],
        solution=run.rec.solution(),
        references=references,
        events=run.events,
        t0_s=run.t_first_imu if run.t_first_imu is not None else 0.0,
        t_end_s=run.t_last_imu,
        timing={"imu": imu_t, "mag": mag_t, "baro": baro_t},
        notes=notes,
        streams=labels,
        sensor_rates=run.sensor_rates,
        peers=run.peers.series(_declination_rad(params)) if run.peers is not None else {},
    )


def _log_notes(
    fmt: str, opts: ReplayOptions, source: Any, params: EstimatorParams, baro_label: str, run: ReplayPass
) -> list[str]:
    notes = []
    if fmt == "bin" and getattr(source, "params", {}).get("BARO_PRIMARY") and opts.baro is None:
        notes.append(
            f"BARO_PRIMARY={source.params['BARO_PRIMARY']:g}: the autopilot's primary baro is another "
            f"instance (ArduSub: the water-depth sensor); {baro_label} (air pressure) is used here."
        )
    trim = getattr(source, "params", {})
    if trim.get("AHRS_TRIM_X") or trim.get("AHRS_TRIM_Y"):
        notes.append(
            f"AHRS_TRIM_X/Y = {math.degrees(trim.get('AHRS_TRIM_X', 0.0)):.2f} / "
            f"{math.degrees(trim.get('AHRS_TRIM_Y', 0.0)):.2f} deg: ATT, AHR2 and EKF1 / NKF1 / XKF1 are "
            "logged in the trimmed vehicle frame; the trim is added back to their roll / pitch here, so that "
            "they compare with XKQ and this estimator in the IMU frame."
        )
    if not params.site_known:
        notes.append(
            "site unknown: our heading is magnetic, the autopilot's is true; the heading bias is about "
            "minus the local declination."
        )
    if getattr(source, "units_checked", None):
        notes.append("units: " + ", ".join(f"{k} {v}" for k, v in source.units_checked.items()))
    for key, rate in run.sensor_rates.items():
        notes.append(
            f"{key}: the sensor updates at {rate:.1f} Hz (from value changes); {run.held_n[key]} unchanged "
            "values kept as genuine readings, repeats within an update dropped"
        )
    rec = run.rec
    if rec.decimations:
        notes.append(
            f"long log: the kept solution was thinned {rec.decimations}x to bound memory; "
            f"it is sampled every {rec.interval:.3f} s"
        )
    return notes


def _declination_rad(params: EstimatorParams) -> float:
    """The WMM declination at the replay's site and date (0 with no site: all headings magnetic)."""
    if params.declination_deg is not None:
        return math.radians(params.declination_deg)
    if params.latitude_deg is None or params.longitude_deg is None:
        return 0.0
    from mav_ahrs.core.wmm import geomagnetic_field

    f = geomagnetic_field(
        params.latitude_deg, params.longitude_deg, params.altitude_m or 0.0, params.decimal_year
    )
    return math.radians(f.declination_deg)


def iter_items(path: str | Path) -> Iterator[Item]:
    """Every item of a log with the default stream choice (for tools and tests)."""
    path = Path(path)
    fmt = detect_format(path)
    cfg = None
    if fmt == "tlog":
        from mav_ahrs.io.logs.tlog import survey_tlog

        cfg = survey_tlog(path).ingest_config()
    yield from open_source(path, fmt, cfg)
