"""In-flight hard-iron (and soft-iron) learner: a fit of the raw magnetometer samples, independent of heading.

The heading-only compass fusion (aid_sources.mag_heading) can learn a hard iron only through the
heading, and only as well as the heading is known: without GNSS nothing else tells the filter
where north is, so a large uncompensated offset is never learned, and the z component is not
observable from heading at all. This learner uses what the heading does not need, the geometry
of the field itself.

Model (per raw sample u_k, body frame, gauss)::

    m_k = S (u_k - b)          S = I + E(s) symmetric (soft iron, small), b the hard iron
    |m_k|       = F            the field strength is the same in every orientation
    d_k . m_k   = V            the field's component along the body-down direction d_k is constant

d_k comes from the filter's roll and pitch (gravity makes them good to a degree or so), never
from its yaw. The first equation is the classic sphere/ellipsoid fit; the second is the "dot
product invariance" constraint (the angle between gravity and the field is fixed at a site; e.g.
Li & Li, "Calibration of a three-axis magnetometer using inertial sensors", 2012). Together they
make the hard iron observable from yaw turns plus the tilts of ordinary flight; in level flight
b_z and F stay nearly degenerate, and the priors on F (the learned reference or the WMM) and on
S (near I) carry them. Unknowns x = (b, s, F, V), 3 + 6 + 1 + 1 = 11, solved by Levenberg-Marquardt
on residuals weighted by ``noise_gauss``, with Gaussian priors as extra residual rows.

The posterior covariance (J^T J + priors)^-1, scaled up by the residual RMS where it exceeds the
assumed noise and by the decimation's correlation (``correlation_factor``), is the fit's honest
uncertainty: the hard iron is handed to the filter as the MAG_BIAS value with that covariance.

Acceptance (all must hold; otherwise the fit is refused with reasons and the filter keeps what
it had): enough samples, the heading of the corrected field spread over enough of the eight 45 deg
sectors (``min_heading_sectors``), an RMS residual below ``max_rms_gauss``, a horizontal hard-iron
sigma below ``max_sigma_gauss``, and soft-iron eigenvalues inside [1/1.5, 1.5] (as ArduPilot's
compass calibrator bounds its scale factors).

Pure: numpy only, no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from mav_ahrs.core.rotation import FloatArray

N_HEADING_SECTORS = 8
_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # s -> S entries


@dataclass(frozen=True)
class MagFitConfig:
    noise_gauss: float = 0.006
    """1-sigma of one residual: sensor noise plus tilt error times the horizontal field."""
    soft_iron: bool = True
    """Fit S (prior I +- soft_iron_sigma); False keeps S = I."""
    soft_iron_sigma: float = 0.08
    soft_iron_vertical: bool = False
    """Fit S's rows that mix in body z as well (they need tilt; with False only the xx, yy, xy)."""
    field_prior_sigma: float = 0.1
    """Fractional 1-sigma of the field-strength prior F0."""
    inclination_prior_sigma_deg: float = 3.0
    """1-sigma of the inclination prior (the prior on V, the field along body down, is F sin(incl))."""
    hard_iron_prior_sigma_gauss: float = 1.0
    min_samples: int = 100
    min_heading_sectors: int = 6
    max_rms_gauss: float = 0.02
    max_sigma_gauss: float = 0.015
    """Largest acceptable 1-sigma of the horizontal hard iron (about 6 deg of heading at 150 mG)."""
    correlation_factor: float = 3.0
    """Posterior sigmas are multiplied by this: decimated samples are still correlated (motor
    current, the filter's tilt error), so they carry fewer independent observations than rows."""
    iterations: int = 12


