"""One recorded log -> the same Estimator the live service runs -> arrays, references and input rates.

One streaming pass over the file (for a .tlog, after a look at its first seconds to choose which
messages carry the sensors):

1. **Survey** (the start of the stream: a minute of IMU data, or 64 MB): which instances carry the
   sensors, the date for the magnetic model, and the IMU rate. Its items are kept, so nothing is
   decoded twice.
2. **Replay**: every sample in time order through the sample pipeline the live service runs
   (:mod:`mav_ahrs.pipeline`: calibration, estimator, the site learned from the fixes as they come,
   the sample-time clock of the recording; for a .tlog through :class:`~mav_ahrs.io.ingest.Ingest`,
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
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from array import array
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.store import CalibrationError, load_calibration
from mav_ahrs.core import kernels
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.wmm import decimal_year
from mav_ahrs.io.ingest import IngestConfig
from mav_ahrs.io.logs import detect_format, open_source
from mav_ahrs.io.logs.records import Event, Item, ReadStats, RefAltitude, RefAttitude
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample, Position
from mav_ahrs.pipeline import OutputHandler, SampleClock, SamplePipeline, SiteHooks, Taps
from mav_ahrs.replay import background
from mav_ahrs.replay.timing import StreamTiming
from mav_ahrs.survey import RELEARN_KM, Site, SiteLearner, plausible_position

MIN_IMU_RATE_HZ = 20.0
SURVEY_MAX_BYTES = 64 << 20
SURVEY_IMU_SPAN_S = 60.0  # and twice that without a 3-D fix
SURVEY_MAX_ITEMS = 250_000  # items kept from the survey for the replay (~50 MB at most)
AID_NAMES = ("gravity", "mag_heading", "baro_height")
FloatArray = np.ndarray


# ---------------------------------------------------------------------------- options
@dataclass(frozen=True)
class ReplayOptions:
    """How to replay. ``estimator`` / ``ingest`` are ``key=value`` overrides as ``mav-ahrs run --set``."""

    rate_hz: float = 50.0
    """Solution recording rate in sample time; 0 records after every IMU sample."""
    min_imu_rate_hz: float = MIN_IMU_RATE_HZ
    """Below this IMU rate the input is too sparse for inertial propagation (the estimator is not run)."""
    imu: str | None = None
    """IMU stream by its source label, e.g. ``IMU[1]`` (.bin); None: instance 0 / the survey's choice."""
    mag: str | None = None
    baro: str | None = None
    window_s: tuple[float, float] | None = None
    """Metrics over this span of seconds from the first IMU sample (plots show the whole log)."""
    overrides: tuple[str, ...] = ()
    """``estimator.key=value`` and ``ingest.key=value`` (TOML values), as in the service config."""
    truth: bool = True
    """Use ``NAME.truth.csv`` beside a SITL ``NAME.tlog`` as a reference (and its site)."""
    progress: Callable[[float], None] | None = None
    """Called with the fraction of the file read, now and then."""
    calibration: str | None = None
    """A calibration store file (docs/calibration.md) applied to the samples exactly as the live service
    applies it (gyro/accel with the IMU temperature, hard/soft iron): replay a raw factory recording."""
    background: bool | None = None
    """Decode in a second process while this one fuses (mav_ahrs.replay.background). None: when there
    are two cores, no per-message hook, and this is not a daemonic worker (a fleet's)."""
    compare: tuple[str, ...] = ()
    """Open filters run on the same samples beside ours (mav_ahrs.replay.compare): "vqf", "fusion"."""
    kernels: str | None = None
    """The filter's kernels: "numpy" (the reference), "numba" (compiled, the ``fast`` extra), "auto"
    (numba when the log is long enough to pay back their load time, FAST_MIN_IMU_SAMPLES, and numba
    is installed; else numpy), or None: as this process already chose (mav_ahrs.core.kernels.load)."""


