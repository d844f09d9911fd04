"""Strapdown mechanisation in the local-level NED frame (the paper's eq. 5, as Titterton & Weston ch. 3
and Groves ch. 5.4 write it):

    r_dot = D^-1 v                                  (lat, lon, h)
    v_dot = C_b^n f^b - (2 w_ie^n + w_en^n) x v + g^n
    C_dot = C_b^n [w_ib^b x] - [w_in^n x] C_b^n

IMU samples are mean rates over (t_{k-1}, t_k]. Attitude uses the two-sample coning correction
alpha_k + alpha_{k-1} x alpha_k / 12 (Savage; Titterton & Weston 11.2), velocity the rotation and
sculling corrections and the NED frame's own rotation over the interval (Savage, *Strapdown
Analytics*, 7.2), so a variable sample interval is handled sample by sample.
"""

from __future__ import annotations

from mav_ahrs.core.earth import LocalEarth
from mav_ahrs.core.rotation import Vec3, quat_from_rotvec, quat_multiply, quat_normalize, quat_rotate
from mav_ahrs.core.state import NominalState


def propagate_nominal(
    x: NominalState,
    earth: LocalEarth,
    rate_rad_s: Vec3,
    specific_force_m_s2: Vec3,
    dt_s: float,
    prev_dtheta: Vec3,
    prev_dvel: Vec3,
) -> tuple[Vec3, Vec3, Vec3]:
    """Advance ``x`` in place by one IMU interval using bias-corrected body rate and specific force.

    Returns (dtheta, dvel) of this interval, to be passed back as the ``prev_*`` of the next
    call, and the specific force resolved in NED (used by the error model).
    """
    ax, ay, az = rate_rad_s[0] * dt_s, rate_rad_s[1] * dt_s, rate_rad_s[2] * dt_s
    ux, uy, uz = specific_force_m_s2[0] * dt_s, specific_force_m_s2[1] * dt_s, specific_force_m_s2[2] * dt_s
    px, py, pz = prev_dtheta
    vx, vy, vz = prev_dvel

    # Coning: rotation vector of the interval.
    bx = ax + (py * az - pz * ay) / 12.0
    by = ay + (pz * ax - px * az) / 12.0
    bz = az + (px * ay - py * ax) / 12.0
    # Rotation (1/2 alpha x dv) and sculling ((alpha_prev x dv + dv_prev x alpha) / 12) corrections.
    sx = ux + 0.5 * (ay * uz - az * uy) + ((py * uz - pz * uy) + (vy * az - vz * ay)) / 12.0
    sy = uy + 0.5 * (az * ux - ax * uz) + ((pz * ux - px * uz) + (vz * ax - vx * az)) / 12.0
    sz = uz + 0.5 * (ax * uy - ay * ux) + ((px * uy - py * ux) + (vx * ay - vy * ax)) / 12.0

    q = x.quat_wxyz
    dvn, dve, dvd = quat_rotate(q, (sx, sy, sz))

    lat_rad = x.latitude_rad
    h = x.height_m
    vn, ve, vd = x.velocity_ned_m_s
    rm_h = earth.meridian_radius_m + h
    rn_h = earth.transverse_radius_m + h
    wie_n, _, wie_d = earth.earth_rate_ned
    wen_n = ve / rn_h
    wen_e = -vn / rm_h
    wen_d = -ve * earth.tan_latitude / rn_h
    # Coriolis + transport: (2 w_ie + w_en) x v.
    cx, cy, cz = 2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d
    cor_n = cy * vd - cz * ve
    cor_e = cz * vn - cx * vd
    cor_d = cx * ve - cy * vn
    # The NED frame rotates by zeta = w_in dt during the interval: Delta v^n = (I - [zeta x]/2) C Delta v^b.
    zn, ze, zd = (wie_n + wen_n) * dt_s, wen_e * dt_s, (wie_d + wen_d) * dt_s
    dvn, dve, dvd = (
        dvn - 0.5 * (ze * dvd - zd * dve),
        dve - 0.5 * (zd * dvn - zn * dvd),
        dvd - 0.5 * (zn * dve - ze * dvn),
    )
    # An air-relative velocity also changes with the wind's height profile (mav_ahrs.core.wind_shear).
    shear_n, shear_e = x.wind_shear_per_s
    shear_n *= x.wind_shear_factor
    shear_e *= x.wind_shear_factor
    new_vn = vn + dvn - cor_n * dt_s + shear_n * vd * dt_s
    new_ve = ve + dve - cor_e * dt_s + shear_e * vd * dt_s
    new_vd = vd + dvd + (earth.gravity_m_s2 - cor_d) * dt_s

    # Body rotation, then the NED frame's own rotation w_in = w_ie + w_en.
    q = quat_multiply(q, quat_from_rotvec(bx, by, bz))
    q = quat_multiply(quat_from_rotvec(-(wie_n + wen_n) * dt_s, -wen_e * dt_s, -(wie_d + wen_d) * dt_s), q)
    x.quat_wxyz = quat_normalize(q)

    # Trapezoidal position update.
    mean_vn = 0.5 * (vn + new_vn)
    mean_ve = 0.5 * (ve + new_ve)
    mean_vd = 0.5 * (vd + new_vd)
    x.latitude_rad = lat_rad + mean_vn * dt_s / rm_h
    x.longitude_rad = x.longitude_rad + mean_ve * dt_s / (rn_h * earth.cos_latitude)
    x.height_m = h - mean_vd * dt_s
    x.velocity_ned_m_s = (new_vn, new_ve, new_vd)
    inv_dt = 1.0 / dt_s
    return (ax, ay, az), (ux, uy, uz), (dvn * inv_dt, dve * inv_dt, dvd * inv_dt)