@dataclass(frozen=True)
class MagFit:
    hard_iron_gauss: FloatArray  # b (3,)
    soft_iron: FloatArray  # S (3, 3), m = S (u - b)
    field_gauss: float  # F
    vertical_gauss: float  # V, along body down (positive where the field dips down)
    hard_iron_cov: FloatArray  # (3, 3), gauss^2, honest (scaled)
    rms_gauss: float
    heading_sectors: int
    n_samples: int
    accepted: bool
    reasons: tuple[str, ...] = field(default_factory=tuple)
    soft_iron_sigma: FloatArray = field(default_factory=lambda: np.zeros(6))  # of s (xx yy zz xy xz yz)
    n_outliers: int = 0

    def significant_soft_iron(
        self, current: FloatArray | None = None, min_change: float = 0.02, n_sigma: float = 3.0
    ) -> FloatArray:
        """The soft iron to use: ``current`` (default I), or the fit's S where it differs from that by
        more than ``min_change`` and ``n_sigma`` of the fit's sigma (a clean compass keeps I, a
        fitted 1 % is noise; and a correction in use does not flip back and forth). S is kept
        whole: its horizontal scale relative to z is what levelling in tilt needs."""
        S = np.eye(3) if current is None else np.array(current, dtype=float)
        cand = self.soft_iron
        sig = float(np.max(self.soft_iron_sigma[[0, 1, 3]]))
        if float(np.max(np.abs(cand - S))) > max(min_change, n_sigma * sig):
            return cand
        return S

    @property
    def inclination_rad(self) -> float:
        return math.asin(max(-1.0, min(1.0, self.vertical_gauss / self.field_gauss)))

    @property
    def hard_iron_sigma_gauss(self) -> FloatArray:
        out: FloatArray = np.sqrt(np.maximum(np.diag(self.hard_iron_cov), 0.0))
        return out


def _soft_matrix(s: FloatArray) -> FloatArray:
    S = np.eye(3)
    for k, (i, j) in enumerate(_SYM):
        S[i, j] += s[k]
        if i != j:
            S[j, i] += s[k]
    return S


def heading_sectors(m_body: FloatArray, down_body: FloatArray) -> int:
    """How many of the eight 45 deg sectors the horizontal direction of the corrected field m_body
    (N, 3) covers, in a frame that turns with the vehicle's heading (so: how far the vehicle turned)."""
    d = down_body / np.linalg.norm(down_body, axis=1, keepdims=True)
    # Levelled components in a body-fixed horizontal basis: project onto the plane normal to d,
    # then take the angle of the projection against the body x axis's projection.
    mh = m_body - np.sum(m_body * d, axis=1, keepdims=True) * d
    ex = np.array([1.0, 0.0, 0.0]) - d[:, 0:1] * d
    ex /= np.linalg.norm(ex, axis=1, keepdims=True)
    ey = np.cross(d, ex)
    ang = np.arctan2(np.sum(mh * ey, axis=1), np.sum(mh * ex, axis=1))
    sec = np.clip(((ang + math.pi) / (2 * math.pi) * N_HEADING_SECTORS).astype(int), 0, N_HEADING_SECTORS - 1)
    return int(np.unique(sec).size)


def heading_coverage(heading_rad: FloatArray) -> int:
    """How many of the eight 45 deg sectors the vehicle's heading visited (its yaw as the filter
    integrates it: the turns are right even where the absolute heading is not yet)."""
    h = np.asarray(heading_rad, dtype=float)
    sec = np.floor(np.mod(h, 2 * math.pi) / (2 * math.pi) * N_HEADING_SECTORS).astype(int)
    return int(np.unique(np.clip(sec, 0, N_HEADING_SECTORS - 1)).size)


