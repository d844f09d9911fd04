"""Rotor-drag aid (multirotor, no GNSS): the horizontal specific force tells the air velocity.

A multirotor's thrust is along body z, so the accelerometer's body x and y read only the drag of
the air flowing through the rotors: f_b,xy = -(k1 + k2 |v_b|) v_b (per axis, v_b = C^T v the air
velocity in the body frame). PX4 EKF2 fuses the same relation (its momentum-drag and ballistic
coefficients). Fused, it makes the velocity observable, and through the velocity dynamics
(-[f^n x] phi) the tilt: a sustained orbit or a long acceleration no longer has to be read as a
tilted gravity vector.

Without GNSS there is no ground reference, so the horizontal velocity state is then read as the
air-relative velocity: a steady wind adds no acceleration, and gusts are process noise. On the
ground that state was the ground's velocity; at lift-off (the height ``LIFTOFF_HEIGHT_M`` above
where the aid started) it becomes the air's, which differs by the unknown wind, so the wind's
variance (``drag_wind_sigma_m_s``) is added to it. Without that, ArduPilot SITL's vibe flight
(7 m/s wind) read the wind's drag at take-off as a 3.8 deg pitch error at sigma 0.6 deg. The same
happens at once when the aid takes over from GNSS (the fix lost in flight): the velocity was the
ground's until then.

Default coefficients: k1 = 0.25 1/s and k2 = 0.035 1/m, a least-squares fit to ArduPilot's SITL
quad (body x and y alike, residual 0.015 m/s^2 in still air); a real airframe has its own
(``drag_linear_per_s``, ``drag_quadratic_per_m``). The rotor term grows with thrust: k1 is taken
at hover and scaled by (T / T_hover) ** ``drag_thrust_exponent``, with T / T_hover the interval's
mean body-z specific force over g (clamped at 0.2): 1 / cos 20 deg = 1.064 in a level 20-deg-bank
turn, less where the drag itself lifts a fast, nose-down vehicle (0.92-1.06 in our SITL's orbits).
With a constant k1, ArduPilot SITL's cruise orbits read the difference as tilt (no-GNSS tilt RMSE
0.46 -> 0.32 deg with the scaling). The ratio is a measured input to this observation, not a
state: its dependence on the z accelerometer bias (0.3 m/s^2 is 3 % of g) is left out of H.

Jacobians, with C = Exp(phi) C_nom: v_b = C_nom^T v + C_nom^T [v x] phi, so
d f_b / d v = D C_nom^T and d f_b / d phi = D C_nom^T [v x], with D = -diag(k1 + 2 k2 |v_b,i|);
the accelerometer bias adds to the measurement (H = I on its x, y).

A thrust axis that is not the IMU's z (a board mounted 2 deg off: 0.34 m/s^2 in hover, PX4's
sample log) or a tilted ground adds a body-fixed offset that no wind or velocity explains: it
turns with the vehicle. It is learned outside the filter as the slow mean of the residual
(``offset_tau_s``), as a consider-style correction: fast enough for a take-off, too slow to eat
the velocity information the residual carries. It is learned only near hover (body air speed below
``offset_learn_max_speed_m_s``): the drag model's own error grows with the speed, and in a turn it
is not body-fixed. Learned in every phase, ArduPilot SITL's cruise flight (no GNSS) took the model
error of one 40 m orbit as an offset and carried it into the next, flown the other way: roll 0.6 deg
off for 40 s at sigma 0.3 deg (roll within 2 sigma 0.88; gated, 0.98).

Drag gives no yaw: in still air, the whole trajectory turned about the local down axis gives the
same body velocities and specific forces. The linearised filter finds yaw information in it all
the same, once the velocity corrections have moved the nominal trajectory off the one its
Jacobians assume (ArduPilot SITL's uncalibrated-compass flight: the yaw variance fell 55-fold in
60 s of drag with the compass refused, to a yaw 27 deg off and a sigma of 11 deg). So the yaw gets
no gain from it (MASK_NO_YAW); its correlation with the velocity stays in P.
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.aid_sources.context import MASK_NO_YAW, AidContext
from mav_ahrs.core.aid_sources.vehicle import Vehicle
from mav_ahrs.core.kalman import GateRecovery, Observation
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import Quat, Vec3, quat_to_dcm, skew
from mav_ahrs.core.state import ACCEL_BIAS, ATT, ERROR_STATE_SIZE, VEL

LIFTOFF_HEIGHT_M = 1.0  # above the height where the aid started: airborne, in the wind
MIN_THRUST_RATIO = 0.2  # a near-free-fall interval does not switch the rotor drag off


def thrust_ratio(mean_accel_m_s2: Vec3, accel_bias_m_s2: Vec3, gravity_m_s2: float) -> float:
    """T / T_hover: the interval's bias-corrected body-z specific force (thrust per mass) over g."""
    return max(MIN_THRUST_RATIO, -(mean_accel_m_s2[2] - accel_bias_m_s2[2]) / gravity_m_s2)


