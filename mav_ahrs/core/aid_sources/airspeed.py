"""Airspeed aid (fixed-wing, no GNSS): a pitot's airspeed and the sideslip constraint.

Without GNSS the velocity state is read as the air-relative velocity (as for the rotor-drag aid):
a steady wind adds no acceleration, and gusts are process noise. A fixed-wing flies nose first,
so two measurements tie that velocity to the body:

* the true airspeed, |v| = TAS, with TAS = EAS sqrt(rho_0 / rho(h)) (the autopilot's VFR_HUD
  airspeed is the equivalent airspeed; rho from the ISA at the baro height);
* no sideslip in coordinated flight: the body-lateral air velocity (C^T v)_y = 0, with a noise of
  ``airspeed_sideslip_sigma_rad`` times the airspeed (ArduPilot EKF3 fuses the same synthetic
  sideslip).

With the velocity observed, a sustained turn's centripetal acceleration (v x omega) is in the
velocity dynamics, so the accelerometer is no longer read as a tilted gravity vector there: the
centripetal compensation comes from the filter itself, not from a formula applied to the gravity
aid.

Jacobians, with C = Exp(phi) C_nom: d|v|/dv = v^T / |v|; v_b = C_nom^T v + C_nom^T [v x] phi, so
d v_b,y / d v = (C_nom^T)_y and d v_b,y / d phi = (C_nom^T [v x])_y.

The pitot's scale is learned, because it matters: through the sideslip constraint a 3 % airspeed
error turns the velocity, and so the heading, 3 % faster than the gyro in a turn (ArduPilot's
SITL plane reads 1.2 m/s, 5 %, under its true airspeed), which the gyro-bias states then absorb,
with opposite signs in opposite turns. In a steady turn the air-relative speed is also
|a_horizontal| / |yaw rate| (the air-mass circle, whatever the steady wind), so the ratio of that
to the pitot's TAS, low-passed over turns (``SCALE_TAU_S``), is the scale applied (a
consider-style correction outside the filter, as the drag aid's thrust-axis offset is).

Control: only for a fixed-wing (configured, or from HEARTBEAT's MAV_TYPE), while GNSS is not in
use, armed (where the autopilot says), above ``airspeed_min_m_s`` (a pitot at rest reads noise
or, uncalibrated, an offset).
At a start, or after ``airspeed_timeout_s`` without a fused sample, the velocity is taken from the
airspeed along the body x axis and its correlations are forgotten: |v| has no useful slope at v = 0.
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.aid_sources.context import MASK_NO_YAW, AidContext
from mav_ahrs.core.aid_sources.vehicle import Vehicle
from mav_ahrs.core.baro import pressure_from_altitude
from mav_ahrs.core.kalman import GateRecovery, Observation
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import Quat, Vec3, quat_to_dcm, skew
from mav_ahrs.core.state import ATT, ERROR_STATE_SIZE, GYRO_BIAS, GYRO_SCALE_Z, VEL

SEA_LEVEL_DENSITY_KG_M3 = 1.225  # ISA
GAS_CONSTANT_AIR_J_KG_K = 287.053
ISA_LAPSE_K_M = 0.0065
ISA_SEA_LEVEL_K = 288.15
SAMPLE_MAX_AGE_S = 0.5  # an older sample describes another part of the flight
MAX_AIRSPEED_M_S = 150.0  # beyond any airframe this estimator is for: a wrong unit or a bad packet
TIME_RESET_S = 1.0  # as the estimator's: a step back larger than this is an autopilot reboot
SCALE_TAU_S = 20.0  # the pitot scale's low-pass over turning time
SCALE_MIN_RATE_RAD_S = 0.15  # a turn: below this |a| / |omega| is too noisy
SCALE_MIN_ACCEL_M_S2 = 2.0
SCALE_LIMITS = (0.8, 1.25)
# Heading stays the compass's: what is left of a pitot scale error would turn the yaw and the gyro's
# z bias in every turn (the residual scale, not the heading, is what the turn shows).
MASK_TILT_ONLY = MASK_NO_YAW.copy()
MASK_TILT_ONLY[GYRO_BIAS.start + 2] = 0.0
MASK_TILT_ONLY[GYRO_SCALE_Z] = 0.0


def true_airspeed_m_s(eas_m_s: float, height_m: float) -> float:
    """EAS -> TAS at an ISA height (troposphere)."""
    h = min(max(height_m, -500.0), 11000.0)
    density = pressure_from_altitude(h) / (GAS_CONSTANT_AIR_J_KG_K * (ISA_SEA_LEVEL_K - ISA_LAPSE_K_M * h))
    return eas_m_s * math.sqrt(SEA_LEVEL_DENSITY_KG_M3 / density)


def observe(
    quat_wxyz: Quat,
    velocity_ned_m_s: Vec3,
    tas_m_s: float,
    airspeed_var: float,
    sideslip_sigma_rad: float,
) -> Observation:
    """Residuals [TAS - |v|, 0 - v_b,y]. |v| has no slope at v = 0: the control starts the velocity
    from the airspeed before it observes."""
    c_bn = quat_to_dcm(quat_wxyz)
    v_n = np.asarray(velocity_ned_m_s, dtype=float)
    speed = max(float(np.linalg.norm(v_n)), 1e-3)  # the control restarts a velocity this small
    lateral_row = c_bn.T[1, :]
    h = np.zeros((2, ERROR_STATE_SIZE))
    h[0, VEL] = v_n / speed
    h[1, VEL] = lateral_row
    h[1, ATT] = lateral_row @ skew(v_n)
    residual = np.array([tas_m_s - speed, -float(lateral_row @ v_n)])
    sideslip_var = (sideslip_sigma_rad * max(tas_m_s, speed)) ** 2
    return Observation(residual=residual, jacobian=h, noise_variance=np.array([airspeed_var, sideslip_var]))


class AirspeedControl:
    """Whether the airspeed aid runs (enabled, a fixed-wing, no GNSS, flying), its start and gate."""

    def __init__(self, params: EstimatorParams, vehicle: Vehicle | None = None) -> None:
        self.vehicle = vehicle if vehicle is not None else Vehicle(params.vehicle_model)
        self.min_m_s = params.airspeed_min_m_s
        self.timeout_s = params.airspeed_timeout_s
        self.airspeed_var = params.airspeed_noise_m_s**2
        self.sideslip_sigma_rad = params.airspeed_sideslip_sigma_rad
        self.gate = GateRecovery(params.airspeed_gate_sigma, recovery_s=10.0)
        self.last_fused_s: float | None = None
        self.scale = 1.0  # true airspeed / the pitot's TAS, learned in turns

    def learn_scale(self, tas_m_s: float, accel_ned_m_s2: Vec3, yaw_rate_rad_s: float, dt_s: float) -> None:
        """Low-pass the kinematic air speed |a_h| / |omega| over the pitot's TAS, in steady turns."""
        a_h = math.hypot(accel_ned_m_s2[0], accel_ned_m_s2[1])
        if abs(yaw_rate_rad_s) < SCALE_MIN_RATE_RAD_S or a_h < SCALE_MIN_ACCEL_M_S2 or tas_m_s <= 0.0:
            return
        ratio = (a_h / abs(yaw_rate_rad_s)) / tas_m_s
        if not SCALE_LIMITS[0] <= ratio <= SCALE_LIMITS[1]:
            return  # not a steady coordinated turn (a pull-up, a gust)
        self.scale += min(1.0, dt_s / SCALE_TAU_S) * (ratio - self.scale)

    def admit(self, last_s: float | None, t_s: object, eas_m_s: object) -> tuple[str, float]:
        """'accepted', 'ignored' (not a fixed-wing; NaN, which PX4 sends for "no airspeed sensor")
        or 'rejected' (a bad time, a negative or absurd value: a fault), and the time as a float."""
        try:
            t, v = float(t_s), float(eas_m_s)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return "rejected", math.nan
        if not math.isfinite(t) or (last_s is not None and last_s - TIME_RESET_S <= t < last_s):
            return "rejected", t  # a big step back is a reboot, and is taken
        if self.vehicle.model != "fixed_wing" or math.isnan(v):
            return "ignored", t
        if not 0.0 <= v <= MAX_AIRSPEED_M_S:
            return "rejected", t
        return "accepted", t

    def precheck(
        self, enabled: bool, gnss_in_use: bool, t_s: float, sample: tuple[float, float] | None
    ) -> str:
        """Empty if the aid runs this step, else why not."""
        if not enabled:
            return "disabled"
        if self.vehicle.model != "fixed_wing":
            return "not a fixed-wing"
        if gnss_in_use:
            return "GNSS in use"
        if self.vehicle.disarmed:  # ArduPilot's SITL pitot reads 11 m/s at rest before arming
            return "disarmed"
        if sample is None or t_s - sample[0] > SAMPLE_MAX_AGE_S:
            return "no recent airspeed"
        if not sample[1] >= self.min_m_s:
            return "below the minimum airspeed"
        return ""

    def step(self, ctx: AidContext, sample: tuple[float, float] | None) -> None:
        """``sample``: the newest (time, EAS m/s) since the last step, if any. Sets ``ctx.airspeed_on``."""
        t = ctx.inputs.time_s
        status = ctx.status("airspeed")
        why = self.precheck(ctx.params.enable_airspeed_aid, ctx.gnss_in_use(), t, sample)
        recent = self.last_fused_s is not None and 0.0 <= t - self.last_fused_s <= self.timeout_s
        if why:
            # Between two samples the aid still carries the velocity (a 10 Hz pitot, 12.5 Hz steps).
            ctx.airspeed_on = recent and why == "no recent airspeed"
            status.active = ctx.airspeed_on
            if not ctx.airspeed_on:
                status.fused = False
            return
        assert sample is not None
        x = ctx.nominal
        pitot_tas = true_airspeed_m_s(sample[1], x.height_m)
        tas = self.scale * pitot_tas
        status.active = ctx.airspeed_on = True
        v = x.velocity_ned_m_s
        # A non-finite or near-rest velocity has no |v| slope to fuse against: start again.
        if not recent or not math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) >= 0.5 * self.min_m_s:
            self._start(ctx, tas)
        obs = observe(x.quat_wxyz, x.velocity_ned_m_s, tas, self.airspeed_var, self.sideslip_sigma_rad)
        if ctx.gate_and_fuse(status, obs, self.gate, MASK_TILT_ONLY):
            self.last_fused_s = t
            v_d = x.velocity_ned_m_s[2]
            horizontal_tas = math.sqrt(max(pitot_tas * pitot_tas - v_d * v_d, 0.0))  # a_h = V_h omega
            inputs = ctx.inputs
            self.learn_scale(horizontal_tas, ctx.accel_ned_m_s2, inputs.yaw_rate_rad_s, inputs.interval_s)

    def _start(self, ctx: AidContext, tas_m_s: float) -> None:
        """The horizontal velocity along the nose at the airspeed (the baro-aided climb rate kept),
        its correlations forgotten."""
        x = ctx.nominal
        nose = quat_to_dcm(x.quat_wxyz)[:, 0]
        v_d = x.velocity_ned_m_s[2] if math.isfinite(x.velocity_ned_m_s[2]) else 0.0
        heading = math.atan2(float(nose[1]), float(nose[0]))
        v_h = math.sqrt(max(tas_m_s * tas_m_s - v_d * v_d, 0.0))
        x.velocity_ned_m_s = (v_h * math.cos(heading), v_h * math.sin(heading), v_d)
        variance = ctx.params.airspeed_noise_m_s**2 + (0.1 * tas_m_s) ** 2
        ctx.reset_states(slice(VEL.start, VEL.start + 2), variance)
        self.gate = GateRecovery(ctx.params.airspeed_gate_sigma, recovery_s=10.0)
        ctx.counters["airspeed_starts"] += 1
