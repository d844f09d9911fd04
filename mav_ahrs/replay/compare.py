"""Open filters beside ours on the same samples: VQF (``vqf``) and x-io Fusion (``imufusion``), the
``bench`` extra. ``mav-ahrs replay LOG --compare vqf,fusion``.

Each peer gets exactly the IMU and magnetometer samples our estimator gets (after any calibration),
in time order; the magnetometer's latest value is held between its updates (both filters take one
per gyro step). Conventions, converted here once:

* **VQF** (Laidig & Seel 2023, package ``vqf``): gyro rad/s, accel m/s^2, mag any unit, a fixed
  sample time (the IMU stream's median interval). Its earth frame is ENU (z up, y magnetic north)
  and it takes any right-handed sensor frame, so FRD goes in as is and its quaternion
  ``q_enu<-frd`` (w, x, y, z) becomes ``q_ned<-frd = q_ned<-enu * q`` with
  ``q_ned<-enu = (0, 1/sqrt2, 1/sqrt2, 0)``.
* **Fusion** (x-io, package ``imufusion``): gyro deg/s, accel in g, mag any unit, convention NED
  with an FRD sensor. With NED, Fusion's accelerometer is the gravity direction (+1 g on z when
  level), so it gets minus our specific force (tested: fed the specific force itself, upright is an
  unstable equilibrium and it turns upside down). The sample period is set from every interval.
  Its quaternion (w, x, y, z) is already ``q_ned<-frd``. Settings: x-io's documented example
  (gain 0.5, rejection 10 deg, recovery timeout 5 s).
* Both headings are magnetic: the local declination (the WMM at the replay's site and date, as
  ours uses) is added, so they compare with true-north references. Without a known site, neither
  ours nor theirs is rotated.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

FloatArray = np.ndarray
PEERS = ("vqf", "fusion")
G0 = 9.80665
_Q_NED_ENU = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)


def parse_compare(text: str | Iterable[str] | None) -> tuple[str, ...]:
    """``"vqf,fusion"`` -> ("vqf", "fusion"); ValueError for an unknown name."""
    if text is None:
        return ()
    parts = text.split(",") if isinstance(text, str) else list(text)
    names = tuple(dict.fromkeys(p.strip().lower() for p in parts if p.strip()))
    bad = [n for n in names if n not in PEERS]
    if bad:
        raise ValueError(f"--compare: unknown filter(s) {', '.join(bad)} (have {', '.join(PEERS)})")
    return names


def _qmul(p: tuple[float, ...] | FloatArray, q: tuple[float, ...] | FloatArray) -> tuple[float, ...]:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


class _Peer:
    name = ""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.mag: FloatArray | None = None
        self.rows: list[tuple[float, ...]] = []
        self.next_due: float | None = None

    def mag_sample(self, field: Any) -> None:
        m = np.asarray(field, dtype=float)
        if np.all(np.isfinite(m)) and np.linalg.norm(m) > 0:
            self.mag = m

    def imu(self, t_s: float, gyro: Any, accel: Any, dt_s: float) -> None:
        raise NotImplementedError

    def quat(self) -> tuple[float, ...]:
        raise NotImplementedError


class VqfPeer(_Peer):
    name = "vqf"

    def __init__(self, dt_s: float) -> None:
        super().__init__(dt_s)
        from vqf import VQF  # type: ignore[import-untyped, unused-ignore]

        self.f = VQF(dt_s)

    def imu(self, t_s: float, gyro: Any, accel: Any, dt_s: float) -> None:
        g = np.asarray(gyro, dtype=float)
        a = np.asarray(accel, dtype=float)
        if self.mag is None:
            self.f.update(g, a)
        else:
            self.f.update(g, a, self.mag)

    def quat(self) -> tuple[float, ...]:
        q = self.f.getQuat9D() if self.mag is not None else self.f.getQuat6D()
        return _qmul(_Q_NED_ENU, q)


class FusionPeer(_Peer):
    name = "fusion"

    def __init__(self, dt_s: float) -> None:
        super().__init__(dt_s)
        import imufusion  # type: ignore[import-untyped, unused-ignore]

        rate = 1.0 / dt_s
        self.f = imufusion.Ahrs()
        self.f.set_settings(
            imufusion.AhrsSettings(
                sample_rate=rate, convention=imufusion.CONVENTION_NED, gain=0.5, gyroscope_range=2000.0,
                acceleration_rejection=10.0, magnetic_rejection=10.0, rejection_timeout=round(5.0 * rate),
            )
        )  # fmt: skip

    def imu(self, t_s: float, gyro: Any, accel: Any, dt_s: float) -> None:
        g = np.degrees(np.asarray(gyro, dtype=float))
        a = np.asarray(accel, dtype=float) / -G0  # NED: gravity direction, not specific force
        self.f.set_sample_period(dt_s)
        if self.mag is None:
            self.f.update_no_magnetometer(g, a)
        else:
            self.f.update(g, a, self.mag)

    def quat(self) -> tuple[float, ...]:
        return tuple(float(v) for v in self.f.get_quaternion())


@dataclass
class PeerSeries:
    name: str
    t_s: FloatArray
    quat_wxyz: FloatArray  # (N, 4) body FRD -> NED, true north when the site is known
    euler_rad: FloatArray


class Peers:
    """The peers of one replay: fed by the engine with our own IMU / mag samples."""

    def __init__(self, names: Iterable[str], imu_dt_s: float, rate_hz: float) -> None:
        self.dt_s = imu_dt_s if math.isfinite(imu_dt_s) and imu_dt_s > 0 else 0.01
        self.interval = 1.0 / rate_hz if rate_hz > 0 else 0.0
        kinds = {"vqf": VqfPeer, "fusion": FusionPeer}
        self.peers: list[_Peer] = [kinds[n](self.dt_s) for n in names]
        self.last_t: float | None = None
        self.next_due: float | None = None

    def imu(self, t_s: float, gyro: Any, accel: Any) -> None:
        dt = self.dt_s
        if self.last_t is not None:
            step = t_s - self.last_t
            if step <= 0:
                return  # out of order: ours refuses it too
            dt = min(step, 10.0 * self.dt_s)  # across a gap: no huge integration step
        self.last_t = t_s
        record = self.interval == 0.0 or self.next_due is None or t_s >= self.next_due - 1e-6
        if record:
            self.next_due = t_s + self.interval
        for p in self.peers:
            p.imu(t_s, gyro, accel, dt)
            if record:
                p.rows.append((t_s, *p.quat()))

    def mag(self, field: Any) -> None:
        for p in self.peers:
            p.mag_sample(field)

    def series(self, declination_rad: float = 0.0) -> dict[str, PeerSeries]:
        from mav_ahrs.core.rotation import quat_to_euler_array

        rot = (math.cos(declination_rad / 2), 0.0, 0.0, math.sin(declination_rad / 2))
        out = {}
        for p in self.peers:
            a = np.asarray(p.rows, dtype=float).reshape(-1, 5)
            q = np.array([_qmul(rot, r) for r in a[:, 1:5]]).reshape(-1, 4)
            q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
            out[p.name] = PeerSeries(p.name, a[:, 0], q, quat_to_euler_array(q))
        return out


# ---------------------------------------------------------------------------- comparison table
@dataclass(frozen=True)
class CompareRow:
    estimator: str  # "mav-ahrs", "vqf", "fusion", or the autopilot's series name
    reference: str
    phase: str  # "all" (from our first valid output) or "armed"
    n: int
    roll_rmse_deg: float
    pitch_rmse_deg: float
    heading_rmse_deg: float

    def as_dict(self) -> dict[str, object]:
        from dataclasses import asdict

        return asdict(self)


def _wrap(a: FloatArray) -> FloatArray:
    out: FloatArray = (a + 180.0) % 360.0 - 180.0
    return out


def _rms(a: FloatArray) -> float:
    return float(np.sqrt(np.mean(a**2))) if a.size else math.nan


def euler_at(
    t: FloatArray, euler: FloatArray, at: FloatArray, max_gap: float
) -> tuple[FloatArray, FloatArray]:
    """Euler angles (deg) at ``at`` (yaw interpolated unwrapped); mask where both neighbours are near."""
    if t.size < 2:
        return np.full((at.size, 3), np.nan), np.zeros(at.size, bool)
    deg = np.degrees(euler).copy()
    deg[:, 2] = np.degrees(np.unwrap(euler[:, 2]))
    out = np.column_stack([np.interp(at, t, deg[:, k]) for k in range(3)])
    i = np.clip(np.searchsorted(t, at), 1, t.size - 1)
    ok = (at >= t[0]) & (at <= t[-1]) & (t[i] - t[i - 1] <= max_gap)
    return out, ok


def compare_rows(result: Any, peers: dict[str, PeerSeries]) -> list[CompareRow]:
    """RMSE per axis of ours, each peer, and each attitude series of the log, against every attitude
    reference, over the same samples: from our first valid output on (and the armed span)."""
    from mav_ahrs.core.health import HealthFlags
    from mav_ahrs.replay.metrics import phases

    sol = result.solution
    valid = np.flatnonzero((sol.flags & int(HealthFlags.ATTITUDE_VALID)) != 0)
    if valid.size == 0:
        return []
    t_start = float(sol.t_s[valid[0]])
    refs = [s for s in result.references if s.kind == "attitude"]
    ests: list[tuple[str, FloatArray, FloatArray]] = [("mav-ahrs", sol.t_s, sol.euler_rad)]
    ests += [(name, p.t_s, p.euler_rad) for name, p in peers.items()]
    names = {s.name for s in refs}
    ests += [
        (s.name, s.t_s, s.values)
        for s in refs
        if not s.truth and not (s.name == "ATTITUDE_QUATERNION" and "ATTITUDE" in names)  # the same EKF
    ]
    armed = [(a, b) for label, a, b in phases(result) if label.startswith("armed")]
    rows = []
    for ref in refs:
        if ref.name == "ATTITUDE_QUATERNION" and any(r.name == "ATTITUDE" for r in refs):
            continue  # the same estimate twice
        sel = ref.t_s >= t_start
        tr, er = ref.t_s[sel], np.degrees(ref.values[sel])
        for name, t, e in ests:
            if name == ref.name or (name == "ATTITUDE_QUATERNION" and ref.name == "ATTITUDE"):
                continue
            ours, ok = euler_at(t, e, tr, 0.2)
            err = _wrap(ours - er)
            spans = [("all", ok)]
            if armed:
                in_armed = np.zeros(tr.size, bool)
                for a, b in armed:
                    in_armed |= (tr >= a) & (tr < b)
                spans.append(("armed", ok & in_armed))
            for phase, m in spans:
                if m.any():
                    rows.append(
                        CompareRow(name, ref.name, phase, int(m.sum()), *(_rms(err[m, k]) for k in range(3)))
                    )
    return rows


def format_compare(rows: list[CompareRow]) -> str:
    head = (
        f"{'estimator':22s} {'vs reference':22s} {'phase':6s} {'N':>6s} {'roll':>7s} {'pitch':>7s} "
        f"{'heading':>8s}"
    )
    lines = [head + "   (RMSE deg; every sample, no validity filter)", "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.estimator[:22]:22s} {r.reference[:22]:22s} {r.phase:6s} {r.n:6d} {r.roll_rmse_deg:7.2f} "
            f"{r.pitch_rmse_deg:7.2f} {r.heading_rmse_deg:8.2f}"
        )
    return "\n".join(lines)


__all__ = ["PEERS", "CompareRow", "PeerSeries", "Peers", "compare_rows", "format_compare", "parse_compare"]
