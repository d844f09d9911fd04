"""Scoring a replay against simulator truth in a tlog (ArduPilot SITL's SIM_STATE).

What the log holds (``../shared/data/ardupilot-sitl/README.md``): SIM_STATE carries no timestamp; it
goes out in the same 20 ms scheduler bucket as ATTITUDE, so each SIM_STATE takes the ``time_boot_ms``
of the ATTITUDE nearest to it in tlog (wall) time. The armed segment comes from HEARTBEAT's
``base_mode`` armed flag, timed by the newest autopilot clock seen.

Definitions (all angles in degrees, RMSE = root mean square over the scored samples):

* **total**: rotation angle of ``q_est^-1 * q_truth`` (the whole attitude error, yaw included).
* **tilt**: angle between the two estimates of the body's down axis in NED (``R e_z`` of each),
  i.e. the gravity direction error, independent of yaw. Not sqrt(roll^2 + pitch^2) of Euler
  differences, which mixes in yaw near large tilt.
* **roll / pitch / yaw**: ZYX Euler differences, est minus truth, wrapped to +-180.
* **within 2 sigma**: share of samples with ``|e| < 2 sigma`` on that Euler axis, sigma as the
  estimator reported it at that instant (no valid-flag filter: a large sigma while heading is
  invalid counts as inside, as it should).
* **NEES**: mean over samples of ``e^T P^-1 e`` with ``e`` the roll, pitch, yaw errors (rad) and
  ``P = diag(sigma^2)`` (the estimator publishes no cross-covariance); consistent is 3.
* **altitude**: our AMSL altitude, and a plain ISA conversion (core.baro) of every SCALED_PRESSURE
  message, each minus SIM_STATE ``alt``, with the same rule for both: the mean error over the
  5 s before arming is removed (the baro's reference pressure is unknown to both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mav_ahrs.core.baro import altitude_from_pressure
from mav_ahrs.core.rotation import quat_to_euler_array

FloatArray = np.ndarray
_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED
_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
PAIR_MAX_WALL_S = 0.015  # README: every ATTITUDE / SIM_STATE pair is within 12 ms of tlog time
OFFSET_WINDOW_S = 5.0
HEADING_SETTLE_S = 60.0  # the compass log's target: heading after the first 60 s armed


# ---------------------------------------------------------------------------- collection
@dataclass
class TruthLog:
    """SIM_STATE truth, EKF3's ATTITUDE and the raw baro of one tlog, on the autopilot's clock (s)."""

    t_s: FloatArray  # truth times (the paired ATTITUDE's time_boot_ms)
    quat_wxyz: FloatArray  # (N, 4) body FRD -> NED
    alt_m: FloatArray  # AMSL
    ekf_t_s: FloatArray
    ekf_euler_rad: FloatArray  # (M, 3) ATTITUDE
    baro_t_s: FloatArray
    baro_pressure_pa: FloatArray  # every SCALED_PRESSURE message (repeats included)
    armed_s: tuple[float, float] | None  # first armed .. disarmed (or the log's end)
    mav_type: int | None = None
    autopilot: int | None = None
    pairs_dropped: int = 0  # SIM_STATE without an ATTITUDE within PAIR_MAX_WALL_S

    @property
    def fixed_wing(self) -> bool:
        return self.mav_type == 1  # MAV_TYPE_FIXED_WING


class TruthCollector:
    """``on_message(wall_us, msg)`` hook for :func:`mav_ahrs.replay.engine.replay_log` on a tlog."""

    def __init__(self) -> None:
        self._sim: list[tuple[int, float, float, float, float, float]] = []  # wall, q, alt
        self._att: list[tuple[int, float, float, float, float]] = []  # wall, boot s, rpy
        self._baro: list[tuple[float, float]] = []
        self._t: float | None = None
        self._armed_on: float | None = None
        self._armed_off: float | None = None
        self._src: tuple[int, int] | None = None
        self.mav_type: int | None = None
        self.autopilot: int | None = None

    def on_message(self, wall_us: int, msg: Any) -> None:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT" and self._src is None:
            if msg.autopilot != _MAV_AUTOPILOT_INVALID and msg.type != _MAV_TYPE_GCS:
                self._src, self.mav_type, self.autopilot = src, int(msg.type), int(msg.autopilot)
        if self._src is not None and src != self._src:
            return
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None:
            self._t = tb * 1e-3
        if mtype == "ATTITUDE" and tb is not None:
            self._att.append((wall_us, tb * 1e-3, msg.roll, msg.pitch, msg.yaw))
        elif mtype == "SIM_STATE":
            self._sim.append((wall_us, msg.q1, msg.q2, msg.q3, msg.q4, msg.alt))
        elif mtype == "SCALED_PRESSURE" and tb is not None:
            self._baro.append((tb * 1e-3, msg.press_abs * 100.0))
        elif mtype == "HEARTBEAT" and self._t is not None and src == self._src:
            armed = bool(msg.base_mode & _ARMED)
            if armed and self._armed_on is None:
                self._armed_on = self._t
            elif not armed and self._armed_on is not None and self._armed_off is None:
                self._armed_off = self._t

    def finish(self) -> TruthLog:
        att = np.array(self._att, dtype=float).reshape(-1, 5)
        sim = np.array(self._sim, dtype=float).reshape(-1, 6)
        baro = np.array(self._baro, dtype=float).reshape(-1, 2)
        t = np.full(sim.shape[0], np.nan)
        if att.shape[0] and sim.shape[0]:
            aw = att[:, 0]
            i = np.clip(np.searchsorted(aw, sim[:, 0]), 1, max(aw.size - 1, 1))
            i0 = np.maximum(i - 1, 0)
            nearer = np.where(np.abs(sim[:, 0] - aw[i0]) <= np.abs(aw[i] - sim[:, 0]), i0, i)
            gap = np.abs(aw[nearer] - sim[:, 0]) * 1e-6
            t = np.where(gap <= PAIR_MAX_WALL_S, att[nearer, 1], np.nan)
        keep = np.isfinite(t)
        q = sim[keep, 1:5]
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        order = np.argsort(t[keep], kind="stable")
        end = float(att[-1, 1]) if att.shape[0] else math.nan
        armed = None
        if self._armed_on is not None:
            armed = (self._armed_on, self._armed_off if self._armed_off is not None else end)
        return TruthLog(
            t_s=t[keep][order], quat_wxyz=q[order], alt_m=sim[keep, 5][order],
            ekf_t_s=att[:, 1], ekf_euler_rad=att[:, 2:5], baro_t_s=baro[:, 0],
            baro_pressure_pa=baro[:, 1], armed_s=armed, mav_type=self.mav_type, autopilot=self.autopilot,
            pairs_dropped=int((~keep).sum()),
        )  # fmt: skip


# ---------------------------------------------------------------------------- geometry
def euler_to_quat_array(e: FloatArray) -> FloatArray:
    """ZYX roll, pitch, yaw (N, 3) -> (N, 4) w, x, y, z body -> NED."""
    cr, sr = np.cos(e[:, 0] / 2), np.sin(e[:, 0] / 2)
    cp, sp = np.cos(e[:, 1] / 2), np.sin(e[:, 1] / 2)
    cy, sy = np.cos(e[:, 2] / 2), np.sin(e[:, 2] / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )


def rotation_angle_rad(q_est: FloatArray, q_truth: FloatArray) -> FloatArray:
    """Angle of q_est^-1 * q_truth per sample (sign-invariant)."""
    dot = np.abs(np.sum(q_est * q_truth, axis=1))
    out: FloatArray = 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))
    return out


def down_axis(q: FloatArray) -> FloatArray:
    """NED down axis expressed in the body frame (third row of C_bn): gravity's direction there."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], axis=1)