# ---------------------------------------------------------------------------- results
@dataclass
class StreamRates:
    """Sample timing of one input stream (times from the autopilot's clock)."""

    name: str
    source: str
    count: int
    median_dt_s: float
    rate_hz: float
    p99_dt_s: float
    max_gap_s: float
    gaps: int  # intervals longer than the gap threshold
    gap_threshold_s: float
    gap_time_s: float

    @staticmethod
    def of(name: str, source: str, timing: StreamTiming) -> StreamRates:
        thr = timing.gap_threshold_s
        if timing.intervals == 0:
            return StreamRates(name, source, timing.count, math.nan, 0.0, math.nan, math.nan, 0, thr, 0.0)
        med = timing.percentile_dt_s(50.0)
        return StreamRates(
            name, source, timing.count, med, 1.0 / med, timing.percentile_dt_s(99.0), timing.max_dt_s,
            timing.gaps, thr, timing.gap_time_s,
        )  # fmt: skip


@dataclass
class Verdict:
    """Whether the inertial solution could be computed, and why not."""

    ok: bool
    reason: str  # "" when ok
    imu_source: str
    imu_rate_hz: float
    median_dt_s: float


@dataclass
class Series:
    """A reference time series. ``kind``: attitude (roll, pitch, yaw rad) or altitude (m)."""

    name: str
    kind: str
    t_s: FloatArray
    values: FloatArray  # (N, 3) attitude or (N,) altitude
    absolute: bool = True  # altitude: AMSL (else relative to its own zero)
    truth: bool = False


@dataclass
class Solution:
    """Our solution at the recorded instants."""

    t_s: FloatArray
    quat_wxyz: FloatArray  # (N, 4)
    euler_rad: FloatArray  # (N, 3)
    altitude_amsl_m: FloatArray
    altitude_relative_m: FloatArray
    climb_rate_m_s: FloatArray
    sigma_rpy_rad: FloatArray  # (N, 3)
    sigma_altitude_m: FloatArray
    gyro_bias_rad_s: FloatArray  # (N, 3)
    flags: FloatArray  # (N,) int64
    test_ratio: FloatArray  # (N, 3) gravity, mag_heading, baro_height (NaN: not active)
    fused: FloatArray  # (N, 3) bool: that aid fused at its latest observation

    @staticmethod
    def empty() -> Solution:
        z = np.zeros(0)
        z3 = np.zeros((0, 3))
        return Solution(
            z, np.zeros((0, 4)), z3, z, z, z, z3, z, z3, np.zeros(0, np.int64), z3, np.zeros((0, 3), bool)
        )


@dataclass
class ReplayResult:
    path: Path
    format: str
    stats: ReadStats
    reader_counters: dict[str, int]
    estimator_counters: dict[str, int]
    params: EstimatorParams | None
    site: str  # where the site came from
    date: str  # where the date came from
    verdict: Verdict
    rates: list[StreamRates]
    solution: Solution
    references: list[Series]
    events: list[Event]
    t0_s: float  # first IMU sample time (window origin)
    t_end_s: float
    timing: dict[str, StreamTiming]  # imu / mag / baro: rates, gaps, per-second counts (bounded)
    notes: list[str] = field(default_factory=list)
    streams: dict[str, str] = field(default_factory=dict)  # imu/mag/baro -> source label
    warnings: list[str] = field(default_factory=list)  # loud: printed, in summary.json, in faults.sqlite
    sensor_faults: dict[str, int] = field(default_factory=dict)  # e.g. MAG_ALL_REJECTED -> rejections
    sensor_rates: dict[str, float] = field(default_factory=dict)  # mag/baro true rate from value changes
    peers: dict[str, Any] = field(default_factory=dict)  # --compare: name -> compare.PeerSeries
    cpu_s: float = 0.0
    wall_s: float = 0.0


# ---------------------------------------------------------------------------- sources
@dataclass
class Survey:
    imu_times: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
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


def _auto_kernels(sv: Survey, file_bytes: int) -> str:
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


def _split_overrides(overrides: Iterable[str]) -> tuple[list[str], set[str]]:
    keys = set()
    for text in overrides:
        key, sep, _ = text.partition("=")
        if not sep or not key.strip().startswith(("estimator.", "ingest.")):
            raise ValueError(f"--set {text!r}: expected estimator.KEY=VALUE or ingest.KEY=VALUE")
        keys.add(key.strip())
    return list(overrides), keys


