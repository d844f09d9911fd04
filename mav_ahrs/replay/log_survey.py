"""A look at the start of a log before its replay (the survey): which streams carry the sensors, the
date, the IMU rate; and what the replay is set up with from it (streams, estimator params, site and
date notes, the verdict on the IMU stream)."""

from __future__ import annotations

import dataclasses
import math
from array import array
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.core import kernels
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.wmm import decimal_year
from mav_ahrs.io import imu_blend
from mav_ahrs.io.logs.records import Item
from mav_ahrs.io.mavlink.decode import IngestConfig
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample, Position, plausible_position
from mav_ahrs.replay.results import ReplayOptions, Series, Verdict, imu_verdict
from mav_ahrs.replay.series import load_truth, truth_path_for

SURVEY_MAX_BYTES = 64 << 20
SURVEY_IMU_SPAN_S = 60.0  # and twice that without a 3-D fix
SURVEY_MAX_ITEMS = 250_000  # items kept from the survey for the replay (~50 MB at most)


@dataclass
class Survey:
    imu_times: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    imu_accel_sum: dict[str, list[float]] = field(default_factory=lambda: defaultdict(lambda: [0.0] * 3))
    """Per IMU stream, the sum of its finite specific forces over the survey (the blend's agreement
    check), and how many there were."""
    imu_accel_n: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    mag_sources: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    baro_sources: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    position: Position | None = None
    unix_time_s: float | None = None
    notes: list[str] = field(default_factory=list)
    kept_at: array[int] = field(default_factory=lambda: array("q"))
    """With ``keep``: the source's byte position after each kept item (the replay's progress)."""
    bytes_read: int = 0
    """The source's byte position where the survey stopped."""


def survey(
    items: Iterator[Item],
    bytes_consumed: Callable[[], int],
    keep: list[Item] | None = None,
    max_bytes: int = SURVEY_MAX_BYTES,
    imu_span_s: float = SURVEY_IMU_SPAN_S,
    max_items: int = SURVEY_MAX_ITEMS,
) -> Survey:
    """Survey the start of a log's item stream. With ``keep``, the items read are appended to it, so
    that the replay goes on from the same iterator without decoding them twice."""
    sv = Survey()
    t_first: float | None = None
    t_last = 0.0
    for item in items:
        if keep is not None:
            keep.append(item)
            sv.kept_at.append(bytes_consumed())
            if len(keep) >= max_items:
                break
        if isinstance(item, ImuSample):
            sv.imu_times[item.source].append(item.t_s)
            if all(map(math.isfinite, item.accel_m_s2)):  # one NaN would make any mean "agree"
                acc = sv.imu_accel_sum[item.source]
                for k in range(3):
                    acc[k] += item.accel_m_s2[k]
                sv.imu_accel_n[item.source] += 1
            t_first = item.t_s if t_first is None else t_first
            t_last = item.t_s
        elif isinstance(item, MagSample):
            sv.mag_sources[item.source] += 1
        elif isinstance(item, BaroSample):
            sv.baro_sources[item.source] += 1
        elif (
            isinstance(item, Position)
            and item.fix_3d
            and sv.position is None
            and plausible_position(item.lat_deg, item.lon_deg)
        ):
            sv.position = item
            if item.unix_time_s is not None:
                sv.unix_time_s = item.unix_time_s - item.t_s
        span = t_last - t_first if t_first is not None else 0.0
        if span >= imu_span_s:
            break
        if bytes_consumed() > max_bytes:
            break
    sv.bytes_read = bytes_consumed()
    return sv


FAST_MIN_IMU_SAMPLES = 200_000
"""``kernels="auto"``: below this many IMU samples (estimated from the survey) the compiled kernels'
load time (~0.5 s with the cache warm, numba's 120-150 MB) is not paid back by their ~5 us per sample
(measured with scripts/bench_replay.py: slower on the 12-16 k-sample real logs, faster on 360 k)."""