def observe(
    quat_wxyz: Quat,
    velocity_ned_m_s: Vec3,
    accel_bias_m_s2: Vec3,
    mean_accel_m_s2: Vec3,
    linear_per_s: float,
    quadratic_per_m: float,
    noise_var: float,
    offset_m_s2: tuple[float, float] = (0.0, 0.0),
) -> Observation:
    """``linear_per_s``: the rotor drag at this interval's thrust (see :func:`thrust_ratio`)."""
    c_bn = quat_to_dcm(quat_wxyz)
    v_n = np.asarray(velocity_ned_m_s)
    v_b = c_bn.T @ v_n
    predicted = np.zeros(2)
    slope = np.zeros((2, 2))
    for i in range(2):
        drag_i = -(linear_per_s + quadratic_per_m * abs(v_b[i])) * v_b[i]
        predicted[i] = drag_i + accel_bias_m_s2[i] + offset_m_s2[i]
        slope[i, i] = -(linear_per_s + 2.0 * quadratic_per_m * abs(v_b[i]))
    residual = np.array([mean_accel_m_s2[0], mean_accel_m_s2[1]]) - predicted
    c_t = c_bn.T[:2, :]
    h = np.zeros((2, ERROR_STATE_SIZE))
    h[:, VEL] = slope @ c_t
    h[:, ATT] = slope @ c_t @ skew(v_n)
    h[0, ACCEL_BIAS.start] = 1.0
    h[1, ACCEL_BIAS.start + 1] = 1.0
    body_speed = math.hypot(float(v_b[0]), float(v_b[1]))  # the air's, horizontal, in the body frame
    return Observation(
        residual=residual,
        jacobian=h,
        noise_variance=np.full(2, noise_var),
        extra={"body_speed_m_s": body_speed},
    )


class DragControl:
    """Whether the drag aid runs: enabled, a multirotor (configured, or from its HEARTBEAT), armed
    (where the autopilot says), without GNSS."""

    def __init__(self, params: EstimatorParams, vehicle: Vehicle | None = None) -> None:
        self.vehicle = vehicle if vehicle is not None else Vehicle(params.vehicle_model)
        self.linear_per_s = params.drag_linear_per_s
        self.thrust_exponent = params.drag_thrust_exponent
        self.quadratic_per_m = params.drag_quadratic_per_m
        self.noise_var = params.drag_noise_m_s2**2
        self.wind_var = params.drag_wind_sigma_m_s**2
        self.start_height_m: float | None = None  # where the aid started, until lift-off
        self.airborne = False
        self.off_reason = ""  # why the aid was off at the last step ("": it ran)
        self.gate = GateRecovery(params.drag_gate_sigma, recovery_s=10.0)
        self.offset_m_s2 = (0.0, 0.0)
        self.offset_tau_s = 30.0
        self.offset_learn_max_speed_m_s = 2.0
        self.last_s: float | None = None

    def learn_offset(self, t_s: float, residual: tuple[float, float], body_speed_m_s: float) -> None:
        dt = t_s - self.last_s if self.last_s is not None else 0.0
        self.last_s = t_s
        if body_speed_m_s >= self.offset_learn_max_speed_m_s:
            return
        a = min(1.0, max(0.0, dt) / self.offset_tau_s)
        self.offset_m_s2 = (self.offset_m_s2[0] + a * residual[0], self.offset_m_s2[1] + a * residual[1])

    def watch_liftoff(self, ctx: AidContext, from_gnss: bool = False) -> None:
        """At lift-off, or at once when taking over from GNSS (``from_gnss``), add the wind's
        variance to the horizontal velocity (its cross terms stay: the air velocity is the ground
        velocity less an independent wind)."""
        if self.airborne:
            return
        height_m = ctx.nominal.height_m
        if self.start_height_m is None and not from_gnss:
            self.start_height_m = height_m
            return
        if from_gnss or height_m - (self.start_height_m or 0.0) > LIFTOFF_HEIGHT_M:
            self.airborne = True
            p = ctx.covariance
            p[VEL.start, VEL.start] += self.wind_var
            p[VEL.start + 1, VEL.start + 1] += self.wind_var
            ctx.covariance_changed()
            ctx.counters["drag_wind_added"] += 1

    def precheck(self, gnss_in_use: bool, velocity_ned_m_s: Vec3) -> str:
        if self.vehicle.model != "multirotor":
            return "not a multirotor"
        if gnss_in_use:
            return "GNSS in use"
        if self.vehicle.disarmed:  # no thrust: f_b,xy is the ground's tilt, not drag
            return "disarmed"
        if not all(map(math.isfinite, velocity_ned_m_s)):
            return "non-finite velocity"
        return ""

    def step(self, ctx: AidContext) -> None:
        """Fuse the interval's mean horizontal specific force as drag, when the aid runs; sets
        ``ctx.drag_on``. The hard iron gets no gain; a fused residual teaches the offset (there is no
        outlier in the mean then)."""
        x = ctx.nominal
        status = ctx.status("drag")
        enabled = ctx.params.enable_drag_aid
        why = self.precheck(ctx.gnss_in_use(), x.velocity_ned_m_s) if enabled else "disabled"
        ctx.drag_on = not why
        if not ctx.drag_on:  # not a stale "fused" in the health record while another aid carries the velocity
            status.active = status.fused = False
            self.start_height_m, self.airborne, self.off_reason = None, False, why
            return
        status.active = True
        self.watch_liftoff(ctx, from_gnss=self.off_reason == "GNSS in use")
        self.off_reason = ""
        ratio = thrust_ratio(ctx.inputs.mean_accel_m_s2, x.accel_bias_m_s2, ctx.earth.gravity_m_s2)
        obs = observe(
            x.quat_wxyz,
            x.velocity_ned_m_s,
            x.accel_bias_m_s2,
            ctx.inputs.mean_accel_m_s2,
            self.linear_per_s * ratio**self.thrust_exponent,
            self.quadratic_per_m,
            self.noise_var,
            self.offset_m_s2,
        )
        if ctx.gate_and_fuse(status, obs, self.gate, MASK_NO_YAW):
            residual = (float(obs.residual[0]), float(obs.residual[1]))
            self.learn_offset(ctx.inputs.time_s, residual, obs.extra["body_speed_m_s"])
