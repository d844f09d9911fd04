"""Vectorised rotation maths for the simulator (written independently of the estimator).

Conventions: quaternions are (w, x, y, z), Hamilton product, and ``q`` rotates body (FRD)
vectors into NED: ``v_n = q * v_b * q^-1``. Euler angles are ZYX (yaw, then pitch, then roll).
Every function broadcasts over leading axes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def quat_mul(p: ArrayLike, q: ArrayLike) -> Array:
    """Hamilton product ``p * q``."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_conj(q: ArrayLike) -> Array:
    q = np.asarray(q, dtype=float)
    return np.asarray(q * np.array([1.0, -1.0, -1.0, -1.0]), dtype=np.float64)


def quat_normalize(q: ArrayLike) -> Array:
    q = np.asarray(q, dtype=float)
    return np.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True), dtype=np.float64)


def quat_to_dcm(q: ArrayLike) -> Array:
    """DCM ``C_b^n`` (body -> NED) of a unit quaternion."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    c = np.empty((*q.shape[:-1], 3, 3))
    c[..., 0, 0] = 1 - 2 * (y * y + z * z)
    c[..., 0, 1] = 2 * (x * y - w * z)
    c[..., 0, 2] = 2 * (x * z + w * y)
    c[..., 1, 0] = 2 * (x * y + w * z)
    c[..., 1, 1] = 1 - 2 * (x * x + z * z)
    c[..., 1, 2] = 2 * (y * z - w * x)
    c[..., 2, 0] = 2 * (x * z - w * y)
    c[..., 2, 1] = 2 * (y * z + w * x)
    c[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return c


def dcm_to_quat(c: ArrayLike) -> Array:
    """Unit quaternion (w >= 0 not guaranteed) of a DCM, using the best-conditioned pivot per element."""
    c = np.asarray(c, dtype=float)
    m00, m11, m22 = c[..., 0, 0], c[..., 1, 1], c[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate (4 * component^2) values; pick the largest to avoid cancellation.
    cand = np.stack([1 + tr, 1 + 2 * m00 - tr, 1 + 2 * m11 - tr, 1 + 2 * m22 - tr], axis=-1)
    idx = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, idx[..., None], -1)[..., 0], 1e-300))
    d21 = c[..., 2, 1] - c[..., 1, 2]
    d02 = c[..., 0, 2] - c[..., 2, 0]
    d10 = c[..., 1, 0] - c[..., 0, 1]
    s01 = c[..., 0, 1] + c[..., 1, 0]
    s02 = c[..., 0, 2] + c[..., 2, 0]
    s12 = c[..., 1, 2] + c[..., 2, 1]
    q = np.empty((*c.shape[:-2], 4))
    choices = [
        (s / 4, d21 / s, d02 / s, d10 / s),
        (d21 / s, s / 4, s01 / s, s02 / s),
        (d02 / s, s01 / s, s / 4, s12 / s),
        (d10 / s, s02 / s, s12 / s, s / 4),
    ]
    for k, comps in enumerate(choices):
        sel = idx == k
        for j in range(4):
            q[..., j] = np.where(sel, comps[j], q[..., j]) if k else comps[j]
    return quat_normalize(q)


def euler_to_quat(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """Quaternion of ZYX Euler angles: ``q = q_z(yaw) * q_y(pitch) * q_x(roll)``."""
    hr = 0.5 * np.asarray(roll, dtype=float)
    hp = 0.5 * np.asarray(pitch, dtype=float)
    hy = 0.5 * np.asarray(yaw, dtype=float)
    cr, sr = np.cos(hr), np.sin(hr)
    cp, sp = np.cos(hp), np.sin(hp)
    cy, sy = np.cos(hy), np.sin(hy)
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


def quat_to_euler(q: ArrayLike) -> Array:
    """ZYX Euler angles (roll, pitch, yaw) in radians; yaw in (-pi, pi]."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def rotvec_to_quat(r: ArrayLike) -> Array:
    """Quaternion ``exp(r/2)`` of a rotation vector (axis * angle)."""
    r = np.asarray(r, dtype=float)
    ang = np.linalg.norm(r, axis=-1)
    half = 0.5 * ang
    # sin(x)/x series below 1e-6 rad keeps full precision for tiny rotations.
    k = np.where(ang > 1e-6, np.sin(half) / np.where(ang > 1e-6, ang, 1.0), 0.5 - ang**2 / 48.0)
    return np.concatenate([np.cos(half)[..., None], r * k[..., None]], axis=-1)


def quat_to_rotvec(q: ArrayLike) -> Array:
    """Rotation vector of a unit quaternion (shortest rotation)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(s, q[..., 0])
    k = np.where(s > 1e-12, ang / np.where(s > 1e-12, s, 1.0), 2.0 / np.maximum(q[..., 0], 1e-300))
    return v * k[..., None]


def rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate body vector(s) ``v`` into NED with quaternion(s) ``q``."""
    c = quat_to_dcm(q)
    return np.asarray(np.einsum("...ij,...j->...i", c, np.asarray(v, dtype=float)), dtype=np.float64)


def rotate_inverse(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate NED vector(s) ``v`` into body axes (``C_n^b v``)."""
    c = quat_to_dcm(q)
    return np.asarray(np.einsum("...ji,...j->...i", c, np.asarray(v, dtype=float)), dtype=np.float64)


def make_continuous(q: ArrayLike) -> Array:
    """Flip signs along axis 0 so consecutive quaternions are in the same hemisphere."""
    q = np.array(q, dtype=float)
    if len(q) < 2:
        return q
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    return np.asarray(q * flips[:, None], dtype=np.float64)


def nlerp(q0: ArrayLike, q1: ArrayLike, frac: ArrayLike) -> Array:
    """Normalised linear interpolation, accurate for the sub-millisecond gaps it is used on."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    sgn = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    f = np.asarray(frac, dtype=float)[..., None]
    return quat_normalize(q0 * (1 - f) + sgn * q1 * f)


def angle_between(a: ArrayLike, b: ArrayLike) -> Array:
    """Angle (rad) between vectors, robust near 0 and pi."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return np.asarray(
        np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)), dtype=np.float64
    )
