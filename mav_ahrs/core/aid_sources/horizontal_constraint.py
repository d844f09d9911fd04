"""Horizontal-channel constraint (no GNSS is assumed).

Without position or velocity aiding the horizontal INS channel is unobservable: its covariance
would grow without limit and, through the velocity/tilt coupling, feed garbage into the
attitude. A weak pseudo-measurement of zero horizontal velocity (sigma
``horizontal_velocity_sigma_m_s``) and of the power-on position (sigma
``horizontal_position_sigma_m``) keeps P bounded. Its gain rows for attitude and the sensor
biases are zeroed: a vehicle that really moves would otherwise tilt the solution toward the lie.
Roll and pitch stay observable through the gravity aid; the Joseph update keeps P consistent
with the suboptimal gain.

Control: runs at ``horizontal_constraint_rate_hz`` while no GNSS is in use, ungated (it bounds P;
a real motion is what the weak sigma allows for). With the drag aid the velocity is the air
velocity, observed: its velocity sigma is then 100 times wider, so that only P is bounded.
"""

from __future__ import annotations

import math

import numpy as np

from mav_ahrs.core.aid_sources.context import AidContext, gain_mask
from mav_ahrs.core.kalman import Observation, accept
from mav_ahrs.core.state import ERROR_STATE_SIZE, POS, VEL

# States the constraint may correct: velocity and position only.
CORRECTABLE = slice(POS.start, VEL.stop)
MASK_HORIZONTAL = gain_mask([CORRECTABLE])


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


class HorizontalConstraintControl:
    """When the constraint runs, and how loosely it holds the velocity."""

    def __init__(self) -> None:
        self.last_s = -math.inf

    def due(self, ctx: AidContext) -> bool:
        p = ctx.params
        t = ctx.inputs.time_s
        return (
            p.enable_horizontal_constraint
            and not ctx.gnss_in_use()
            and t - self.last_s >= 1.0 / p.horizontal_constraint_rate_hz - 1e-6
        )

    def step(self, ctx: AidContext) -> None:
        if not self.due(ctx):
            return
        p = ctx.params
        t = ctx.inputs.time_s
        self.last_s = t
        x = ctx.nominal
        status = ctx.status("horizontal_constraint")
        status.active = True
        earth = ctx.earth
        origin_lat, origin_lon = ctx.origin_rad
        offset_n = (x.latitude_rad - origin_lat) * (earth.meridian_radius_m + x.height_m)
        offset_e = (
            (x.longitude_rad - origin_lon) * (earth.transverse_radius_m + x.height_m) * earth.cos_latitude
        )
        sigma_v = p.horizontal_velocity_sigma_m_s
        obs = observe(
            x.velocity_ned_m_s[0],
            x.velocity_ned_m_s[1],
            offset_n,
            offset_e,
            (100.0 * sigma_v) ** 2 if ctx.velocity_aided() else sigma_v**2,
            # A plane flies kilometres from home: holding it there would drag its air velocity back.
            (100.0 if ctx.airspeed_on else 1.0) ** 2 * p.horizontal_position_sigma_m**2,
        )
        sm, _ = ctx.gate(status, obs, 1.0)
        ctx.fuse(obs, sm, MASK_HORIZONTAL)
        accept(status, t)
