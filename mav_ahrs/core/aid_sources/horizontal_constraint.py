"""Horizontal-channel constraint (no GNSS is assumed).

Without position or velocity aiding the horizontal INS channel is unobservable: its covariance
would grow without limit and, through the velocity/tilt coupling, feed garbage into the
attitude. A weak pseudo-measurement of zero horizontal velocity (sigma
``horizontal_velocity_sigma_m_s``) and of the power-on position (sigma
``horizontal_position_sigma_m``) keeps P bounded. Its gain rows for attitude and the sensor
biases are zeroed: a vehicle that really moves would otherwise tilt the solution toward the lie.
Roll and pitch stay observable through the gravity aid; the Joseph update keeps P consistent
with the suboptimal gain.
"""

from __future__ import annotations

import numpy as np

from mav_ahrs.core.kalman import Observation
from mav_ahrs.core.state import ERROR_STATE_SIZE, POS, VEL

# States the constraint may correct: velocity and position only.
CORRECTABLE = slice(POS.start, VEL.stop)


def observe(
    velocity_north_m_s: float,
    velocity_east_m_s: float,
    offset_north_m: float,
    offset_east_m: float,
    velocity_var: float,
    position_var: float,
) -> Observation:
    h = np.zeros((4, ERROR_STATE_SIZE))
    h[0, VEL.start] = 1.0
    h[1, VEL.start + 1] = 1.0
    h[2, POS.start] = 1.0
    h[3, POS.start + 1] = 1.0
    residual = np.array([-velocity_north_m_s, -velocity_east_m_s, -offset_north_m, -offset_east_m])
    return Observation(
        residual=residual,
        jacobian=h,
        noise_variance=np.array([velocity_var, velocity_var, position_var, position_var]),
    )