def _configs(overrides: Iterable[str]) -> tuple[EstimatorParams, IngestConfig, set[str]]:
    from mav_ahrs.config import load_config

    sets, keys = _split_overrides(overrides)
    cfg = load_config(None, sets)
    return cfg.estimator, cfg.ingest, keys


# ---------------------------------------------------------------------------- truth file
def truth_path_for(path: Path) -> Path | None:
    p = path.with_name(path.stem + ".truth.csv")
    return p if p.exists() else None


def load_truth(path: Path) -> tuple[Series, Series, tuple[float, float, float]]:
    """Our SITL's truth CSV: attitude and AMSL height at the IMU times, and the site (first row)."""
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    col = {name: i for i, name in enumerate(header)}
    need = ("t_s", "roll_rad", "pitch_rad", "yaw_rad", "lat_rad", "lon_rad", "alt_m")
    missing = [n for n in need if n not in col]
    if missing:
        raise ValueError(f"{path}: truth file lacks columns {missing}")
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=[col[n] for n in need], ndmin=2)
    t = data[:, 0]
    att = Series("truth", "attitude", t, data[:, 1:4], truth=True)
    alt = Series("truth.alt_m", "altitude", t, data[:, 6], absolute=True, truth=True)
    site = (math.degrees(data[0, 4]), math.degrees(data[0, 5]), float(data[0, 6]))
    return att, alt, site


# ---------------------------------------------------------------------------- recorder
# t, q(4), euler(3), alt amsl, alt rel, climb, sigma rpy(3), sigma alt, bias(3), flags, ratio(3), fused(3)
_WIDTH = 25


# The kept solution is bounded: past this many rows every other row is dropped and the recording
# interval doubles, so a day-long log costs the same memory as a three-hour one (~100 MB).
MAX_RECORDED_ROWS = 500_000


class _Recorder:
    """The kept solution, clocked by the pipeline's sample-time clock (the live service's schedule)."""

    def __init__(self, rate_hz: float, max_rows: int | None = None) -> None:
        interval = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.clock: SampleClock[str] = SampleClock({"record": interval}, ("record",))
        self.rows = array("d")  # _WIDTH doubles per recorded output: 200 bytes, no per-row objects
        self.max_rows = MAX_RECORDED_ROWS if max_rows is None else max_rows
        self.decimations = 0

    @property
    def interval(self) -> float:
        return self.clock.intervals["record"] or 0.0

    def on_output(self, out: EstimatorOutput, due: list[Any]) -> None:
        del due  # the recording is the clock's only output
        self.record(out)

    def record(self, out: EstimatorOutput) -> None:
        st = out.aid_status
        ratios = []
        fused = []
        for name in AID_NAMES:
            s = st.get(name)
            ratios.append(s.test_ratio if s is not None and s.active else math.nan)
            fused.append(1.0 if s is not None and s.fused else 0.0)
        self.rows.extend(
            (
                out.time_s, *out.quaternion_wxyz, *out.euler_rad, out.altitude_amsl_m,
                out.altitude_relative_m,
                out.climb_rate_m_s, out.sigma_roll_rad, out.sigma_pitch_rad, out.sigma_yaw_rad,
                out.sigma_altitude_m, *out.gyro_bias_rad_s, float(int(out.flags)), *ratios, *fused,
            )
        )  # fmt: skip
        if len(self.rows) > self.max_rows * _WIDTH:
            self._decimate()

    def _decimate(self) -> None:
        """Keep every other row, compacted in place a block at a time: no second copy of the rows."""
        view = np.frombuffer(self.rows, dtype=float).reshape(-1, _WIDTH)
        keep = (view.shape[0] + 1) // 2
        block = 8192
        for start in range(0, keep, block):
            stop = min(start + block, keep)
            # Sources (rows 2*start ...) lie at or beyond every row written so far.
            view[start:stop] = view[2 * start : 2 * stop : 2]
        t = view[:keep, 0].copy()
        del view  # an array.array cannot shrink while numpy looks at its buffer
        del self.rows[keep * _WIDTH :]
        self.decimations += 1
        if self.interval > 0.0:
            self.clock.intervals["record"] = self.interval * 2.0
        else:  # every sample until now: from here on, clocked at the kept rows' median interval
            self.clock.intervals["record"] = float(np.median(np.diff(t))) if t.size > 1 else 0.0
            self.clock.restart("record")

    def solution(self) -> Solution:
        if not self.rows:
            return Solution.empty()
        # A view, not a copy: the recorder is done, and a day-long log keeps ~100 MB of rows.
        a = np.frombuffer(self.rows, dtype=float).reshape(-1, _WIDTH)
        return Solution(
            t_s=a[:, 0], quat_wxyz=a[:, 1:5], euler_rad=a[:, 5:8], altitude_amsl_m=a[:, 8],
            altitude_relative_m=a[:, 9], climb_rate_m_s=a[:, 10], sigma_rpy_rad=a[:, 11:14],
            sigma_altitude_m=a[:, 14], gyro_bias_rad_s=a[:, 15:18], flags=a[:, 18].astype(np.int64),
            test_ratio=a[:, 19:22], fused=a[:, 22:25] > 0.5,
        )  # fmt: skip


