"""Rotation conventions, declared once for the whole project.

* Earth frame NED, body frame FRD.
* Quaternions are Hamilton, stored (w, x, y, z), and rotate body -> NED:
  ``v_ned = q ⊗ v_body ⊗ q*``, exactly as MAVLink ATTITUDE_QUATERNION.
* Euler angles are the aerospace ZYX sequence (yaw, then pitch, then roll), so
  ``C_b^n = Rz(yaw) · Ry(pitch) · Rx(roll)``.
* Attitude error ``phi`` is a small rotation in the NED frame, applied on the left:
  ``C_true = Exp(phi) · C_nominal`` (the "phi-angle" error model).

The scalar functions work on plain floats/tuples because they run per IMU sample,
where CPython float arithmetic beats numpy on 3-vectors by an order of magnitude.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]
FloatArray = NDArray[np.float64]


def quat_multiply(p: Quat, q: Quat) -> Quat:
    """Hamilton product p ⊗ q."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_conjugate(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0.0:
        # Keep w >= 0 so the same attitude always has the same representation on the wire.
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_from_rotvec(rx: float, ry: float, rz: float) -> Quat:
    """Exp map: rotation vector (rad) -> unit quaternion."""
    angle_sq = rx * rx + ry * ry + rz * rz
    if angle_sq < 1e-12:
        # Taylor terms keep it exact to float precision for tiny angles.
        s = 0.5 - angle_sq / 48.0
        return (1.0 - angle_sq / 8.0, rx * s, ry * s, rz * s)
    angle = math.sqrt(angle_sq)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


def quat_to_rotvec(q: Quat) -> Vec3:
    """Log map: unit quaternion -> rotation vector (rad), shortest rotation."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    angle = 2.0 * math.atan2(s, w)
    k = angle / s
    return (x * k, y * k, z * k)


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate a body vector into NED: C(q) · v."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (q_vec × v); v' = v + w t + q_vec × t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def quat_to_dcm(q: Quat) -> FloatArray:
    """C_b^n (body -> NED) as a 3x3 array."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def dcm_to_quat(c: FloatArray) -> Quat:
    """C_b^n -> quaternion, numerically robust (largest-pivot branch)."""
    tr = float(c[0, 0] + c[1, 1] + c[2, 2])
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (c[2, 1] - c[1, 2]) / s, (c[0, 2] - c[2, 0]) / s, (c[1, 0] - c[0, 1]) / s)
    elif c[0, 0] > c[1, 1] and c[0, 0] > c[2, 2]:
        s = 2.0 * math.sqrt(1.0 + c[0, 0] - c[1, 1] - c[2, 2])
        q = ((c[2, 1] - c[1, 2]) / s, 0.25 * s, (c[0, 1] + c[1, 0]) / s, (c[0, 2] + c[2, 0]) / s)
    elif c[1, 1] > c[2, 2]:
        s = 2.0 * math.sqrt(1.0 + c[1, 1] - c[0, 0] - c[2, 2])
        q = ((c[0, 2] - c[2, 0]) / s, (c[0, 1] + c[1, 0]) / s, 0.25 * s, (c[1, 2] + c[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + c[2, 2] - c[0, 0] - c[1, 1])
        q = ((c[1, 0] - c[0, 1]) / s, (c[0, 2] + c[2, 0]) / s, (c[1, 2] + c[2, 1]) / s, 0.25 * s)
    return quat_normalize((float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def euler_to_quat(roll: float, pitch: float, yaw: float) -> Quat:
    """ZYX Euler (rad) -> quaternion body -> NED."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return quat_normalize(
        (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
    )


def quat_to_euler(q: Quat) -> Vec3:
    """Quaternion body -> NED -> ZYX Euler (roll, pitch, yaw) in rad, yaw in (-pi, pi]."""
    w, x, y, z = q
    sin_pitch = 2.0 * (w * y - x * z)
    pitch = math.asin(max(-1.0, min(1.0, sin_pitch)))
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def skew(v: FloatArray | Vec3) -> FloatArray:
    """[v×]: skew(a) @ b == cross(a, b)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def wrap_pi(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def quat_to_euler_array(q: FloatArray) -> FloatArray:
    """Vectorised quat_to_euler for an (N, 4) array -> (N, 3)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - x * z), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def attitude_error_rad(q_est: FloatArray, q_true: FloatArray) -> FloatArray:
    """Per-sample rotation error C_true = Exp(e) C_est, as NED rotation vectors (N, 3).

    Used by evaluation; its N/E components are tilt errors and D is heading error.
    """
    qe = np.asarray(q_est, dtype=float)
    qt = np.asarray(q_true, dtype=float)
    # dq = q_true ⊗ q_est*
    w1, x1, y1, z1 = qt[:, 0], qt[:, 1], qt[:, 2], qt[:, 3]
    w2, x2, y2, z2 = qe[:, 0], -qe[:, 1], -qe[:, 2], -qe[:, 3]
    dw = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    dx = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    dy = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    dz = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    sign = np.where(dw < 0.0, -1.0, 1.0)
    dw, dx, dy, dz = dw * sign, dx * sign, dy * sign, dz * sign
    s = np.sqrt(dx * dx + dy * dy + dz * dz)
    angle = 2.0 * np.arctan2(s, dw)
    k = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return np.stack([dx * k, dy * k, dz * k], axis=1)
