"""Wind shear: the wind's change with height, as two error states (north, east).

Without GNSS the horizontal velocity state is the air-relative velocity (the drag or airspeed aid
carries it). The wind itself changes with height: near the ground it grows roughly as the
logarithm of the height, and ArduPilot's SITL makes it grow as sqrt(h / 60 m) below 60 m
(SIM_WIND_T = 0, SIM_WIND_T_ALT). A vehicle that climbs or descends at a steady ground velocity
then sees its air velocity change without any inertial acceleration:

    d v_air / dt = a_ground - (dw/dh) dh/dt = a_ground + S v_D,    S = dw/dh (north, east; 1/s).

Without the S term, the filter's only explanation for it is a tilt error of |S v_D| / g. On
ArduPilot SITL's vibe log (7 m/s of wind at 60 m, GNSS off) that was 0.6-0.9 deg of pitch through the
LAND descent. With the true profile added to the propagation (an oracle), the log's tilt RMSE went
0.77 -> 0.64 deg.

S is a first-order Gauss-Markov process in *height*, not in time: dS/dt = -S |v_D| / L + w. It
decorrelates over L = ``wind_shear_height_scale_m`` of climb or descent, does not change in level
flight, and has the steady sigma ``wind_shear_sigma_per_s``. Its error enters the velocity rows as
F[v_NE, S] = v_D and F[v_NE, v_D] = S. A tilt error gives an apparent acceleration in hover too,
while S gives one only in a climb or descent, so the air velocity that the drag aid reads separates
them.

While the velocity is the ground's (GNSS in use, or no velocity aid), S plays no part: the
covariance propagation holds it at zero with its prior variance and no correlations
(``covariance.reset_states``), ready for the next time the velocity becomes air-relative.

The shear is not the same at every height: near the ground it grows as the height falls (a
power-law wind w ~ h^alpha has dw/dh = alpha w / h). So S is the shear at REFERENCE_HEIGHT_M above
the take-off point, and at the height h above it the velocity sees S k(h), with

    k(h) = (REFERENCE_HEIGHT_M / max(h, MIN_HEIGHT_M)) ** beta,  beta = ``wind_shear_profile_exponent``.

A constant S could not follow it: on ArduPilot SITL's vibe log (a sqrt profile: beta 0.5) the learned
S held 0.06-0.07 /s through the final 10 m of the LAND descent, where the true gradient grew from
0.14 to 0.45 /s, and pitch stayed 0.6 deg off. The height above the take-off point is the height
less that of the last filter step while disarmed (flat ground assumed); before any arming state, the
height at the first step.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray
from mav_ahrs.core.state import POS_D, VEL, WIND_SHEAR, NominalState

if TYPE_CHECKING:
    from mav_ahrs.core.estimator_state import EstimatorState

# A wilder estimate is a filter fault, not weather: 3 m/s of wind change per metre.
WIND_SHEAR_LIMIT_PER_S = 3.0
REFERENCE_HEIGHT_M = 10.0  # the state is the shear at this height above the take-off point
MIN_HEIGHT_M = 1.0  # below it k(h) stops growing (the profile's singularity at the ground)


def profile_factor(height_above_ground_m: float, exponent: float) -> float:
    """k(h): the shear at ``height_above_ground_m`` over that at REFERENCE_HEIGHT_M."""
    if exponent == 0.0:
        return 1.0
    return math.pow(REFERENCE_HEIGHT_M / max(height_above_ground_m, MIN_HEIGHT_M), exponent)


def track_ground(s: EstimatorState) -> None:
    """The take-off point's height: followed while the vehicle says it is disarmed, held in flight."""
    if s.ground_height_m is None or (s.vehicle is not None and s.vehicle.armed is False):
        s.ground_height_m = s.nominal.height_m


def height_above_ground_m(s: EstimatorState) -> float:
    ground = s.ground_height_m
    return 0.0 if ground is None else s.nominal.height_m - ground


def update_factor(s: EstimatorState, params: EstimatorParams) -> None:
    """k(h) at the current height, for the propagation until the next filter step."""
    s.nominal.wind_shear_factor = profile_factor(height_above_ground_m(s), params.wind_shear_profile_exponent)


def add_dynamics(f: FloatArray, s: EstimatorState, params: EstimatorParams) -> None:
    """The shear's terms in the continuous F, for an air-relative velocity."""
    x = s.nominal
    vd = x.velocity_ned_m_s[2]
    sn, se = x.wind_shear_per_s
    k = x.wind_shear_factor
    v, w = VEL.start, WIND_SHEAR.start
    f[v, w] = vd * k
    f[v + 1, w + 1] = vd * k
    f[v, v + 2] += sn * k
    f[v + 1, v + 2] += se * k
    h = height_above_ground_m(s)
    beta = params.wind_shear_profile_exponent
    if beta > 0.0 and h > MIN_HEIGHT_M:
        # k grows as the height falls: d k / d(pos_d) = beta k / h (pos_d is down).
        dk = beta * k / h
        f[v, POS_D] += sn * vd * dk
        f[v + 1, POS_D] += se * vd * dk
    inv_length = 1.0 / params.wind_shear_height_scale_m
    decay = abs(vd) * inv_length
    f[w, w] = -decay
    f[w + 1, w + 1] = -decay
    # d(-S |v_D| / L) / d v_D: how fast S decorrelates depends on the climb rate.
    sign_vd = 1.0 if vd > 0.0 else -1.0 if vd < 0.0 else 0.0
    f[w, v + 2] = -sn * sign_vd * inv_length
    f[w + 1, v + 2] = -se * sign_vd * inv_length


def decay(x: NominalState, params: EstimatorParams, dt_s: float) -> None:
    """The nominal shear's own Gauss-Markov decay over ``dt_s`` of climb or descent."""
    a = math.exp(-abs(x.velocity_ned_m_s[2]) * dt_s / params.wind_shear_height_scale_m)
    sn, se = x.wind_shear_per_s
    x.wind_shear_per_s = (sn * a, se * a)


def process_noise(params: EstimatorParams, velocity_down_m_s: float, dt_s: float) -> float:
    """The shear's driving-noise variance over ``dt_s``: 2 sigma^2 |dh| / L, so that sigma stays put."""
    sigma = params.wind_shear_sigma_per_s
    return 2.0 * sigma * sigma * abs(velocity_down_m_s) * dt_s / params.wind_shear_height_scale_m


def inject(x: NominalState, dx: FloatArray) -> None:
    lim = WIND_SHEAR_LIMIT_PER_S
    sn = x.wind_shear_per_s[0] + float(dx[WIND_SHEAR.start])
    se = x.wind_shear_per_s[1] + float(dx[WIND_SHEAR.start + 1])
    x.wind_shear_per_s = (min(max(sn, -lim), lim), min(max(se, -lim), lim))


def turn(x: NominalState, rotation_ne: np.ndarray) -> None:
    """Turn the nominal shear with the heading (the covariance block turns with the others)."""
    s = rotation_ne @ np.asarray(x.wind_shear_per_s)
    x.wind_shear_per_s = (float(s[0]), float(s[1]))