TRUTH_SOURCES = ("SIMSTATE", "SIM_STATE", "SIM", "groundtruth")  # simulator truth in the logs


class _SeriesBuilder:
    def __init__(self) -> None:
        self.att: dict[str, array[float]] = defaultdict(lambda: array("d"))  # t, roll, pitch, yaw
        self.alt: dict[str, array[float]] = defaultdict(lambda: array("d"))  # t, alt
        self.alt_absolute: dict[str, bool] = {}

    def add(self, item: RefAttitude | RefAltitude) -> None:
        if isinstance(item, RefAttitude):
            self.att[item.source].extend((item.t_s, item.roll_rad, item.pitch_rad, item.yaw_rad))
        else:
            self.alt[item.source].extend((item.t_s, item.alt_m))
            self.alt_absolute[item.source] = item.absolute

    def series(self) -> list[Series]:
        out = []
        for name, rows in self.att.items():
            a = _time_sorted(np.frombuffer(rows, dtype=float).reshape(-1, 4))
            out.append(
                Series(name, "attitude", a[:, 0], a[:, 1:4], truth=name in TRUTH_SOURCES)
            )
        for name, alt_rows in self.alt.items():
            a = _time_sorted(np.frombuffer(alt_rows, dtype=float).reshape(-1, 2))
            truth = name.split(".")[0] in TRUTH_SOURCES
            absolute = self.alt_absolute[name]
            out.append(Series(name, "altitude", a[:, 0], a[:, 1], absolute=absolute, truth=truth))
        return out


def _time_sorted(a: FloatArray) -> FloatArray:
    out: FloatArray = a[np.all(np.isfinite(a), axis=1)]
    if out.size and np.any(np.diff(out[:, 0]) < 0):
        out = out[np.argsort(out[:, 0], kind="stable")]
    return out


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
    _, user_ingest, user_keys = _configs(opts.overrides)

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


@dataclass
class _Setup:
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


def _setup(
    path: Path, fmt: str, opts: ReplayOptions, sv: Survey, tlog_unix: float | None
) -> _Setup:
    """Streams, site and date from the survey. A site comes from the configuration (``--set``) or a
    SITL truth file; otherwise it is learned from the fixes as they come, by the live service's rule
    (mav_ahrs.pipeline), so that a log replays as it was flown."""
    user_params, _, user_keys = _configs(opts.overrides)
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
    imu_label = _pick(opts.imu, sv.imu_times, "IMU")
    # Sparse verdict from the survey.
    t_imu = np.asarray(sv.imu_times.get(imu_label, []) if imu_label else [], dtype=float)
    dt_imu = np.diff(t_imu)
    dt_imu = dt_imu[dt_imu > 0]
    med_imu = float(np.median(dt_imu)) if dt_imu.size else math.inf
    verdict = _verdict(imu_label, int(t_imu.size), med_imu, params, opts.min_imu_rate_hz)
    p = sv.position
    if not verdict.ok and p is not None and not params.site_known:  # no estimator: the site as reported
        params = dataclasses.replace(
            params, latitude_deg=p.lat_deg, longitude_deg=p.lon_deg, altitude_m=p.alt_m
        )
        site_note = f"{p.lat_deg:.5f}, {p.lon_deg:.5f}, {p.alt_m:.0f} m from the first 3-D fix ({p.source})"
    return _Setup(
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
    )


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


