"""The series a replay keeps: our solution at the recorded instants (bounded in memory), the
references from the log, and our SITL's truth file."""

from __future__ import annotations

import math
from array import array
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from mav_ahrs.core.estimator import EstimatorOutput
from mav_ahrs.io.logs.records import RefAltitude, RefAttitude
from mav_ahrs.pipeline import SampleClock
from mav_ahrs.replay.results import AID_NAMES, FloatArray, Series, Solution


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
# t, q(4), euler(3), alt amsl, alt rel, climb, sigma rpy(3), sigma alt, bias(3), flags, ratio(3), fused(3),
# pressure altitude
_WIDTH = 26


# The kept solution is bounded: past this many rows every other row is dropped and the recording
# interval doubles, so a day-long log costs the same memory as a three-hour one (~100 MB).
MAX_RECORDED_ROWS = 500_000


class SolutionRecorder:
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
                out.pressure_altitude_m,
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
            test_ratio=a[:, 19:22], fused=a[:, 22:25] > 0.5, pressure_altitude_m=a[:, 25],
        )  # fmt: skip


TRUTH_SOURCES = ("SIMSTATE", "SIM_STATE", "SIM", "groundtruth")  # simulator truth in the logs


class ReferenceBuilder:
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
