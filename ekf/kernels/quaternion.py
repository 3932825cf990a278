"""Quaternion and rotation kernels on plain floats (q = [w, x, y, z], {B} to NED, docs/models.md 1):
the single implementation ekf/quat.py's Python functions call.
"""
from __future__ import annotations

import math

from ekf.kernels.layout import inlined, jit


@jit
def rotation_matrix(q):
    """R(q) as 9 floats, row major ({B} to NED; ekf.quat.quat_to_rot)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@jit
def times_exp(q, r0, r1, r2):
    """q (x) exp(r) as 4 floats: exp of a rotation vector r (rad), [cos(|r|/2), sin(|r|/2) r/|r|]
    (below |r| = 1e-9 the series' first terms, exact in floating point there)."""
    a = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if a < 1e-9:
        c, s = 1.0, 0.5
    else:
        c, s = math.cos(0.5 * a), math.sin(0.5 * a) / a
    bw, bx, by, bz = c, s * r0, s * r1, s * r2
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return (qw * bw - qx * bx - qy * by - qz * bz,
            qw * bx + qx * bw + qy * bz - qz * by,
            qw * by - qx * bz + qy * bw + qz * bx,
            qw * bz + qx * by - qy * bx + qz * bw)


@jit
def times_exp_normalised(q, r0, r1, r2):
    """q <- q (x) exp(r) in place (:func:`times_exp`), renormalised with a non-negative scalar
    part."""
    w, x, y, z = times_exp(q, r0, r1, r2)
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    q[0], q[1], q[2], q[3] = w * n, x * n, y * n, z * n


@jit
def down_axis(q):
    """k = R(q)^T e_z, the NED down axis in {B} (R's third row) [3.5]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)


@jit
def rotate_inverse_jacobian_into(q, a, b, c, J):
    """R(q)^T v for v = (a, b, c) as 3 floats, and its q-derivative into J (3x4):
    R^T v = v - 2w (u x v) + 2 u x (u x v), u = q[1:]."""
    w, qx, qy, qz = q[0], q[1], q[2], q[3]
    cx, cy, cz = qy * c - qz * b, qz * a - qx * c, qx * b - qy * a
    dx, dy, dz = qy * cz - qz * cy, qz * cx - qx * cz, qx * cy - qy * cx
    d = qx * a + qy * b + qz * c
    J[0, 0], J[0, 1] = -2 * cx, 2 * (qx * a + d - 2 * a * qx)
    J[0, 2], J[0, 3] = 2 * (-w * c + qx * b - 2 * a * qy), 2 * (w * b + qx * c - 2 * a * qz)
    J[1, 0], J[1, 1] = -2 * cy, 2 * (w * c + qy * a - 2 * b * qx)
    J[1, 2], J[1, 3] = 2 * (qy * b + d - 2 * b * qy), 2 * (-w * a + qy * c - 2 * b * qz)
    J[2, 0], J[2, 1] = -2 * cz, 2 * (-w * b + qz * a - 2 * c * qx)
    J[2, 2], J[2, 3] = 2 * (w * a + qz * b - 2 * c * qy), 2 * (qz * c + d - 2 * c * qz)
    return a - 2 * w * cx + 2 * dx, b - 2 * w * cy + 2 * dy, c - 2 * w * cz + 2 * dz


@jit
def tangent_row(h0, h1, h2, h3, q):
    """[h0 h1 h2 h3] Xi(q), Xi = d(q (x) exp(dtheta))/d dtheta at 0 (ekf.quat.quat_tangent):
    a q-row of a Jacobian as a dtheta-row."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (0.5 * (-h0 * x + h1 * w + h2 * z - h3 * y),
            0.5 * (-h0 * y - h1 * z + h2 * w + h3 * x),
            0.5 * (-h0 * z + h1 * y - h2 * x + h3 * w))


@inlined
def skew_into(M, r0, c0, a0, a1, a2, s):
    """M[r0:r0+3, c0:c0+3] = s S(a) off the diagonal (S(a) b = a x b; the diagonal is left)."""
    M[r0, c0 + 1] = -s * a2
    M[r0, c0 + 2] = s * a1
    M[r0 + 1, c0] = s * a2
    M[r0 + 1, c0 + 2] = -s * a0
    M[r0 + 2, c0] = -s * a1
    M[r0 + 2, c0 + 1] = s * a0


@jit
def wrap_pi(a):
    """Angle wrapped to [-pi, pi) (Python's float modulo)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@jit
def euler_angles(q):
    """Z-Y-X Euler angles (roll, pitch, yaw) of q, rad, yaw in (-pi, pi] (pitch clamped at the
    poles)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


@jit
def euler_jacobian_rows(q):
    """d(roll, pitch, yaw)/dq, three rows of four, of euler_angles's formulas (pitch away from
    +/-90 deg): atan2(a, b)' = (b a' - a b') / (a^2 + b^2), asin(s)' = s' / sqrt(1 - s^2)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    a_r, b_r = 2 * (w * x + y * z), 1 - 2 * (x * x + y * y)
    s = 2 * (w * y - z * x)
    a_y, b_y = 2 * (w * z + x * y), 1 - 2 * (y * y + z * z)
    nr, ny = a_r * a_r + b_r * b_r, a_y * a_y + b_y * b_y
    cp = math.sqrt(max(1.0 - s * s, 1e-300))
    return ((2 * b_r * x / nr, (2 * b_r * w + 4 * a_r * x) / nr, (2 * b_r * z + 4 * a_r * y) / nr, 2 * b_r * y / nr),
            (2 * y / cp, -2 * z / cp, 2 * w / cp, -2 * x / cp),
            (2 * b_y * z / ny, 2 * b_y * y / ny, (2 * b_y * x + 4 * a_y * y) / ny, (2 * b_y * w + 4 * a_y * z) / ny))