class _Pass:
    """The replay pass: every item of the chosen streams through the sample pipeline (when the
    estimator runs), the stream timing, references and events kept as they come."""

    def __init__(
        self, setup: _Setup, opts: ReplayOptions, cal: Corrector,
        on_output: Callable[[EstimatorOutput], None] | None,
    ) -> None:  # fmt: skip
        params = setup.params
        self.setup = setup
        self.notes: list[str] = []
        self.site_note = setup.site_note
        self.sites_learned = 0
        self.rec = _Recorder(opts.rate_hz)
        self.refs = _SeriesBuilder()
        self.events: list[Event] = []
        # Bounded: per-stream interval tables and per-second bins, never every stamp.
        self.imu_t = StreamTiming(params.imu_max_dt_s)
        self.mag_t = StreamTiming(1.0)
        self.baro_t = StreamTiming(params.baro_timeout_s)
        self.t_first_imu: float | None = None
        self.t_last_imu = 0.0
        self.held_n = {"mag": 0, "baro": 0}  # unchanged values emitted as genuine readings (io.held)
        self.sensor_rates: dict[str, float] = {}
        self.est: Estimator | None = None
        self.pipe: SamplePipeline | None = None
        self.peers: Any = None
        if not setup.verdict.ok:
            return
        if opts.compare:
            from mav_ahrs.replay.compare import Peers

            self.peers = Peers(opts.compare, setup.median_imu_dt_s, opts.rate_hz)
        self.est = Estimator(params, kernels=kernels.load())  # the backend select() recorded
        self.pipe = SamplePipeline(
            self.est, cal,
            taps=self._peer_taps(),
            clock=self.rec.clock,
            on_output=self._recorded if on_output is None else self._recorded_and(on_output),
            site=SiteLearner(params),
            site_hooks=SiteHooks(learned=self._site_learned, refused=self._site_refused),
            wall_clock=lambda: setup.unix_s,
        )  # fmt: skip

    def _peer_taps(self) -> Taps:
        peers = self.peers
        if peers is None:
            return Taps()
        return Taps(imu_corrected=peers.imu, mag_corrected=lambda t_s, field: peers.mag(field))

    def _recorded(self, out: EstimatorOutput, due: list[Any]) -> None:
        self.rec.on_output(out, due)

    def _recorded_and(self, hook: Callable[[EstimatorOutput], None]) -> OutputHandler:
        def both(out: EstimatorOutput, due: list[Any]) -> None:
            self.rec.on_output(out, due)
            hook(out)

        return both

    def _site_learned(self, site: Site, fix: Position) -> None:
        self.sites_learned += 1
        if self.sites_learned > 1:  # a fix past RELEARN_KM from the site in use
            moved = f"the fix moved more than {RELEARN_KM:g} km"
            self.notes.append(f"site re-learned at {fix.t_s:.1f} s: {moved}")
        self.site_note = (
            f"{site.latitude_deg:.5f}, {site.longitude_deg:.5f}, {site.altitude_m:.0f} m from the 3-D fix "
            f"({fix.source}) learned at {fix.t_s:.1f} s, as the live service learns it (before it, heading "
            "magnetic and no earth rate)"
        )

    def _site_refused(self, site: Site, exc: ValueError) -> None:
        del site
        self.notes.append(f"a fix was not usable as the site: {exc}")

    def item(self, item: Item) -> None:
        """One item of the log, in its order."""
        s = self.setup
        pipe = self.pipe
        if isinstance(item, ImuSample):
            if item.source != s.imu:
                return
            self.imu_t.add(item.t_s)
            if self.t_first_imu is None:
                self.t_first_imu = self.mag_t.t0_s = self.baro_t.t0_s = self.imu_t.t0_s = item.t_s
            self.t_last_imu = item.t_s
            if pipe is not None:
                pipe.push_imu(item)
        elif isinstance(item, MagSample):
            if item.source != s.mag:
                return
            self.mag_t.add(item.t_s)
            self.held_n["mag"] += item.held
            if item.rate_hz:
                self.sensor_rates["mag"] = item.rate_hz
            if pipe is not None:
                pipe.push_mag(item)
        elif isinstance(item, BaroSample):
            if item.source != s.baro:
                return
            self.baro_t.add(item.t_s)
            self.held_n["baro"] += item.held
            if item.rate_hz:
                self.sensor_rates["baro"] = item.rate_hz
            if pipe is not None:
                pipe.push_baro(item)
        elif isinstance(item, RefAttitude | RefAltitude):
            self.refs.add(item)
        elif isinstance(item, Event) and item.kind == "vehicle":
            if self.est is not None:  # the vehicle-model aid, picked as the live service picks it
                self.est.set_vehicle_type(int(item.value))
        elif isinstance(item, Event):
            self.events.append(item)
            if self.est is not None and item.kind in ("armed", "disarmed"):
                self.est.set_armed(item.kind == "armed")
        elif pipe is not None:
            pipe.push(item)  # GNSS, position fixes and UNIX time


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
        notes.append(_auto_kernels(sv, path.stat().st_size))
    setup = _setup(path, fmt, opts, sv, tlog_unix)
    run = _Pass(setup, opts, cal, on_output)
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
    return _result(path, fmt, opts, source, setup, run, notes + run.notes)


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
    path: Path, fmt: str, opts: ReplayOptions, source: Any, setup: _Setup, run: _Pass, notes: list[str]
) -> ReplayResult:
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
    full = _verdict(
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
    fmt: str, opts: ReplayOptions, source: Any, params: EstimatorParams, baro_label: str, run: _Pass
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
            f"{math.degrees(trim.get('AHRS_TRIM_Y', 0.0)):.2f} deg: ATT, AHR2 and XKF1 are in the trimmed "
            "vehicle frame; XKQ and this estimator use the IMU frame, so expect roll / pitch biases of about "
            "these values against them."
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


def _verdict(
    label: str | None, count: int, med: float, params: EstimatorParams, min_rate_hz: float
) -> Verdict:
    """``med``: the IMU stream's median interval (inf: none)."""
    if label is None or count < 10:
        return Verdict(False, "no IMU stream in the log: nothing to propagate", label or "-", 0.0, math.nan)
    rate = 1.0 / med if med > 0 else 0.0
    if med > params.imu_max_dt_s or rate < min_rate_hz:
        reason = (
            f"insufficient IMU rate: {label} arrives at {rate:.1f} Hz (median interval {med:.2f} s). "
            f"Inertial propagation needs at least {min_rate_hz:.0f} Hz, and the estimator integrates no "
            f"interval longer than imu_max_dt_s = {params.imu_max_dt_s:g} s: at this rate every interval "
            "is a time jump, the rotation between samples is unobserved, and any attitude shown would "
            "be the power-on alignment, not the flight. The estimator was not run; the autopilot's "
            "references and the input rates are reported. (Ground-station tlogs carry raw sensors at "
            "the telemetry stream rate, often 1-4 Hz: replay the on-board log, or raise the RAW_SENSORS "
            "stream rate to 50 Hz or more when recording.)"
        )
        return Verdict(False, reason, label, rate, med)
    return Verdict(True, "", label, rate, med)


def iter_items(path: str | Path) -> Iterator[Item]:
    """Every item of a log with the default stream choice (for tools and tests)."""
    path = Path(path)
    fmt = detect_format(path)
    cfg = None
    if fmt == "tlog":
        from mav_ahrs.io.logs.tlog import survey_tlog

        cfg = survey_tlog(path).ingest_config()
    yield from open_source(path, fmt, cfg)
