"""Segment interpreter: turns a scenario's motion segments into a smooth high-rate truth trajectory,
and derives the exact kinematic IMU quantities from it.

Pipeline (all on a uniform grid, default 1 kHz):
1. Each segment shapes NED velocity and a heading command with s7 profiles (continuous jerk).
2. Position (lat, lon, h) is integrated from velocity on the WGS-84 ellipsoid (trapezoid).
3. Attitude follows from physics: a multirotor points its thrust (body -Z) along the required
   specific force at the commanded yaw; a fixed-wing flies nose along the flight path and rolls so
   the specific force has no lateral component (coordinated flight). A small ground tilt (on the
   ground) or trim pitch (airborne) is applied on top.
4. Gyro and accelerometer truth per grid step are the exact step means from strapdown physics on
   the rotating earth (see :func:`kinematic_imu`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import earth
from . import rotation as rot
from .scenario import Scenario, ScenarioError, Segment
from .smooth import s7, s7_d1, window

Array = NDArray[np.float64]

GROUND_BLEND_M = 0.3  # height over which the ground tilt blends into flight attitude
_DRAG_THRUST_PASSES = 8  # thrust-dependent drag: fixed-point passes for the thrust axis


@dataclass(frozen=True)
class Trajectory:
    """Truth on the uniform grid ``t`` (seconds from power-on)."""

    t: Array
    dt: float
    vel_ned: Array
    lat_rad: Array
    lon_rad: Array
    alt_m: Array
    quat: Array
    ground_weight: Array  # 1 on the ground, 0 airborne (smooth)
    windows: list[tuple[str, float, float]]
    initial_heading_rad: float
    ground_tilt_rad: tuple[float, float]
    wind_ned: Array | None = None  # (n, 3) air mass velocity; None: still air
    thrust_m_s2: Array | None = None  # (n,) multirotor specific thrust along body -Z (None otherwise)


def _heading_axes(psi: float) -> tuple[Array, Array]:
    return np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])


def _rotate_h(v: Array, ang: Array) -> Array:
    """Rotate the horizontal part of velocity rows ``v`` by angles ``ang`` (about down)."""
    c, s = np.cos(ang), np.sin(ang)
    out = v.copy()
    out[:, 0] = c * v[:, 0] - s * v[:, 1]
    out[:, 1] = s * v[:, 0] + c * v[:, 1]
    return out


def _integrate_from_zero(tl: Array, rate: Array) -> Array:
    """Trapezoid integral of ``rate`` (zero at tl = 0, which s7 envelopes guarantee) at each ``tl``."""
    tt = np.concatenate([[0.0], tl])
    rr = np.concatenate([[0.0], rate])
    return np.cumsum(np.concatenate([[0.0], 0.5 * (rr[1:] + rr[:-1]) * np.diff(tt)]))[1:]


def _segment_profile(
    seg: Segment, tl: Array, v0: Array, psi0: float, g: float, rng: np.random.Generator
) -> tuple[Array, Array]:
    """Velocity (n, 3) and heading (n,) at local times ``tl`` (last entry is the segment end)."""
    p, T, n = seg.params, seg.duration_s, len(tl)
    vel = np.tile(v0, (n, 1))
    psi = np.full(n, psi0)
    tau = tl / T
    fwd, right = _heading_axes(psi0)
    k = seg.kind
    if k == "hold":
        pass
    elif k == "accelerate":
        v1 = v0.copy()
        if ("forward" in p or "right" in p) and ("vn" in p or "ve" in p):
            raise ScenarioError("accelerate: use either vn/ve or forward/right")
        if "forward" in p or "right" in p:
            f_now, r_now = float(v0[:2] @ fwd), float(v0[:2] @ right)
            v1[:2] = p.get("forward", f_now) * fwd + p.get("right", r_now) * right
        v1[0] = p.get("vn", v1[0])
        v1[1] = p.get("ve", v1[1])
        v1[2] = p.get("vd", v1[2])
        vel = v0 + np.outer(s7(tau), v1 - v0)
    elif k == "yaw":
        if "heading_deg" in p:
            d = math.radians(p["heading_deg"]) - psi0
            delta = math.atan2(math.sin(d), math.cos(d))
        else:
            delta = math.radians(p.get("delta_deg", 0.0))
        psi = psi0 + delta * s7(tau)
    elif k == "turn":
        ang = math.radians(p["delta_deg"]) * s7(tau)
        psi = psi0 + ang
        vel = _rotate_h(vel, ang)
    elif k == "spin":
        rate = math.radians(p["rate_dps"]) * window(tl, T, p.get("ramp_s", 1.0))[0]
        psi = psi0 + _integrate_from_zero(tl, rate)
    elif k == "bank_turn":
        speed = float(np.hypot(v0[0], v0[1]))
        if speed < 1.0:
            raise ScenarioError("bank_turn needs horizontal speed >= 1 m/s")
        bank = math.radians(p["bank_deg"]) * window(tl, T, p.get("roll_s", 2.0))[0]
        rate = g * np.tan(bank) / speed  # coordinated turn: psi_dot = g tan(phi) / V
        ang = _integrate_from_zero(tl, rate)
        psi = psi0 + ang
        vel = _rotate_h(vel, ang)
    elif k in ("move", "climb"):
        if k == "climb":
            dp = np.array([0.0, 0.0, -p["height_m"]])
        else:
            dp = np.array([p.get("north_m", 0.0), p.get("east_m", 0.0), p.get("down_m", 0.0)])
            dp[:2] += p.get("forward_m", 0.0) * fwd + p.get("right_m", 0.0) * right
        vel = v0 + np.outer(s7_d1(tau) / T, dp)
    elif k == "random":
        vel, psi = _random_motion(p, T, tl, v0, psi0, g, rng)
    elif k == "tumble":
        rate = math.radians(p.get("yaw_rate_dps", 0.0)) * window(tl, T, p.get("ramp_s", 1.0))[0]
        psi = psi0 + _integrate_from_zero(tl, rate)
    elif k == "orient":
        pass
    elif k == "shake":
        vel, psi = _shake_motion(p, T, tl, v0, psi0, rng)
    else:  # pragma: no cover - parse_scenario rejects unknown kinds
        raise ScenarioError(f"unknown segment {k}")
    return vel, psi


def _shake_motion(
    p: dict[str, Any], T: float, tl: Array, v0: Array, psi0: float, rng: np.random.Generator
) -> tuple[Array, Array]:
    """Hand-held shaking: per NED axis three sinusoids in position with frequencies drawn in
    ``freq_hz`` = (lo, hi) and an acceleration amplitude (norm over the three) of ``accel_m_s2``,
    plus a small yaw wobble; windowed, so there is no net displacement or velocity change."""
    acc = np.asarray(p.get("accel_m_s2", (3.0, 3.0, 2.0)), dtype=float)
    lo, hi = p.get("freq_hz", (1.0, 3.0))
    if acc.shape != (3,) or not 0 < lo <= hi:
        raise ScenarioError("shake: accel_m_s2 = [n, e, d] and freq_hz = [lo, hi] with 0 < lo <= hi")
    n_sin = 3
    f = rng.uniform(lo, hi, size=(3, n_sin))
    wgt = rng.uniform(0.5, 1.0, size=(3, n_sin))
    ph = rng.uniform(0.0, 2 * math.pi, size=(3, n_sin))
    y_f = p.get("wobble_hz", 0.7) * rng.uniform(0.7, 1.3, size=2)
    y_ph = rng.uniform(0.0, 2 * math.pi, size=2)
    om = 2 * math.pi * f
    amp = acc[:, None] * wgt / np.linalg.norm(wgt, axis=1, keepdims=True) / om**2
    arg = om[None] * tl[:, None, None] + ph[None]
    pos = np.sum(amp * np.sin(arg), axis=2)
    dpos = np.sum(amp * om * np.cos(arg), axis=2)
    w, dw = window(tl, T, p.get("ramp_s", 2.0))
    vel = v0 + dw[:, None] * pos + w[:, None] * dpos
    y_amp = math.radians(p.get("wobble_deg", 2.0)) / math.sqrt(2.0)
    yaw = np.sum(y_amp * np.sin(2 * math.pi * y_f * tl[:, None] + y_ph), axis=1)
    return vel, psi0 + w * yaw


def _shake_wobble(p: dict[str, Any], T: float, tl: Array, rng: np.random.Generator) -> Array:
    """Roll/pitch wobble of a shaken hand-held device (rad, (n, 2)): two sinusoids per axis."""
    f = p.get("wobble_hz", 0.7) * rng.uniform(0.7, 1.3, size=(2, 2))
    ph = rng.uniform(0.0, 2 * math.pi, size=(2, 2))
    amp = math.radians(p.get("wobble_deg", 2.0)) / 2.0
    w = window(tl, T, p.get("ramp_s", 2.0))[0]
    wob = np.sum(amp * np.sin(2 * math.pi * f[None] * tl[:, None, None] + ph[None]), axis=2)
    out: Array = w[:, None] * wob
    return out


def _attitude_offset_profile(
    seg: Segment, tl: Array, off0: Array, rng: np.random.Generator | None = None
) -> Array:
    """Hand-held attitude offset (roll, pitch) in rad, (n, 2), applied on top of the physics attitude.

    ``orient`` moves it to ``roll_deg`` / ``pitch_deg`` (absolute, reached the short way round;
    missing keys keep the current value) with an s7 profile; ``tumble`` turns it at constant
    ``roll_rate_dps`` / ``pitch_rate_dps`` with s7 ramps of ``ramp_s``. Every other segment keeps it.
    """
    p, T, n = seg.params, seg.duration_s, len(tl)
    off = np.tile(off0, (n, 1))
    if seg.kind == "orient":
        delta = np.zeros(2)
        for i, key in enumerate(("roll_deg", "pitch_deg")):
            if key in p:
                d = math.radians(p[key]) - off0[i]
                delta[i] = math.atan2(math.sin(d), math.cos(d))
        off = off0 + np.outer(s7(tl / T), delta)
    elif seg.kind == "tumble":
        w = window(tl, T, p.get("ramp_s", 1.0))[0]
        off[:, 0] += _integrate_from_zero(tl, math.radians(p.get("roll_rate_dps", 0.0)) * w)
        off[:, 1] += _integrate_from_zero(tl, math.radians(p.get("pitch_rate_dps", 0.0)) * w)
    elif seg.kind == "shake" and rng is not None:
        off = off + _shake_wobble(p, T, tl, rng)
    return off


def _random_motion(
    p: dict[str, float], T: float, tl: Array, v0: Array, psi0: float, g: float, rng: np.random.Generator
) -> tuple[Array, Array]:
    """Windowed sums of sinusoids in position and heading: zero net effect at both ends."""
    period = p.get("period_s", 5.0)
    tilt = math.radians(p.get("tilt_deg", 3.0))
    n_sin = 4
    # Draw everything up front (fixed count) so the draw does not depend on the grid.
    per = period * rng.uniform(0.5, 1.5, size=(3, n_sin))
    wgt = rng.uniform(0.5, 1.0, size=(3, n_sin))
    ph = rng.uniform(0.0, 2 * math.pi, size=(3, n_sin))
    d_per = p.get("drift_period_s", 40.0) * rng.uniform(0.8, 1.2, size=2)
    d_ph = rng.uniform(0.0, 2 * math.pi, size=2)
    y_per = period * 3.0 * rng.uniform(0.7, 1.3, size=2)
    y_ph = rng.uniform(0.0, 2 * math.pi, size=2)
    om = 2 * math.pi / per
    # Horizontal accel amplitude sqrt(sum a_i^2) = g tan(tilt) per axis; vertical gets vertical_m.
    acc_amp = g * math.tan(tilt) * wgt / np.linalg.norm(wgt, axis=1, keepdims=True)
    amp = acc_amp / om**2
    amp[2] = p.get("vertical_m", 0.2) * wgt[2] / np.linalg.norm(wgt[2])
    arg = om[None] * tl[:, None, None] + ph[None]  # (n, 3, n_sin)
    pos = np.sum(amp * np.sin(arg), axis=2)
    dpos = np.sum(amp * om * np.cos(arg), axis=2)
    d_om = 2 * math.pi / d_per
    d_amp = p.get("drift_m", 0.0)
    pos[:, :2] += d_amp * np.sin(d_om * tl[:, None] + d_ph)
    dpos[:, :2] += d_amp * d_om * np.cos(d_om * tl[:, None] + d_ph)
    y_om = 2 * math.pi / y_per
    y_amp = math.radians(p.get("yaw_deg", 5.0)) / math.sqrt(2.0)
    yaw = np.sum(y_amp * np.sin(y_om * tl[:, None] + y_ph), axis=1)
    w, dw = window(tl, T, p.get("ramp_s", min(5.0, T / 4)))
    vel = v0 + dw[:, None] * pos + w[:, None] * dpos
    return vel, psi0 + w * yaw


def _default_label(seg: Segment, v0: Array, hagl: float) -> str:
    if seg.label:
        return seg.label
    k = seg.kind
    if k == "hold":
        if float(np.linalg.norm(v0)) < 1e-6:
            return "stationary" if hagl < 0.05 else "hover"
        return "cruise"
    if k in ("yaw", "turn", "spin", "bank_turn"):
        return "turn"
    if k == "climb":
        return "climb" if seg.params["height_m"] > 0 else "descend"
    return {"random": "random_motion", "shake": "shaking"}.get(k, k)


def _cumtrapz(y: Array, dt: float) -> Array:
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * dt)])


def build_trajectory(
    sc: Scenario,
    n_steps: int,
    grid_rate_hz: float,
    rng: np.random.Generator,
    wind_fn: Callable[[Array, Array], Array] | None = None,
) -> Trajectory:
    """Evaluate the scenario on ``t = k / grid_rate_hz`` for ``k = 0 .. n_steps``.

    ``wind_fn(t, height above ground) -> (n, 3)`` NED air-mass velocity; with ``sc.drag_k_per_s`` > 0
    a multirotor's attitude follows from thrust along body -Z plus rotor drag -k v_air in body x/y."""
    dt = 1.0 / grid_rate_hz
    n = n_steps + 1
    t = np.arange(n) / grid_rate_hz
    duration_s = float(t[-1])
    site = sc.site
    lat0 = math.radians(site.latitude_deg)
    g_site = float(earth.normal_gravity(lat0, site.altitude_m))

    # Per-seed initial conditions, drawn first so they do not depend on segments or grid.
    psi0 = (
        math.radians(sc.initial_heading_deg)
        if sc.initial_heading_deg is not None
        else float(rng.uniform(0.0, 2 * math.pi))
    )
    tilt = math.radians(sc.ground_tilt_deg) * rng.uniform(-1.0, 1.0, size=2)

    segments = list(sc.segments)
    total = sc.segments_duration_s
    if total < duration_s:
        segments.append(Segment("hold", duration_s - total + 1.0, {}, None))

    vel = np.zeros((n, 3))
    psi = np.zeros(n)
    att_off = np.zeros((n, 2))
    v_state, psi_state = np.zeros(3), psi0
    off_state = np.zeros(2)
    t0 = 0.0
    seg_starts: list[tuple[Segment, float, Array]] = []
    for seg in segments:
        if t0 > t[-1]:
            break
        t1 = t0 + seg.duration_s
        i0 = int(np.searchsorted(t, t0 - 1e-12, side="left"))
        i1 = int(np.searchsorted(t, t1 - 1e-12, side="left"))
        tl = np.append(t[i0:i1] - t0, seg.duration_s)
        v_seg, psi_seg = _segment_profile(seg, tl, v_state, psi_state, g_site, rng)
        vel[i0:i1], psi[i0:i1] = v_seg[:-1], psi_seg[:-1]
        off_seg = _attitude_offset_profile(seg, tl, off_state, rng)
        att_off[i0:i1] = off_seg[:-1]
        seg_starts.append((seg, t0, v_state))
        v_state, psi_state = v_seg[-1].copy(), float(psi_seg[-1])
        off_state = off_seg[-1].copy()
        t0 = t1
    if t0 <= t[-1]:  # grid end exactly on the last boundary
        vel[-1], psi[-1] = v_state, psi_state
        att_off[-1] = off_state

    # Position on the ellipsoid: two passes so the radii use the integrated latitude.
    h = site.altitude_m - _cumtrapz(vel[:, 2], dt)
    lat = np.full(n, lat0)
    for _ in range(2):
        rm, rn = earth.radii(lat)
        lat = lat0 + _cumtrapz(vel[:, 0] / (rm + h), dt)
    rm, rn = earth.radii(lat)
    lon = math.radians(site.longitude_deg) + _cumtrapz(vel[:, 1] / ((rn + h) * np.cos(lat)), dt)
    hagl = h - site.altitude_m
    if hagl.min() < -0.1:
        raise ScenarioError(f"{sc.name}: trajectory goes {-hagl.min():.2f} m below the ground")

    # Required specific force in NED: f = dv/dt + (2 w_ie + w_en) x v - g.
    acc = np.gradient(vel, dt, axis=0, edge_order=2) if n > 2 else np.zeros_like(vel)
    w_cor = 2.0 * earth.earth_rate_ned(lat) + earth.transport_rate_ned(lat, h, vel)
    f_n = acc + np.cross(w_cor, vel)
    f_n[:, 2] -= earth.normal_gravity(lat, h)

    gw = 1.0 - s7(hagl / GROUND_BLEND_M)
    wind = wind_fn(t, hagl) if wind_fn is not None else None
    thrust = None
    if sc.vehicle == "multirotor":
        # f = -T z_b + D with D = -k (v_air - (v_air.z_b) z_b) (drag in body x/y only), so
        # f + k v_air is parallel to z_b: the thrust axis in closed form, no iteration.
        f_t = f_n
        k_hover = sc.drag_k_per_s * (1.0 - gw)  # no rotor drag while standing on the ground
        k_eff = k_hover
        v_air = vel - wind if wind is not None else vel
        # With drag growing as (T / T_hover) ** e the thrust and its axis depend on each other: a few
        # fixed-point passes (each a closed form at the last pass's k); 8 agree with 30 to 2e-8 in q.
        for _ in range(_DRAG_THRUST_PASSES if sc.drag_thrust_exponent else 1):
            if sc.drag_k_per_s > 0.0:
                f_t = f_n + k_eff[:, None] * v_air
            z_b = -f_t / np.linalg.norm(f_t, axis=1, keepdims=True)
            thrust = np.linalg.norm(f_t, axis=1)
            if sc.drag_k_per_s > 0.0:
                thrust = thrust + k_eff * np.sum(v_air * z_b, axis=1)
            if sc.drag_thrust_exponent:
                k_eff = k_hover * (np.maximum(thrust, 0.0) / g_site) ** sc.drag_thrust_exponent
        c, s = np.cos(psi), np.sin(psi)
        d1 = c * z_b[:, 0] + s * z_b[:, 1]  # body-down axis in the heading frame
        d2 = -s * z_b[:, 0] + c * z_b[:, 1]
        roll = -np.arcsin(np.clip(d2, -1.0, 1.0))
        pitch = np.arctan2(d1, z_b[:, 2])
        q_base = rot.euler_to_quat(roll, pitch, psi)
    elif sc.vehicle == "handheld":
        q_base = rot.euler_to_quat(np.zeros(n), np.zeros(n), psi)  # a hand holds it, no physics tilt
    else:
        gamma = np.arctan2(-vel[:, 2], np.sqrt(vel[:, 0] ** 2 + vel[:, 1] ** 2 + 1.0))
        x_b = np.stack([np.cos(psi) * np.cos(gamma), np.sin(psi) * np.cos(gamma), -np.sin(gamma)], axis=1)
        y_b = np.cross(x_b, f_n)
        y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
        z_b = np.cross(x_b, y_b)
        q_base = rot.dcm_to_quat(np.stack([x_b, y_b, z_b], axis=2))

    trim = math.radians(sc.trim_pitch_deg)
    gt = np.ones(n) if sc.vehicle == "handheld" else gw  # a hand never holds it level
    q_off = rot.euler_to_quat(tilt[0] * gt, tilt[1] * gt + trim * (1.0 - gw), np.zeros(n))
    q_att = rot.quat_mul(q_base, q_off)
    if np.any(att_off != 0.0):  # hand-held calibration motion (orient / tumble segments)
        q_att = rot.quat_mul(q_att, rot.euler_to_quat(att_off[:, 0], att_off[:, 1], np.zeros(n)))
    quat = rot.make_continuous(rot.quat_normalize(q_att))
    if quat[0, 0] < 0:
        quat = -quat

    windows: list[tuple[str, float, float]] = []
    t_end = float(t[-1])
    for seg, ts, v_start in seg_starts:
        i = min(int(round(ts / dt)), n - 1)
        lab = _default_label(seg, v_start, float(hagl[i]))
        te = min(ts + seg.duration_s, t_end)
        if windows and windows[-1][0] == lab and abs(windows[-1][2] - ts) < 1e-9:
            windows[-1] = (lab, windows[-1][1], te)
        else:
            windows.append((lab, ts, te))
    return Trajectory(
        t, dt, vel, lat, lon, h, quat, gw, windows, psi0, (float(tilt[0]), float(tilt[1])), wind, thrust
    )


