"""Magnetic heading aid: tilt-compensated heading (the paper's eq. 4) with hard-iron states.

Fusion: the calibrated field m = m_meas - b_m is levelled with the filter's roll and pitch,
m_h = Ry(pitch) Rx(roll) m, and heading is psi_m = atan2(-m_h,y, m_h,x) + declination (eq. 4:
psi = -arctan(h_y / h_x), written with atan2 for all quadrants). Residual = wrap(psi_m - psi).
Jacobian for a NED-frame attitude error phi (C_true = Exp(phi) C_nom): the measured heading is
levelled with the *nominal* tilt, so a tilt error reaches it through the dip,
d residual / d phi = [-m_D m_N / H^2, -m_D m_E / H^2, 1] (field m in NED, H its horizontal
magnitude; |first two| = tan(dip), about 2 at mid latitudes). It is not the Euler-yaw Jacobian
[tan(pitch) cos(psi), tan(pitch) sin(psi), 1], which holds only for a heading levelled with the
true tilt. d residual / d b_m = [m_h,y, -m_h,x, 0] Ry Rx / |m_h,xy|^2.

The declination is the WMM's plus a learned correction (the DECLINATION state, prior sigma
``mag_declination_sigma_deg``): the heading is read with the nominal one, so a true declination
further east reads low (d residual / d delta_D = -1). The compass alone cannot tell it from yaw;
GNSS can, where the vehicle accelerates, and through P's yaw-declination correlation it is learned.
On ArduPilot SITL's logs (its field from its own declination table, 0.4 deg west of the WMM's at
Zurich) it learned -0.40 deg over the cruise flight; total attitude RMSE 0.69 -> 0.60 deg there,
0.58 -> 0.51 on the plane.

Control: rejected when the field norm or inclination differs from the reference (a disturbance,
not the earth's field), when pitch is too steep for a heading, or by the gate; heading then runs
on the gyro (HEADING_GYRO_ONLY after a while, MAG_DISTURBED now). The hard-iron states learn only
while the vehicle rotates enough to make them observable; otherwise their gain rows are zeroed,
so a steady heading error cannot be absorbed into a fake offset.

The reference is learned, not fixed: the WMM (or the field measured at alignment) is only its prior.
While the filter trusts its tilt, accepted samples pull the reference toward what the compass
really reads (a calibrated compass that reads 13 % low, a dip 6 deg off the model). A field that
departs from the reference is a disturbance, but only for a bounded time: a candidate reference
follows the samples, and once it has held steady for ``mag_reference_new_s`` (the first time:
``mag_reference_first_s``) it becomes the reference (as VQF's magnetic disturbance rejection does).
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core import mag_learner as mag_fit
from mav_ahrs.core.aid_sources.context import MASK_NO_MAG_BIAS, AidContext
from mav_ahrs.core.kalman import AidStatus, GateRecovery, Observation, correlated_noise_variance, reject
from mav_ahrs.core.latency import LagEstimator
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray, Quat, Vec3, quat_conjugate, quat_rotate, quat_to_euler, wrap_pi
from mav_ahrs.core.state import ATT, DECLINATION, ERROR_STATE_SIZE, MAG_BIAS

MAX_PITCH_FOR_HEADING_RAD = math.radians(75.0)


def level_matrix(roll: float, pitch: float) -> np.ndarray:
    """C_b^h = Ry(pitch) Rx(roll): body -> heading frame (level, x along the nose's heading)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


def tilt_compensated_heading(mag_body: Vec3, roll: float, pitch: float) -> float:
    """Eq. 4: magnetic heading (rad) from a calibrated body-frame field and roll, pitch."""
    m_h = level_matrix(roll, pitch) @ np.asarray(mag_body)
    return math.atan2(-m_h[1], m_h[0])


def observe(
    quat_wxyz: Quat,
    mag_meas_gauss: Vec3,
    mag_bias_gauss: Vec3,
    declination_rad: float,
    noise_var: float,
    gate_noise_var: float | None = None,
    yaw_rate_rad_s: float = 0.0,
    age_s: float = 0.0,
    soft_iron: np.ndarray | None = None,
) -> Observation:
    """``age_s``: how long before the current state the field was sensed (the sample's wait for the
    filter step plus the sensor's latency); the heading is compared with the yaw of that time,
    taken back at ``yaw_rate_rad_s``. ``soft_iron``: S of the learned correction m = S (u - b)
    (mav_ahrs.core.mag_learner); None is S = I."""
    roll, pitch, yaw = quat_to_euler(quat_wxyz)
    c_bh = level_matrix(roll, pitch)
    m = np.asarray(mag_meas_gauss) - np.asarray(mag_bias_gauss)
    if soft_iron is not None:
        m = soft_iron @ m
        c_bh_b = c_bh @ soft_iron  # d m_h / d(-b)
    else:
        c_bh_b = c_bh
    m_h = c_bh @ m
    horizontal_sq = float(m_h[0] ** 2 + m_h[1] ** 2)
    heading = math.atan2(-m_h[1], m_h[0]) + declination_rad
    residual = wrap_pi(heading - (yaw - yaw_rate_rad_s * age_s))
    h = np.zeros((1, ERROR_STATE_SIZE))
    # The heading is tilt-compensated with the nominal roll and pitch, so a tilt error phi_N, phi_E
    # moves it through the field's dip: residual = phi_D - (m_D / H^2)(m_N phi_N + m_E phi_E).
    cy, sy = math.cos(yaw), math.sin(yaw)
    m_n = cy * m_h[0] - sy * m_h[1]
    m_e = sy * m_h[0] + cy * m_h[1]
    down_per_h2 = float(m_h[2]) / max(horizontal_sq, 1e-12)  # tan(dip) / H
    h[0, ATT] = [-down_per_h2 * m_n, -down_per_h2 * m_e, 1.0]
    h[0, MAG_BIAS] = np.array([m_h[1], -m_h[0], 0.0]) @ c_bh_b / max(horizontal_sq, 1e-12)
    h[0, DECLINATION] = -1.0  # read with the nominal declination: a true one further east reads low
    return Observation(
        residual=np.array([residual]),
        jacobian=h,
        noise_variance=np.array([noise_var]),
        gate_noise_variance=None if gate_noise_var is None else np.array([gate_noise_var]),
        extra={"heading_rad": heading, "horizontal_gauss": math.sqrt(horizontal_sq)},
    )


def field_norm_and_inclination(quat_wxyz: Quat, mag_corrected_gauss: Vec3) -> tuple[float, float]:
    """|m| and inclination (rad, down positive) of a calibrated field resolved in NED."""
    mn, me, md = quat_rotate(quat_wxyz, mag_corrected_gauss)
    horizontal = math.hypot(mn, me)
    return math.sqrt(horizontal * horizontal + md * md), math.atan2(md, horizontal)


def new_learner(params: EstimatorParams) -> mag_fit.MagLearner:
    """The in-flight hard-iron learner the parameters describe (mav_ahrs.core.mag_learner)."""
    p = params
    return mag_fit.MagLearner(
        mag_fit.MagFitConfig(
            soft_iron=p.enable_mag_learner_soft_iron,
            soft_iron_vertical=False,
            field_prior_sigma=p.mag_learner_field_prior_fraction,
            max_sigma_gauss=p.mag_learner_max_sigma_gauss,
            max_rms_gauss=p.mag_learner_max_rms_gauss,
            min_heading_sectors=p.mag_learner_min_heading_sectors,
        ),
        p.mag_learner_sample_interval_s,
        p.mag_learner_window_s,
        p.mag_learner_fit_interval_s,
    )


class MagHeadingControl:
    """Start / reject / recover policy for the magnetic heading, hard-iron observability (the gain
    mask), and the hand-off of the in-flight learner's fits (mav_ahrs.core.mag_learner)."""

    def __init__(self, params: EstimatorParams) -> None:
        self.learner = new_learner(params)
        self.last_fused_input_s: float | None = None  # stamp of the last sample taken to a filter step
        self.hard_iron_suspect_checked = False
        self.gate = GateRecovery(params.mag_gate_sigma, recovery_s=10.0)
        self.noise_var = params.mag_heading_noise_rad**2
        self.norm_tolerance = params.mag_norm_tolerance
        self.inclination_tolerance_rad = math.radians(params.mag_inclination_tolerance_deg)
        self.learn_min_rate_rad_s = params.mag_bias_learn_min_rate_rad_s
        self.delay = LagEstimator(params.mag_delay_s, max_s=0.3)
        self.reference_norm_gauss: float | None = None
        self.reference_inclination_rad: float | None = None
        self.rotation_rate_lp_rad_s = 0.0
        self.learn_tau_s = params.mag_reference_learn_s
        self.new_reference_s = params.mag_reference_new_s
        self.first_reference_s = params.mag_reference_first_s
        self.reference_confirmed = False  # a reference has been accepted from the data once
        self.reference_changes = 0
        self._candidate: tuple[float, float] | None = None
        self._candidate_since_s = 0.0
        self._last_t_s: float | None = None

    def set_reference(self, norm_gauss: float, inclination_rad: float) -> None:
        self.reference_norm_gauss = norm_gauss
        self.reference_inclination_rad = inclination_rad

    def _off(self, norm: float, inclination: float, ref: tuple[float | None, float | None]) -> str:
        ref_norm, ref_incl = ref
        if ref_norm is not None and abs(norm / ref_norm - 1.0) > self.norm_tolerance:
            return "field norm off reference"
        if ref_incl is not None and abs(inclination - ref_incl) > self.inclination_tolerance_rad:
            return "inclination off reference"
        return ""

    def precheck(
        self,
        quat_wxyz: Quat,
        corrected_gauss: Vec3,
        pitch_rad: float,
        time_s: float = 0.0,
        tilt_trusted: bool = True,
    ) -> str:
        """Empty if usable, else why not. Learns the reference from usable samples (see the docstring)."""
        if abs(pitch_rad) > MAX_PITCH_FOR_HEADING_RAD:
            return "pitch too steep for heading"
        norm, inclination = field_norm_and_inclination(quat_wxyz, corrected_gauss)
        dt = 0.0 if self._last_t_s is None else max(0.0, time_s - self._last_t_s)
        self._last_t_s = time_s
        cand = self._candidate
        if cand is None or self._off(norm, inclination, cand):
            self._candidate, self._candidate_since_s = (norm, inclination), time_s
        else:
            a = min(1.0, dt / 2.0)
            self._candidate = (cand[0] + a * (norm - cand[0]), cand[1] + a * (inclination - cand[1]))
        reason = self._off(norm, inclination, (self.reference_norm_gauss, self.reference_inclination_rad))
        if not reason:
            ref_norm, ref_incl = self.reference_norm_gauss, self.reference_inclination_rad
            if tilt_trusted and ref_norm is not None and ref_incl is not None:
                a = min(1.0, dt / self.learn_tau_s)
                self.reference_norm_gauss = ref_norm + a * (norm - ref_norm)
                self.reference_inclination_rad = ref_incl + a * (inclination - ref_incl)
            return ""
        hold_s = self.new_reference_s if self.reference_confirmed else self.first_reference_s
        if tilt_trusted and self._candidate is not None and time_s - self._candidate_since_s >= hold_s:
            # A lasting change (another site, a new installation, a model that is off): adopt it.
            self.reference_norm_gauss, self.reference_inclination_rad = self._candidate
            self.reference_confirmed = True
            self.reference_changes += 1
            return ""
        return reason

    def learn_delay(self, t_s: float, residual_rad: float, yaw_rate_rad_s: float, used_lag_s: float) -> None:
        """Scores the compass lags (mav_ahrs.core.latency) while turning: the heading residual grows
        by the yaw rate per second of lag."""
        if abs(yaw_rate_rad_s) < 0.05:
            return

        def residual_at(lag: float) -> float:
            return residual_rad + yaw_rate_rad_s * (lag - used_lag_s)

        self.delay.update(t_s, residual_at, self.noise_var)

    def confirm(self) -> None:
        """A sample was fused against the reference: it now stands on data, not on the prior alone."""
        self.reference_confirmed = True

    def update_rotation_rate(self, yaw_rate_rad_s: float, dt_s: float, tau_s: float = 5.0) -> None:
        alpha = min(1.0, dt_s / tau_s)
        self.rotation_rate_lp_rad_s += alpha * (abs(yaw_rate_rad_s) - self.rotation_rate_lp_rad_s)

    @property
    def bias_observable(self) -> bool:
        return self.rotation_rate_lp_rad_s >= self.learn_min_rate_rad_s

    def step(self, ctx: AidContext, sample: tuple[float, Vec3] | None) -> None:
        """The newest sample (its time, the raw field in gauss), if one came since the last filter
        step: run the learner when due, check the sample, feed the learner, fuse or reject."""
        if sample is None:
            return
        t = ctx.inputs.time_s
        t_mag, m = sample
        p = ctx.params
        x = ctx.nominal
        last = self.last_fused_input_s
        mag_interval = t_mag - last if last is not None else 0.0
        self.last_fused_input_s = t_mag
        status = ctx.status("mag_heading")
        status.active = p.enable_mag_aid
        # P as fused so far in this step, not cached: the cache is keyed on the step, and the
        # fusions below change P again (a cached value would be the output's stale sigma).
        sig_roll, sig_pitch, _ = ctx.attitude_sigmas()
        tilt_trusted = max(sig_roll, sig_pitch) < p.attitude_valid_sigma_rad
        learner = self.learner if p.enable_mag_learner else None
        if learner is not None and tilt_trusted and learner.due(t):
            self._run_learner(ctx, learner, m)
        soft = learner.soft_iron if learner is not None and learner.accepted else None
        suspect = (
            soft is None and learner is not None and ctx.wmm_field is not None
            and self._hard_iron_suspect(ctx)
        )  # fmt: skip
        reason = self._reason(ctx, m, soft, t_mag, tilt_trusted, suspect)
        # The learner takes the samples the compass check passes (a disturbance is not the
        # installation's iron); before its first fit every sample, and its residual test guards.
        if learner is not None and tilt_trusted and (not learner.accepted or reason in ("", "disabled")):
            _, _, yaw_now = quat_to_euler(x.quat_wxyz)
            learner.add(t_mag, m, quat_rotate(quat_conjugate(x.quat_wxyz), (0.0, 0.0, 1.0)), yaw_now)
        if reason:
            reject(status, reason)
            return
        self._fuse(ctx, status, sample, mag_interval, soft)

    def _reason(
        self,
        ctx: AidContext,
        m: Vec3,
        soft: FloatArray | None,
        t_mag: float,
        tilt_trusted: bool,
        suspect: bool,
    ) -> str:
        """Why the sample is not fused ("" if it may be)."""
        x = ctx.nominal
        b = x.mag_bias_gauss
        corrected_m = (m[0] - b[0], m[1] - b[1], m[2] - b[2])
        if soft is not None:
            cm = soft @ np.asarray(corrected_m)
            corrected_m = (float(cm[0]), float(cm[1]), float(cm[2]))
        _, pitch, _ = quat_to_euler(x.quat_wxyz)
        reason = (
            self.precheck(x.quat_wxyz, corrected_m, pitch, t_mag, tilt_trusted)
            if ctx.params.enable_mag_aid
            else "disabled"
        )
        if suspect and not reason:
            reason = "hard iron unknown (field off the WMM)"
        return reason

    def _fuse(
        self,
        ctx: AidContext,
        status: AidStatus,
        sample: tuple[float, Vec3],
        mag_interval: float,
        soft: FloatArray | None,
    ) -> None:
        p = ctx.params
        x = ctx.nominal
        t = ctx.inputs.time_s
        yaw_rate = ctx.inputs.yaw_rate_rad_s
        t_mag, m = sample
        learner = self.learner if p.enable_mag_learner else None
        noise = correlated_noise_variance(p.mag_heading_noise_rad, p.mag_error_correlation_s, mag_interval)
        fit_noise = learner.heading_noise_var if learner is not None and soft is not None else 0.0
        # The learned correction leaves the fit's residual unexplained: part of the noise.
        noise += correlated_noise_variance(
            math.sqrt(fit_noise), p.mag_error_correlation_s, mag_interval
        ) if fit_noise > 0.0 else 0.0
        lag_s = self.delay.lag_s
        obs = observe(
            x.quat_wxyz,
            m,
            x.mag_bias_gauss,
            ctx.declination_rad,
            noise,
            self.noise_var,
            yaw_rate_rad_s=yaw_rate,
            age_s=max(0.0, t - t_mag) + lag_s,
            soft_iron=soft,
        )
        if ctx.gnss_in_use():  # else tilt errors in turns would pass for compass lag
            self.learn_delay(t, float(obs.residual[0]), yaw_rate, lag_s)
        # Unobservable hard iron stays a Schmidt "consider" state: no gain, but its
        # correlation with heading is kept, so its uncertainty stays in the heading sigma.
        mask = None if self.bias_observable else MASK_NO_MAG_BIAS
        if ctx.gate_and_fuse(status, obs, self.gate, mask):
            self.confirm()

    def _hard_iron_suspect(self, ctx: AidContext) -> bool:
        """Before any accepted fit: a field reference that the data have moved far off the WMM's
        (a passing disturbance does not move the reference) means an uncompensated hard iron:

        * its strength off by more than mag_hard_iron_suspect_fraction of the WMM's: the hard iron is
          at least the difference;
        * its horizontal part off by more than mag_hard_iron_suspect_horizontal_fraction of the
          WMM's: the hard iron's horizontal part is at least the difference, and the heading, which is
          the horizontal field's direction, can be off by up to asin(that / the horizontal field read).

        The hard-iron sigma grows to the distance between the two fields (the least hard iron that
        explains it, whatever the yaw) and the yaw sigma to the heading error that hard iron can
        cause, and the heading is not fused until the learner has a fit."""
        assert ctx.wmm_field is not None
        wmm_norm, wmm_incl = ctx.wmm_field
        ref, ref_incl = self.reference_norm_gauss, self.reference_inclination_rad
        if ref is None or ref_incl is None:
            return False
        p = ctx.params
        off = abs(ref - wmm_norm)
        wmm_horizontal, ref_horizontal = wmm_norm * math.cos(wmm_incl), ref * math.cos(ref_incl)
        off_horizontal = abs(ref_horizontal - wmm_horizontal)
        if (
            off <= p.mag_hard_iron_suspect_fraction * wmm_norm
            and off_horizontal <= p.mag_hard_iron_suspect_horizontal_fraction * wmm_horizontal
        ):
            return False
        if not self.hard_iron_suspect_checked:
            self.hard_iron_suspect_checked = True
            ctx.counters["mag_hard_iron_suspect"] += 1
            least = math.hypot(off_horizontal, ref * math.sin(ref_incl) - wmm_norm * math.sin(wmm_incl))
            ctx.reset_states(MAG_BIAS, least * least)
            cov = ctx.covariance
            turn = max(
                math.asin(min(1.0, off / max(wmm_horizontal, 1e-6))),
                math.asin(min(1.0, off_horizontal / max(ref_horizontal, 1e-6))),
            )
            a = ATT.start + 2
            cov[a, a] = max(cov[a, a], turn * turn)
            ctx.covariance_changed()
        return True

    def _run_learner(self, ctx: AidContext, learner: mag_fit.MagLearner, m: Vec3) -> None:
        """Fit the learner's window and give an accepted fit to the filter (mav_ahrs.core.mag_learner).

        * The filter's hard iron agrees with the fit (Mahalanobis distance^2 <= 25 over both
          covariances) and the fit knows it better (half the variance or less): the fit is fused
          as a measurement of the MAG_BIAS states (independent of the heading, so with its own
          covariance), which keeps their correlations with the yaw.
        * It disagrees, or the soft iron changed: the filter's hard iron was wrong (never learned, or
          learned through a wrong heading). :meth:`_take_fit` replaces it.
        """
        x = ctx.nominal
        prior_f, prior_incl = ctx.wmm_field if ctx.wmm_field is not None else (None, None)
        had_fit = learner.accepted > 0
        old_b = np.asarray(x.mag_bias_gauss)
        f = learner.run(ctx.inputs.time_s, prior_f, prior_incl, old_b if had_fit else None)
        ctx.counters["mag_learner_fits"] += 1
        if not f.accepted:
            return
        ctx.counters["mag_learner_accepted"] += 1
        cov = ctx.covariance
        new_b = f.hard_iron_gauss
        new_soft = f.significant_soft_iron(learner.soft_iron)
        cov_b = f.hard_iron_cov + np.eye(3) * 1e-8
        diff = new_b - old_b
        held = cov[MAG_BIAS, MAG_BIAS]
        try:
            d2 = float(diff @ np.linalg.solve(held + cov_b, diff))
        except np.linalg.LinAlgError:
            d2 = math.inf
        soft_change = float(np.max(np.abs(new_soft - learner.soft_iron)))
        horizontal = math.sqrt(max(f.field_gauss**2 - f.vertical_gauss**2, 1e-6))
        excess = max(0.0, f.rms_gauss**2 - learner.config.noise_gauss**2)
        # A hard iron suspected before the first fit: the heading so far is of the uncorrected
        # compass, and the field reference is of the uncorrected field; the fit replaces both.
        suspected_first = not had_fit and self.hard_iron_suspect_checked
        if suspected_first or not (d2 <= 25.0 and soft_change <= 0.02):
            self._take_fit(ctx, learner, m, (new_b, new_soft, cov_b), excess / horizontal**2, horizontal)
            return
        if float(np.trace(held)) <= 2.0 * float(np.trace(cov_b)):
            return  # the filter knows it as well already
        # Decorrelated: R must be diagonal (cov_b = V diag(w) V^T, measure V^T b).
        w, vecs = np.linalg.eigh(cov_b)
        h = np.zeros((3, ERROR_STATE_SIZE))
        h[:, MAG_BIAS] = vecs.T
        obs = Observation(residual=vecs.T @ diff, jacobian=h, noise_variance=np.maximum(w, 1e-10))
        ctx.fuse_unconditionally(obs)
        learner.heading_noise_var = excess / horizontal**2
        ctx.covariance_changed()
        ctx.counters["mag_learner_fused"] += 1

    def _take_fit(
        self,
        ctx: AidContext,
        learner: mag_fit.MagLearner,
        m: Vec3,
        fit: tuple[FloatArray, FloatArray, FloatArray],
        heading_noise_var: float,
        horizontal: float,
    ) -> None:
        """The fit (hard iron, soft iron, hard-iron covariance) replaces the filter's hard iron with its
        covariance and no correlations, and a yaw more than 3 sigma off the heading the compass now
        gives is reset to it (as EKF3's yaw reset does; the velocity turns with it, so that the
        vehicle-model aids do not pull the old yaw back). The field reference becomes the fit's
        strength and dip."""
        x = ctx.nominal
        new_b, new_soft, cov_b = fit
        x.mag_bias_gauss = (float(new_b[0]), float(new_b[1]), float(new_b[2]))
        learner.soft_iron = new_soft
        learner.heading_noise_var = heading_noise_var
        cov = ctx.covariance
        cov[MAG_BIAS, :] = 0.0
        cov[:, MAG_BIAS] = 0.0
        cov[MAG_BIAS, MAG_BIAS] = cov_b
        roll, pitch, yaw = quat_to_euler(x.quat_wxyz)
        corrected = tuple(new_soft @ (np.asarray(m) - new_b))
        heading = tilt_compensated_heading(corrected, roll, pitch) + ctx.declination_rad
        turn = math.remainder(heading - yaw, 2.0 * math.pi)
        sig_b = math.sqrt(max(float(cov_b[0, 0]), float(cov_b[1, 1])))
        heading_var = (sig_b / horizontal) ** 2 + ctx.params.mag_heading_noise_rad**2
        a = ATT.start + 2
        yaw_unknown = float(cov[a, a]) > ctx.params.heading_valid_sigma_rad**2
        if yaw_unknown or turn * turn > 9.0 * (float(cov[a, a]) + heading_var):
            ctx.turn_heading(turn)
            cov = ctx.covariance
            cov[a, :] = 0.0
            cov[:, a] = 0.0
            cov[a, a] = heading_var
            ctx.counters["mag_learner_yaw_resets"] += 1
        ctx.covariance_changed()
        # The reference: the field as the new correction gives it (the fit's F is of its own scale).
        ref_norm, ref_incl = field_norm_and_inclination(x.quat_wxyz, corrected)
        self.set_reference(ref_norm, ref_incl)
        self.reference_confirmed = True
        learner.handoffs += 1
        ctx.counters["mag_learner_handoffs"] += 1