def tilt_angle_rad(q_est: FloatArray, q_truth: FloatArray) -> FloatArray:
    a, b = down_axis(q_est), down_axis(q_truth)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    out: FloatArray = np.arctan2(cross, np.sum(a * b, axis=1))
    return out


def interp_quat(
    t: FloatArray, q: FloatArray, at: FloatArray, max_gap_s: float
) -> tuple[FloatArray, FloatArray]:
    """Normalised linear interpolation of a quaternion series (sign-aligned); mask of usable times."""
    n = t.size
    if n < 2:
        return np.full((at.size, 4), np.nan), np.zeros(at.size, bool)
    i1 = np.clip(np.searchsorted(t, at, side="right"), 1, n - 1)
    i0 = i1 - 1
    span = t[i1] - t[i0]
    ok = (at >= t[0]) & (at <= t[-1]) & (span <= max_gap_s)
    w = np.where(span > 0, (at - t[i0]) / np.where(span > 0, span, 1.0), 0.0)[:, None]
    q0, q1 = q[i0], q[i1]
    q1 = np.where(np.sum(q0 * q1, axis=1, keepdims=True) < 0, -q1, q1)
    out = q0 + w * (q1 - q0)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    return out, ok


def _interp(t: FloatArray, v: FloatArray, at: FloatArray) -> FloatArray:
    if v.ndim == 1:
        out: FloatArray = np.interp(at, t, v)
        return out
    return np.column_stack([np.interp(at, t, v[:, k]) for k in range(v.shape[1])])