def _solve(
    u: FloatArray,
    d: FloatArray,
    x0: FloatArray,
    idx: npt.NDArray[np.intp],
    mean: FloatArray,
    w_prior: FloatArray,
    w: float,
    iterations: int,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Levenberg-Marquardt over x = (b, s, F, V): (x, weighted residuals, Jacobian)."""
    n = len(u)

    def residuals(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        bb, ss, FF, VV = x[:3], x[3:9], x[9], x[10]
        S = _soft_matrix(ss)
        e = u - bb
        m = e @ S.T
        nm = np.maximum(np.linalg.norm(m, axis=1), 1e-9)
        r1 = nm - FF
        r2 = np.sum(d * m, axis=1) - VV
        nvec = m / nm[:, None]
        J1 = np.zeros((n, 11))
        J2 = np.zeros((n, 11))
        J1[:, :3] = -(nvec @ S)
        J2[:, :3] = -(d @ S)
        for k, (i, j) in enumerate(_SYM):
            # dm/ds_k = E_k e: row i gets e_j, and row j gets e_i when off-diagonal
            dm = np.zeros((n, 3))
            dm[:, i] += e[:, j]
            if i != j:
                dm[:, j] += e[:, i]
            J1[:, 3 + k] = np.sum(nvec * dm, axis=1)
            J2[:, 3 + k] = np.sum(d * dm, axis=1)
        J1[:, 9] = -1.0
        J2[:, 10] = -1.0
        rp = (x[idx] - mean) * w_prior
        Jp = np.zeros((len(idx), 11))
        Jp[np.arange(len(idx)), idx] = w_prior
        return np.concatenate([w * r1, w * r2, rp]), np.vstack([w * J1, w * J2, Jp])

    x = x0.copy()
    r, J = residuals(x)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iterations):
        H = J.T @ J
        g = J.T @ r
        try:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H)), g)
        except np.linalg.LinAlgError:
            break
        x_new = x + step
        r_new, J_new = residuals(x_new)
        cost_new = float(r_new @ r_new)
        if cost_new < cost:
            x, r, J, cost = x_new, r_new, J_new, cost_new
            lam = max(lam / 10.0, 1e-9)
            if float(np.max(np.abs(step[:3]))) < 1e-7:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    return x, r, J


def fit(
    raw_gauss: FloatArray,
    down_body: FloatArray,
    field_prior_gauss: float | None,
    inclination_prior_rad: float | None,
    config: MagFitConfig | None = None,
    initial_hard_iron_gauss: FloatArray | None = None,
    heading_rad: FloatArray | None = None,
) -> MagFit:
    """Fit b, S, F, V to raw samples (N, 3) with their body-down unit vectors (N, 3). The coverage
    is that of ``heading_rad`` (the filter's yaw at each sample) where given, else of the corrected
    field's direction (which a wrong centre can make look complete: give the yaw). Samples whose
    residual is an outlier (a passing disturbance) are dropped and the fit is repeated once. Never
    raises on bad data: the result says why it is refused."""
    c = config or MagFitConfig()
    u = np.asarray(raw_gauss, dtype=float)
    d = np.asarray(down_body, dtype=float)
    n = len(u)
    if n < max(c.min_samples, 12):
        return MagFit(
            np.zeros(3), np.eye(3), math.nan, math.nan, np.eye(3), math.nan, 0, n, False,
            (f"too few samples: {n} < {c.min_samples}",),
        )  # fmt: skip
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    b = (
        np.asarray(initial_hard_iron_gauss, dtype=float).copy()
        if initial_hard_iron_gauss is not None
        else u.mean(axis=0) - np.mean(d, axis=0) * float(np.mean(np.sum(u * d, axis=1)))
    )
    F0 = field_prior_gauss
    m0 = u - b
    F = float(F0) if F0 is not None else float(np.mean(np.linalg.norm(m0, axis=1)))
    V0 = F * math.sin(inclination_prior_rad) if inclination_prior_rad is not None else None
    V = V0 if V0 is not None else float(np.mean(np.sum(m0 * d, axis=1)))
    priors = _priors(c, F0, F, V0, V, inclination_prior_rad)
    idx = np.array([p[0] for p in priors], dtype=np.intp)
    mean = np.array([p[1] for p in priors])
    w_prior = 1.0 / np.array([p[2] for p in priors])
    w = 1.0 / c.noise_gauss
    x0 = np.concatenate([b, np.zeros(6), [F, V]])
    x, r, J = _solve(u, d, x0, idx, mean, w_prior, w, c.iterations)
    # One outlier pass: a sample whose residual is beyond 4 RMS (and 4 noise sigmas) is dropped.
    r_data = r[: 2 * n] / w
    rms = float(np.sqrt(np.mean(r_data**2)))
    limit = 4.0 * max(rms, c.noise_gauss)
    keep = (np.abs(r_data[:n]) <= limit) & (np.abs(r_data[n:]) <= limit)
    n_used = int(keep.sum())
    if n_used < n and n_used >= max(c.min_samples, 12):
        u, d = u[keep], d[keep]
        if heading_rad is not None:
            heading_rad = np.asarray(heading_rad)[keep]
        x, r, J = _solve(u, d, x, idx, mean, w_prior, w, c.iterations)
        r_data = r[: 2 * n_used] / w
        rms = float(np.sqrt(np.mean(r_data**2)))
    else:
        n_used = n
    b, S, F, V = x[:3], _soft_matrix(x[3:9]), float(x[9]), float(x[10])
    H = J.T @ J
    try:
        cov = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        cov = np.full((11, 11), np.inf)
    scale = max(1.0, rms / c.noise_gauss) * c.correlation_factor
    cov = cov * scale**2
    cov_b: FloatArray = np.asarray(cov[:3, :3], dtype=float)
    s_sigma_fit: FloatArray = np.sqrt(np.maximum(np.diag(cov)[3:9], 0.0)).astype(float)
    sectors = (
        heading_coverage(heading_rad) if heading_rad is not None else heading_sectors((u - b) @ S.T, d)
    )
    reasons = _refusals(c, n_used, sectors, rms, cov_b, S, F)
    return MagFit(
        b.copy(), S, F, V, cov_b, rms, sectors, n_used, not reasons, tuple(reasons),
        soft_iron_sigma=s_sigma_fit, n_outliers=n - n_used,
    )  # fmt: skip


def _priors(
    c: MagFitConfig,
    F0: float | None,
    F: float,
    V0: float | None,
    V: float,
    inclination_prior_rad: float | None,
) -> list[tuple[int, float, float]]:
    """The prior rows of the fit: (index, mean, sigma) for b (0-2), s (3-8), F (9) and V (10)."""
    # Prior rows: (index, mean, sigma).
    priors: list[tuple[int, float, float]] = [(i, 0.0, c.hard_iron_prior_sigma_gauss) for i in range(3)]
    # Only the horizontal block of S (xx, yy, xy) is observable from yaw turns; the rows that
    # mix in body z need tumbling, and in flight they would absorb motor-current effects instead.
    s_sigma = c.soft_iron_sigma if c.soft_iron else 1e-6
    priors += [
        (3 + k, 0.0, s_sigma if (c.soft_iron_vertical or _SYM[k] in ((0, 0), (1, 1), (0, 1))) else 1e-6)
        for k in range(6)
    ]
    if F0 is not None:
        priors.append((9, float(F0), c.field_prior_sigma * float(F0)))
    else:  # the scale then rests on S's prior (a weak prior on F keeps the normal matrix regular)
        priors.append((9, F, 0.5 * F))
    if V0 is not None and inclination_prior_rad is not None:
        # V = F sin(incl): the inclination's sigma, plus the field strength's, along V.
        sig_v = math.hypot(
            F * math.cos(inclination_prior_rad) * math.radians(c.inclination_prior_sigma_deg),
            c.field_prior_sigma * F * math.sin(inclination_prior_rad),
        )
        priors.append((10, V0, sig_v))
    else:
        priors.append((10, V, 0.5 * max(abs(V), F)))
    return priors


def _refusals(
    c: MagFitConfig, n_used: int, sectors: int, rms: float, cov_b: FloatArray, S: FloatArray, F: float
) -> list[str]:
    """Why a fit is refused (empty: accepted)."""
    reasons: list[str] = []
    if n_used < c.min_samples:
        reasons.append(f"too few samples: {n_used} < {c.min_samples}")
    if sectors < c.min_heading_sectors:
        need = c.min_heading_sectors
        got = f"{sectors}/{N_HEADING_SECTORS}"
        reasons.append(f"poor heading coverage: {got} sectors of 45 deg (need {need})")
    if not rms <= c.max_rms_gauss:
        reasons.append(f"high residuals: RMS {1e3 * rms:.1f} mG > {1e3 * c.max_rms_gauss:.1f} mG")
    sig_h = math.sqrt(max(float(cov_b[0, 0]), float(cov_b[1, 1]), 0.0))
    if not sig_h <= c.max_sigma_gauss:
        limit_mg = 1e3 * c.max_sigma_gauss
        reasons.append(f"hard iron not observable: sigma {1e3 * sig_h:.1f} mG > {limit_mg:.1f} mG")
    ev = np.linalg.eigvalsh(S)
    if ev.min() < 1.0 / 1.5 or ev.max() > 1.5 or not (F > 0):
        reasons.append(f"soft-iron scale {ev.min():.3f}..{ev.max():.3f} outside [0.667, 1.5]")
    return reasons


class MagLearner:
    """The samples the fit runs on (a decimated window of raw fields with their body-down vectors)
    and the schedule: one sample per ``sample_interval_s``, a fit every ``fit_interval_s``."""

    def __init__(
        self,
        config: MagFitConfig,
        sample_interval_s: float,
        window_s: float,
        fit_interval_s: float,
    ) -> None:
        self.config = config
        self.sample_interval_s = sample_interval_s
        self.fit_interval_s = fit_interval_s
        self.capacity = max(config.min_samples, int(round(window_s / max(sample_interval_s, 1e-3))))
        self._raw = np.zeros((self.capacity, 3))
        self._down = np.zeros((self.capacity, 3))
        self._heading = np.zeros(self.capacity)
        self._n = 0  # samples held
        self._next = 0  # ring position
        self._last_sample_s = -math.inf
        self._last_fit_s = -math.inf
        self.fits = 0
        self.accepted = 0
        self.handoffs = 0  # accepted fits handed to the filter
        self.reference_rms: float | None = None  # RMS residual of the last accepted fit
        self._refused_since_s: float | None = None
        self.window_s = window_s
        self.last_fit: MagFit | None = None
        self.soft_iron: FloatArray = np.eye(3)  # of the fit in use (identity until one is accepted)
        self.heading_noise_var = 0.0  # rad^2: the fit's residual RMS over the horizontal field

    def add(
        self,
        t_s: float,
        raw_gauss: tuple[float, float, float],
        down_body: tuple[float, float, float],
        heading_rad: float = 0.0,
    ) -> None:
        # (three quarters: a 10 Hz compass with jittered stamps still gives every other sample at 0.2 s)
        if t_s - self._last_sample_s < 0.75 * self.sample_interval_s:
            return
        self._last_sample_s = t_s
        self._raw[self._next] = raw_gauss
        self._down[self._next] = down_body
        self._heading[self._next] = heading_rad
        self._next = (self._next + 1) % self.capacity
        self._n = min(self._n + 1, self.capacity)

    def renewed(self) -> MagLearner:
        """A learner of the same configuration and schedule, with no samples and no fit."""
        return MagLearner(
            self.config, self.sample_interval_s, self.capacity * self.sample_interval_s, self.fit_interval_s
        )

    def clear(self) -> None:
        """Forget the samples (not the fit in use): the offset they carry no longer holds."""
        self._n = 0
        self._next = 0

    def due(self, t_s: float) -> bool:
        return self._n >= self.config.min_samples and t_s - self._last_fit_s >= self.fit_interval_s

    def run(
        self,
        t_s: float,
        field_prior_gauss: float | None,
        inclination_prior_rad: float | None,
        initial_hard_iron_gauss: FloatArray | None = None,
    ) -> MagFit:
        self._last_fit_s = t_s
        self.fits += 1
        f = fit(
            self._raw[: self._n],
            self._down[: self._n],
            field_prior_gauss,
            inclination_prior_rad,
            self.config,
            initial_hard_iron_gauss,
            self._heading[: self._n],
        )
        ref = self.reference_rms
        if f.accepted and ref is not None and f.rms_gauss > 1.5 * ref + 0.002:
            # The model that explained the window no longer does: a disturbance or a change is in
            # it. Wait until it has passed out of the window (or lasted long enough to be the norm).
            f = replace(
                f,
                accepted=False,
                reasons=(f"residuals grew: RMS {1e3 * f.rms_gauss:.1f} mG > 1.5 x {1e3 * ref:.1f} mG + 2",),
            )
        if self._refused_since_s is None or f.accepted:
            self._refused_since_s = None if f.accepted else t_s
        refused_since = self._refused_since_s
        if refused_since is not None and ref is not None and t_s - refused_since >= self.window_s:
            self.reference_rms = None  # a whole window later the new residual level is the norm
        self.last_fit = f
        if f.accepted:
            self.accepted += 1
            self.reference_rms = f.rms_gauss
        return f

    @property
    def n_samples(self) -> int:
        return self._n