def estimated_imu_samples(sv: Survey, file_bytes: int) -> int:
    """The log's IMU samples, extrapolated from the survey's share of the file."""
    n = max((len(t) for t in sv.imu_times.values()), default=0)
    if sv.bytes_read <= 0:
        return n
    return int(n * max(file_bytes, sv.bytes_read) / sv.bytes_read)


def auto_kernels(sv: Survey, file_bytes: int) -> str:
    """Choose and select the kernels for ``kernels="auto"``; the note says which and why."""
    n = estimated_imu_samples(sv, file_bytes)
    if n < FAST_MIN_IMU_SAMPLES:
        kernels.select("numpy")
        return f"kernels: numpy (about {n} IMU samples: too few for the compiled kernels to pay back)"
    if not kernels.numba_installed():
        kernels.select("numpy")
        return 'kernels: numpy (numba is not installed: pip install "mav-ahrs[fast]")'
    kernels.select("numba")
    return f"kernels: numba (about {n} IMU samples)"


def _pick(label: str | None, available: Iterable[str], what: str) -> str | None:
    names = sorted(available)
    if label is not None:
        if label not in names:
            raise ValueError(f"{what} {label!r} is not in the log (it has {', '.join(names) or 'none'})")
        return label
    if not names:
        return None
    return next((n for n in names if n.endswith("[0]")), names[0])


def _sampled_together(sv: Survey, a: str, b: str) -> bool:
    ta, tb = sv.imu_times.get(a, []), sv.imu_times.get(b, [])
    n = min(len(ta), len(tb))
    return n >= 10 and abs(len(ta) - len(tb)) <= 2 and ta[:n] == tb[:n]


def _pick_imu(label: str | None, sv: Survey, blend_by_default: bool) -> tuple[str | None, list[str]]:
    """The IMU stream, and notes. A .bin with IMUs sampled together replays their blend by default
    (mav_ahrs.io.imu_blend), of those whose tilt agrees with the primary's; ``A+B`` asks for one."""
    if label is not None and imu_blend.SEPARATOR in label:
        names = imu_blend.members(label)
        for name in names:
            _pick(name, sv.imu_times, "IMU")
        apart = [n for n in names[1:] if not _sampled_together(sv, names[0], n)]
        if apart:
            raise ValueError(f"IMU blend {label!r}: {', '.join(apart)} is not sampled with {names[0]}")
        return imu_blend.blend_label(names), [f"IMU: {imu_blend.blend_label(names)} blended, as asked"]
    primary = _pick(label, sv.imu_times, "IMU")
    if label is not None or primary is None or not blend_by_default:
        return primary, []
    together = [n for n in sorted(sv.imu_times) if n != primary and _sampled_together(sv, primary, n)]
    if not together:
        return primary, []
    n_finite = sv.imu_accel_n
    means = {n: [x / n_finite[n] for x in sv.imu_accel_sum[n]] for n in [primary, *together] if n_finite[n]}
    if primary not in means:
        return primary, []
    chosen, left_out = imu_blend.agreeing_members(primary, together, means)
    if len(chosen) == 1:
        return primary, [f"IMU: {primary} alone ({'; '.join(left_out)})"]
    label = imu_blend.blend_label(chosen)
    why = f"; {'; '.join(left_out)}, left out" if left_out else ""
    note = f"IMU: {label} blended (sampled together, their tilt agrees{why}); --imu {primary} replays one"
    return label, [note]


def _split_overrides(overrides: Iterable[str]) -> tuple[list[str], set[str]]:
    keys = set()
    for text in overrides:
        key, sep, _ = text.partition("=")
        if not sep or not key.strip().startswith(("estimator.", "ingest.")):
            raise ValueError(f"--set {text!r}: expected estimator.KEY=VALUE or ingest.KEY=VALUE")
        keys.add(key.strip())
    return list(overrides), keys


def configs_from_overrides(overrides: Iterable[str]) -> tuple[EstimatorParams, IngestConfig, set[str]]:
    from mav_ahrs.config import load_config

    sets, keys = _split_overrides(overrides)
    cfg = load_config(None, sets)
    return cfg.estimator, cfg.ingest, keys