def _wrap_deg(a: FloatArray) -> FloatArray:
    out: FloatArray = (a + 180.0) % 360.0 - 180.0
    return out


def _rms(a: FloatArray) -> float:
    return float(np.sqrt(np.mean(a**2))) if a.size else math.nan


# ---------------------------------------------------------------------------- scoring
@dataclass
class TruthScore:
    """One estimator on one log against SIM_STATE over the armed segment (see the module docstring)."""

    log: str
    estimator: str  # "mav-ahrs", "EKF3 (ATTITUDE)", "vqf", "fusion"
    label: str = ""
    n: int = 0
    total_rmse_deg: float = math.nan
    tilt_rmse_deg: float = math.nan
    roll_rmse_deg: float = math.nan
    pitch_rmse_deg: float = math.nan
    yaw_rmse_deg: float = math.nan
    yaw_rmse_after60_deg: float = math.nan
    within_2sigma: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    nees: float = math.nan
    heading_valid_frac: float = math.nan
    altitude_rmse_m: float = math.nan
    isa_altitude_rmse_m: float = math.nan
    amsl_rmse_m: float = math.nan  # altitude_amsl against SIM_STATE alt, no offset removed
    armed_s: tuple[float, float] | None = None
    wall_s: float = math.nan
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        import dataclasses

        return dataclasses.asdict(self)


def armed_mask(truth: TruthLog) -> FloatArray:
    if truth.armed_s is None:
        return np.zeros(truth.t_s.size, bool)
    lo, hi = truth.armed_s
    m: FloatArray = (truth.t_s >= lo) & (truth.t_s <= hi)
    return m