def kinematic_imu(tr: Trajectory) -> tuple[Array, Array]:
    """Exact-as-possible means over each grid step ``(t_i, t_i+1]`` of the angular rate omega_ib^b and
    specific force f^b an ideal IMU senses.

    gyro = omega_nb^b + C_n^b (omega_ie^n + omega_en^n), with omega_nb^b from the step's attitude
    increment; f^b = C_n^b (dv^n/dt + (2 omega_ie^n + omega_en^n) x v^n - g^n), dv/dt from the step's
    velocity increment; other terms at the step midpoint (second-order accurate).
    """
    q0, q1 = tr.quat[:-1], tr.quat[1:]
    w_nb = rot.quat_to_rotvec(rot.quat_mul(rot.quat_conj(q0), q1)) / tr.dt
    qm = rot.quat_normalize(q0 + q1)
    lat = 0.5 * (tr.lat_rad[:-1] + tr.lat_rad[1:])
    h = 0.5 * (tr.alt_m[:-1] + tr.alt_m[1:])
    v = 0.5 * (tr.vel_ned[:-1] + tr.vel_ned[1:])
    w_ie = earth.earth_rate_ned(lat)
    w_en = earth.transport_rate_ned(lat, h, v)
    gyro = w_nb + rot.rotate_inverse(qm, w_ie + w_en)
    f_n = np.diff(tr.vel_ned, axis=0) / tr.dt + np.cross(2.0 * w_ie + w_en, v)
    f_n[:, 2] -= earth.normal_gravity(lat, h)
    return gyro, rot.rotate_inverse(qm, f_n)