@dataclass
class ReplaySetup:
    """What the survey decided: streams, the estimator's params, where the site and date come from."""

    imu: str | None
    mag: str | None
    baro: str | None
    params: EstimatorParams
    site_note: str
    date_note: str
    unix_s: float | None  # the recording's UNIX time (for the date of a learned site), if known
    truth: list[Series]
    verdict: Verdict
    median_imu_dt_s: float
    imu_notes: list[str] = field(default_factory=list)


def setup_from_survey(
    path: Path, fmt: str, opts: ReplayOptions, sv: Survey, tlog_unix: float | None
) -> ReplaySetup:
    """Streams, site and date from the survey. A site comes from the configuration (``--set``) or a
    SITL truth file; otherwise it is learned from the fixes as they come, by the live service's rule
    (mav_ahrs.pipeline), so that a log replays as it was flown."""
    user_params, _, user_keys = configs_from_overrides(opts.overrides)
    truth_file = truth_path_for(path) if opts.truth and fmt == "tlog" else None
    truth_series: list[Series] = []
    site_note = "unknown (no GNSS fix in the log): no earth rate, normal gravity at 45 deg, magnetic heading"
    site: tuple[float, float, float] | None = None
    if truth_file is not None and sv.position is None:
        att, alt, site = load_truth(truth_file)
        truth_series = [att, alt]
        site_note = f"{site[0]:.5f}, {site[1]:.5f}, {site[2]:.0f} m from the truth file {truth_file.name}"
    elif truth_file is not None:
        att, alt, _ = load_truth(truth_file)
        truth_series = [att, alt]
    unix = sv.unix_time_s if sv.unix_time_s is not None else tlog_unix
    year = decimal_year(unix) if unix is not None else None
    date_note = "unknown: the magnetic model's default date" if year is None else f"{year:.2f}"
    if year is not None:
        date_note += " (GNSS time)" if sv.unix_time_s is not None else " (ground-station clock of the tlog)"
    base: dict[str, Any] = {}
    if site is not None:
        base.update(latitude_deg=site[0], longitude_deg=site[1], altitude_m=site[2])
    if year is not None:
        base["decimal_year"] = year
    base = {k: v for k, v in base.items() if f"estimator.{k}" not in user_keys}
    params = dataclasses.replace(user_params, **base)
    if any(k in user_keys for k in ("estimator.latitude_deg", "estimator.longitude_deg")):
        site_note = "from --set"
    imu_label, imu_notes = _pick_imu(opts.imu, sv, blend_by_default=fmt == "bin")
    # Sparse verdict from the survey (a blend's instants are its first member's).
    first = imu_blend.members(imu_label)[0] if imu_label else None
    t_imu = np.asarray(sv.imu_times.get(first, []) if first else [], dtype=float)
    dt_imu = np.diff(t_imu)
    dt_imu = dt_imu[dt_imu > 0]
    med_imu = float(np.median(dt_imu)) if dt_imu.size else math.inf
    verdict = imu_verdict(imu_label, int(t_imu.size), med_imu, params, opts.min_imu_rate_hz)
    p = sv.position
    if not verdict.ok and p is not None and not params.site_known:  # no estimator: the site as reported
        params = dataclasses.replace(
            params, latitude_deg=p.lat_deg, longitude_deg=p.lon_deg, altitude_m=p.alt_m
        )
        site_note = f"{p.lat_deg:.5f}, {p.lon_deg:.5f}, {p.alt_m:.0f} m from the first 3-D fix ({p.source})"
    return ReplaySetup(
        imu=imu_label,
        mag=_pick(opts.mag, sv.mag_sources, "magnetometer"),
        baro=_pick(opts.baro, sv.baro_sources, "barometer"),
        params=params,
        site_note=site_note,
        date_note=date_note,
        unix_s=unix if year is not None else None,
        truth=truth_series,
        verdict=verdict,
        median_imu_dt_s=med_imu,
        imu_notes=imu_notes,
    )