def score_attitude(
    truth: TruthLog,
    t_s: FloatArray,
    quat_wxyz: FloatArray,
    sigma_rpy_rad: FloatArray | None = None,
    log: str = "",
    estimator: str = "",
    label: str = "",
    max_gap_s: float = 0.1,
) -> TruthScore:
    """Score an attitude series (times on the autopilot clock) against truth over the armed segment."""
    sc = TruthScore(log=log, estimator=estimator, label=label, armed_s=truth.armed_s)
    sel = armed_mask(truth)
    qe, ok = interp_quat(t_s, quat_wxyz, truth.t_s, max_gap_s)
    sel &= ok
    if not sel.any():
        sc.notes.append("no estimate over the armed segment")
        return sc
    qt, qe = truth.quat_wxyz[sel], qe[sel]
    tt = truth.t_s[sel]
    sc.n = int(sel.sum())
    sc.total_rmse_deg = math.degrees(_rms(rotation_angle_rad(qe, qt)))
    sc.tilt_rmse_deg = math.degrees(_rms(tilt_angle_rad(qe, qt)))
    err = _wrap_deg(np.degrees(quat_to_euler_array(qe) - quat_to_euler_array(qt)))
    sc.roll_rmse_deg, sc.pitch_rmse_deg, sc.yaw_rmse_deg = (_rms(err[:, k]) for k in range(3))
    assert truth.armed_s is not None
    late = tt >= truth.armed_s[0] + HEADING_SETTLE_S
    sc.yaw_rmse_after60_deg = _rms(err[late, 2])
    if sigma_rpy_rad is not None:
        sig = np.degrees(_interp(t_s, sigma_rpy_rad, tt))
        sig = np.where(np.isfinite(sig), sig, np.inf)
        sc.within_2sigma = tuple(float(np.mean(np.abs(err[:, k]) < 2.0 * sig[:, k])) for k in range(3))  # type: ignore[assignment]
        sc.nees = float(np.mean(np.sum((err / np.maximum(sig, 1e-9)) ** 2, axis=1)))
    return sc


def _offset_removed_rmse(truth: TruthLog, t: FloatArray, alt: FloatArray) -> float:
    if truth.armed_s is None or t.size < 2:
        return math.nan
    sel = armed_mask(truth) & (truth.t_s >= t[0]) & (truth.t_s <= t[-1])
    if not sel.any():
        return math.nan
    t0 = truth.armed_s[0]
    pre = (truth.t_s >= t0 - OFFSET_WINDOW_S) & (truth.t_s < t0) & (truth.t_s >= t[0])
    err_all = np.interp(truth.t_s, t, alt) - truth.alt_m
    off = float(np.mean(err_all[pre])) if pre.any() else 0.0
    return _rms(err_all[sel] - off)


def score_altitude(truth: TruthLog, t_s: FloatArray, alt_amsl_m: FloatArray) -> tuple[float, float]:
    """(ours, plain ISA of SCALED_PRESSURE) altitude RMSE against SIM_STATE alt, same offset rule."""
    ok = np.isfinite(alt_amsl_m)
    ours = _offset_removed_rmse(truth, t_s[ok], alt_amsl_m[ok])
    bt, order = np.unique(truth.baro_t_s, return_index=True)  # one value per boot time
    isa = np.array([altitude_from_pressure(p) for p in truth.baro_pressure_pa[order]])
    return ours, _offset_removed_rmse(truth, bt, isa)


def score_amsl(truth: TruthLog, t_s: FloatArray, amsl_m: FloatArray, datumed: FloatArray) -> float:
    """altitude_amsl's RMSE against SIM_STATE alt over the armed segment, where the GNSS had set its
    datum (HealthFlags.AMSL_FROM_GNSS): no offset removed, since taking it out is the datum's job."""
    ok = np.isfinite(amsl_m) & datumed
    if truth.armed_s is None or ok.sum() < 2:
        return math.nan
    sel = armed_mask(truth) & (truth.t_s >= t_s[ok][0]) & (truth.t_s <= t_s[ok][-1])
    if not sel.any():
        return math.nan
    return _rms(np.interp(truth.t_s[sel], t_s[ok], amsl_m[ok]) - truth.alt_m[sel])


def score_ekf(truth: TruthLog, log: str = "") -> TruthScore:
    """The autopilot's own ATTITUDE against SIM_STATE (it has no sigma in ATTITUDE)."""
    t, first = np.unique(truth.ekf_t_s, return_index=True)
    q = euler_to_quat_array(truth.ekf_euler_rad[first])
    return score_attitude(truth, t, q, None, log=log, estimator="EKF3 (ATTITUDE)")


__all__ = [
    "TruthCollector",
    "TruthLog",
    "TruthScore",
    "euler_to_quat_array",
    "rotation_angle_rad",
    "score_altitude",
    "score_attitude",
    "score_ekf",
    "tilt_angle_rad",
]
