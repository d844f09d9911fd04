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
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.core.rotation import FloatArray
from mav_ahrs.core.state import VEL, WIND_SHEAR, NominalState

# A wilder estimate is a filter fault, not weather: 3 m/s of wind change per metre.
WIND_SHEAR_LIMIT_PER_S = 3.0


def add_dynamics(f: FloatArray, x: NominalState, params: EstimatorParams) -> None:
    """The shear's terms in the continuous F, for an air-relative velocity."""
    vd = x.velocity_ned_m_s[2]
    sn, se = x.wind_shear_per_s
    v, w = VEL.start, WIND_SHEAR.start
    f[v, w] = vd
    f[v + 1, w + 1] = vd
    f[v, v + 2] += sn
    f[v + 1, v + 2] += se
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
