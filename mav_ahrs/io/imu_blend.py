"""Redundant IMUs sampled together, blended into one stream.

An autopilot with two or three IMUs on one board logs each at the same instants (DataFlash IMU /
IMU2 / IMU3). Their mean halves the white noise's variance per pair and averages their independent
bias errors, as ArduPilot's dual-IMU EKF of the Copter 3.3 era blended its two IMUs. An IMU whose
tilt reading differs from the others' is left out: averaged in, it would tilt the blend by its
share of the difference. The choice is made once, from the start of the log (``agreeing_members``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from mav_ahrs.io.samples import ImuSample

SEPARATOR = "+"

MAX_TILT_DISAGREEMENT_M_S2 = 0.1
"""An IMU joins a blend only if its mean specific force differs from each member's by less than this
across the mean's direction (0.1 m/s^2 is 0.6 deg of tilt at 1 g). On a real Pixhawk (log171) the
first two IMUs differ by 0.04 m/s^2 at rest, the third by 0.25 from both (INS_ACC3OFFS)."""


def members(label: str) -> tuple[str, ...]:
    """The streams of a label: ``IMU[0]+IMU[1]`` -> ("IMU[0]", "IMU[1]"); a plain label -> itself."""
    return tuple(part.strip() for part in label.split(SEPARATOR))


def blend_label(names: Sequence[str]) -> str:
    return SEPARATOR.join(names)


def tilt_disagreement_m_s2(a: Sequence[float], b: Sequence[float]) -> float:
    """|a - b| across the direction of (a + b) / 2: the part of a mean specific-force difference
    that reads as tilt (along it, the difference is a z bias the filter learns)."""
    if not all(map(math.isfinite, (*a, *b))):
        return math.inf  # unknown: never "agrees" (max(0, nan) below would read as 0)
    d = [x - y for x, y in zip(a, b, strict=True)]
    m = [(x + y) / 2 for x, y in zip(a, b, strict=True)]
    norm = math.sqrt(sum(x * x for x in m))
    if norm <= 0.0:
        return math.sqrt(sum(x * x for x in d))
    along = sum(x * y for x, y in zip(d, m, strict=True)) / norm
    return math.sqrt(max(0.0, sum(x * x for x in d) - along * along))


def agreeing_members(
    primary: str, candidates: Sequence[str], mean_accel_m_s2: Mapping[str, Sequence[float]]
) -> tuple[list[str], list[str]]:
    """The primary, then each candidate (in order) that agrees with every member so far; and the
    reasons the others were left out."""
    chosen = [primary]
    left_out = []
    for name in candidates:
        if name == primary:
            continue
        worst = (
            max(tilt_disagreement_m_s2(mean_accel_m_s2[name], mean_accel_m_s2[m]) for m in chosen)
            if name in mean_accel_m_s2
            else math.inf
        )
        if worst < MAX_TILT_DISAGREEMENT_M_S2:
            chosen.append(name)
        elif math.isinf(worst):
            left_out.append(f"{name} has no finite specific force to compare")
        else:
            tilt_deg = math.degrees(math.atan2(worst, 9.80665))
            left_out.append(f"{name} reads {tilt_deg:.2f} deg of tilt off {'+'.join(chosen)}")
    return chosen, left_out


class ImuBlend:
    """The mean of the members' samples at each instant, labelled with the blend's label.

    Samples come in time order (the log readers merge by time). An instant is emitted when every
    member has reported it, or, with the members that did, when a later instant starts (``partial``
    counts those). A member's sample older than the instant in progress is dropped (``late``). A
    member with a non-finite value is left out of that instant's mean (``non_finite``), so that one
    bad IMU does not cost the instant.
    """

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self.label = blend_label(self.names)
        self._t_s: float | None = None
        self._pending: dict[str, ImuSample] = {}
        self.partial = 0
        self.late = 0
        self.non_finite = 0

    def push(self, sample: ImuSample) -> list[ImuSample]:
        """The blended samples this one completes (none, one, or the partial one it ends and its own)."""
        out: list[ImuSample] = []
        if self._t_s is not None and sample.t_s < self._t_s:
            self.late += 1
            return out
        if self._t_s is not None and sample.t_s > self._t_s and self._pending:
            self.partial += 1
            out.append(self._mean())
        if self._t_s is None or sample.t_s > self._t_s:
            self._t_s = sample.t_s
            self._pending = {}
        self._pending[sample.source] = sample
        if len(self._pending) == len(self.names):
            out.append(self._mean())
            self._pending = {}
        return out

    def flush(self) -> list[ImuSample]:
        """At the end of the log: the instant in progress, with the members that reported it."""
        if not self._pending:
            return []
        self.partial += 1
        out = [self._mean()]
        self._pending = {}
        return out

    def counts(self) -> dict[str, int]:
        return {"partial": self.partial, "late": self.late, "non_finite": self.non_finite}

    def _mean(self) -> ImuSample:
        pending = list(self._pending.values())
        got = [s for s in pending if all(map(math.isfinite, (*s.gyro_rad_s, *s.accel_m_s2)))]
        self.non_finite += len(pending) - len(got)
        if not got:  # every member bad: passed on as it is, for the estimator to reject and count
            return ImuSample(pending[0].t_s, pending[0].gyro_rad_s, pending[0].accel_m_s2, None, self.label)
        n = len(got)
        gx, gy, gz = (sum(s.gyro_rad_s[k] for s in got) / n for k in range(3))
        ax, ay, az = (sum(s.accel_m_s2[k] for s in got) / n for k in range(3))
        temps = [s.temperature_c for s in got if s.temperature_c is not None]
        temp = sum(temps) / len(temps) if temps else None
        return ImuSample(got[0].t_s, (gx, gy, gz), (ax, ay, az), temp, self.label)
